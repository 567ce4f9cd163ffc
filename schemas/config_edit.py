"""The one write-back of calibration results into a cell config, used by every calibration.

`edit_config(path, edit)` reads the TOML with tomlkit (so the user's comments and layout
survive), refuses to touch a config that does not load, applies `edit(doc)`, validates the result
exactly as `load_config` would — a transform that is not a rotation, a NaN, a typo'd key never
reaches the file — and replaces the file atomically (a temporary file in the same directory, then
`os.replace`), so a crash mid-write leaves the old config, never half a new one.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from schemas.config import parse_config, read_config_text
from schemas.errors import ConfigError


def table(doc: Any, name: str) -> Any:
    """The top-level table `name` of a tomlkit document, created when missing."""
    import tomlkit

    if name not in doc:
        doc[name] = tomlkit.table()
    return doc[name]


def edit_config(config_path: str | Path | None, edit: Callable[[Any], None]) -> Path:
    import tomlkit

    if config_path is None:
        raise ConfigError("--config PATH is required: the calibration is written into that file")
    path = Path(config_path)
    text = read_config_text(path)
    try:
        doc = tomlkit.parse(text)
    except tomlkit.exceptions.ParseError as e:
        raise ConfigError(f"config {path} is not valid TOML: {e}") from None
    parse_config(doc.unwrap(), str(path))  # refuse to edit a config that is already invalid
    edit(doc)
    parse_config(doc.unwrap(), str(path))  # never write a config that would not load
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(tomlkit.dumps(doc))
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise ConfigError(f"cannot write config {path}: {e.strerror or e}") from None
    return path
