"""Base of every wire message: schema_version, cell_id, stamp_ns (integer ns since the Unix epoch)."""

from __future__ import annotations

import time
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

SCHEMA_VERSION = 1


def now_ns() -> int:
    """Wall-clock time in integer nanoseconds since the Unix epoch (the `stamp_ns` clock)."""
    return time.time_ns()


class WireModel(BaseModel):
    """Frozen, validated model for JSON on the wire.

    Unknown fields are ignored so that newer producers may add fields (the contract allows
    additions); a different `schema_version` is rejected.
    """

    model_config = ConfigDict(frozen=True, extra="ignore")


class Message(WireModel):
    """Every top-level message carries its schema version, its cell and its stamp."""

    schema_version: Literal[1] = SCHEMA_VERSION
    cell_id: str = Field(min_length=1)
    stamp_ns: int = Field(ge=0)
