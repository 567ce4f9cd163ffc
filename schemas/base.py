"""Base of every wire message: schema_version, cell_id, stamp_ns (integer ns since the Unix epoch).

Safety at the boundary (every model that crosses the wire inherits it):
- no float field accepts NaN or ±Infinity (`allow_inf_nan=False` in the base config, so no field
  can forget it; pydantic's JSON parser reads the `NaN`/`Infinity` tokens otherwise);
- ids that become key-expression chunks (`cell_id`, `camera_id`, `delivery_id`, `job_id`, labels)
  are `KeyChunk`s: the key-safe alphabet and at most `KEY_CHUNK_MAX` characters, so a bad id is a
  rejected message, never an exception deep in the agent.
"""

from __future__ import annotations

import time
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

SCHEMA_VERSION = 1
KEY_CHUNK_PATTERN = r"^[A-Za-z0-9_.\-]+$"
KEY_CHUNK_MAX = 64

KeyChunk = Annotated[str, StringConstraints(pattern=KEY_CHUNK_PATTERN, min_length=1, max_length=KEY_CHUNK_MAX)]
# `job-{delivery_id}`: a delivery id and its prefix.
JobId = Annotated[str, StringConstraints(pattern=KEY_CHUNK_PATTERN, min_length=1, max_length=KEY_CHUNK_MAX + 8)]


def now_ns() -> int:
    """Wall-clock time in integer nanoseconds since the Unix epoch (the `stamp_ns` clock)."""
    return time.time_ns()


class WireModel(BaseModel):
    """Frozen, validated model for JSON on the wire.

    Unknown fields are ignored so that newer producers may add fields (the contract allows
    additions); a different `schema_version` is rejected; NaN and ±Infinity are refused in every
    float field.
    """

    model_config = ConfigDict(frozen=True, extra="ignore", allow_inf_nan=False)


class Message(WireModel):
    """Every top-level message carries its schema version, its cell and its stamp."""

    schema_version: Literal[1] = SCHEMA_VERSION
    cell_id: KeyChunk
    stamp_ns: int = Field(ge=0)
