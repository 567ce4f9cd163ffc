"""The example cell configurations, shipped with the package as `pickcell_config` (see
`schemas.resources.example_config`)."""
