"""Files shipped with the package, found through `importlib.resources` (so an installed pickcell,
run from any directory, finds them): the example cell configs of `config/` (package
`pickcell_config` once installed)."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def example_config(name: str = "cell.example.toml") -> Path:
    """The path of an example config shipped with pickcell (`cell.example.toml`, `workspace.example.toml`)."""
    return Path(str(files("pickcell_config") / name))
