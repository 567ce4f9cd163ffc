"""Pure mapping of the cell's traffic onto MCAP channels (no I/O).

One channel per key expression, its topic the key itself. JSON messages keep their bytes
(message encoding `json`) under the message model's JSON Schema (schema encoding `jsonschema`,
schema name = the model name; the schema comes from `schemas.export.json_schema`, the source of
`pickcell schemas export`). The JPEG previews go on their own channel as Foxglove's
`foxglove.CompressedImage` (base64 data), so Foxglove and Lichtblick show them as images. The
liveliness tokens of the cell's agents appearing and disappearing go on one channel,
`pickcell/{cell_id}/alive/**`. Log time = receive time; publish time = the message's `stamp_ns`
(the receive time for a preview, which carries no stamp).
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from functools import cache
from typing import Any, Literal

from pydantic import BaseModel

from schemas import keys
from schemas.bus import key_matches
from schemas.cell import DeliveryEvent, JobStatus
from schemas.export import json_schema
from schemas.robot import RobotState
from schemas.vision import DetectionFrame

Kind = Literal["data", "alive", "gone"]
COMPRESSED_IMAGE = "foxglove.CompressedImage"
LIVELINESS_SCHEMA = "pickcell.LivelinessChange"
RAW_SCHEMA = "pickcell.RawBytes"
UNTYPED_SCHEMA = "pickcell.UntypedJson"

# Foxglove's CompressedImage, in its JSON Schema form (the fields Foxglove reads for an image panel).
FOXGLOVE_COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = {
    "title": COMPRESSED_IMAGE,
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "title": "time", "description": "Timestamp of image",
                      "properties": {"sec": {"type": "integer", "minimum": 0},
                                     "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
        "frame_id": {"type": "string", "description": "Frame of reference for the image."},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
        "format": {"type": "string", "description": "Image format, e.g. jpeg, png, webp"},
    },
}
LIVELINESS_JSON_SCHEMA: dict[str, Any] = {
    "title": LIVELINESS_SCHEMA,
    "description": "A liveliness token of a cell agent appeared (alive) or disappeared",
    "type": "object",
    "properties": {"key": {"type": "string"}, "alive": {"type": "boolean"},
                   "stamp_ns": {"type": "integer", "minimum": 0}},
    "required": ["key", "alive", "stamp_ns"],
}
RAW_JSON_SCHEMA: dict[str, Any] = {
    "title": RAW_SCHEMA, "description": "A payload that is not JSON, base64", "type": "object",
    "properties": {"data": {"type": "string", "contentEncoding": "base64"}}, "required": ["data"],
}
UNTYPED_JSON_SCHEMA: dict[str, Any] = {"title": UNTYPED_SCHEMA, "description": "JSON of no known model"}

# Key (below pickcell/{cell_id}/) -> the model it carries; `*` is one chunk.
_MODELS: tuple[tuple[str, type[BaseModel]], ...] = (
    ("vision/detections", DetectionFrame), ("amr/delivery", DeliveryEvent), ("robot/state", RobotState),
    ("jobs/*", JobStatus),
)


@dataclass(frozen=True)
class Entry:
    """One thing received: a sample on `key`, or a liveliness token (`key`) appearing or going."""

    log_ns: int
    key: str
    data: bytes
    kind: Kind = "data"


@dataclass(frozen=True)
class ChannelSpec:
    topic: str
    schema_name: str
    schema_data: bytes
    kind: Literal["json", "image", "alive", "raw", "untyped"]


def cell_of(key: str) -> str | None:
    """The cell id of a `pickcell/{cell_id}/...` key, or None."""
    parts = key.split("/")
    return parts[1] if len(parts) > 2 and parts[0] == keys.ROOT else None


def model_for(key: str) -> type[BaseModel] | None:
    cell = cell_of(key)
    if cell is None:
        return None
    rest = key.split("/", 2)[2]
    for pattern, model in _MODELS:
        if key_matches(pattern, rest):
            return model
    return None


def is_preview(key: str) -> bool:
    cell = cell_of(key)
    return cell is not None and key == keys.preview_key(cell)


@cache
def _schema_bytes(name: str) -> bytes:
    fixed = {COMPRESSED_IMAGE: FOXGLOVE_COMPRESSED_IMAGE_SCHEMA, LIVELINESS_SCHEMA: LIVELINESS_JSON_SCHEMA,
             RAW_SCHEMA: RAW_JSON_SCHEMA, UNTYPED_SCHEMA: UNTYPED_JSON_SCHEMA}
    if name in fixed:
        return json.dumps(fixed[name]).encode()
    model = {m.__name__: m for _, m in _MODELS}[name]
    return json.dumps(json_schema(model)).encode()


def liveliness_topic(token_key: str) -> str:
    cell = cell_of(token_key)
    return f"{keys.ROOT}/{cell}/alive/**" if cell is not None else "liveliness"


def spec_for(entry: Entry) -> ChannelSpec:
    """The channel an entry goes on (its topic, schema and how its message is encoded)."""
    if entry.kind != "data":
        return ChannelSpec(liveliness_topic(entry.key), LIVELINESS_SCHEMA, _schema_bytes(LIVELINESS_SCHEMA), "alive")
    if is_preview(entry.key):
        return ChannelSpec(entry.key, COMPRESSED_IMAGE, _schema_bytes(COMPRESSED_IMAGE), "image")
    model = model_for(entry.key)
    if model is not None:
        return ChannelSpec(entry.key, model.__name__, _schema_bytes(model.__name__), "json")
    try:
        json.loads(entry.data)
    except ValueError:
        return ChannelSpec(entry.key, RAW_SCHEMA, _schema_bytes(RAW_SCHEMA), "raw")
    return ChannelSpec(entry.key, UNTYPED_SCHEMA, _schema_bytes(UNTYPED_SCHEMA), "untyped")


def stamp_of(data: bytes) -> int | None:
    """A JSON message's `stamp_ns`, or None (not JSON, no stamp)."""
    try:
        v = json.loads(data).get("stamp_ns")
    except (ValueError, AttributeError):
        return None
    return v if isinstance(v, int) and v >= 0 else None


def compressed_image(jpeg: bytes, stamp_ns: int, frame_id: str) -> bytes:
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return json.dumps({"timestamp": {"sec": sec, "nsec": nsec}, "frame_id": frame_id,
                       "data": base64.b64encode(jpeg).decode("ascii"), "format": "jpeg"}).encode()


def encode(entry: Entry, spec: ChannelSpec, frame_id: str) -> tuple[int, bytes]:
    """(publish time ns, message bytes) of an entry on its channel."""
    if spec.kind == "alive":
        return entry.log_ns, json.dumps({"key": entry.key, "alive": entry.kind == "alive",
                                         "stamp_ns": entry.log_ns}).encode()
    if spec.kind == "image":
        return entry.log_ns, compressed_image(entry.data, entry.log_ns, frame_id)
    if spec.kind == "raw":
        return entry.log_ns, json.dumps({"data": base64.b64encode(entry.data).decode("ascii")}).encode()
    stamp = stamp_of(entry.data)
    return (entry.log_ns if stamp is None else stamp), entry.data


def decode(spec_kind: str, topic: str, data: bytes) -> Entry | None:
    """The entry a recorded message stands for (log time left 0): what a replay publishes again."""
    if spec_kind == "alive":
        d = json.loads(data)
        return Entry(0, str(d["key"]), b"", "alive" if d["alive"] else "gone")
    if spec_kind == "image":
        return Entry(0, topic, base64.b64decode(json.loads(data)["data"]))
    if spec_kind == "raw":
        return Entry(0, topic, base64.b64decode(json.loads(data)["data"]))
    return Entry(0, topic, data)


def kind_of_schema(schema_name: str) -> str:
    return {COMPRESSED_IMAGE: "image", LIVELINESS_SCHEMA: "alive", RAW_SCHEMA: "raw",
            UNTYPED_SCHEMA: "untyped"}.get(schema_name, "json")


def rewrite_cell(key: str, cell_id: str) -> str:
    """`pickcell/<any>/rest` -> `pickcell/<cell_id>/rest` (other keys unchanged)."""
    parts = key.split("/")
    if len(parts) > 2 and parts[0] == keys.ROOT:
        parts[1] = cell_id
    return "/".join(parts)


def restamp(data: bytes, cell_id: str | None, stamp_ns: int) -> bytes:
    """A JSON message with its `stamp_ns` set to now and (when given) its `cell_id` rewritten."""
    try:
        d = json.loads(data)
    except ValueError:
        return data
    if not isinstance(d, dict):
        return data
    if "stamp_ns" in d:
        d["stamp_ns"] = stamp_ns
    if cell_id is not None and "cell_id" in d:
        d["cell_id"] = cell_id
    return json.dumps(d, separators=(",", ":")).encode()
