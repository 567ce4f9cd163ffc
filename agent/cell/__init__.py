"""The cell tooling: the CLI, the simulation and the chaos soak, the AMR delivery tracker, router and
ACL configs, the operator's clear-attention, the end-to-end benches and the camera that renders the
mock world."""
