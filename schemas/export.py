"""JSON Schema export of every wire message (`pickcell schemas export DIR`)."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import BaseModel

from schemas.cell import DeliveryEvent, JobStatus
from schemas.operator import OperatorReply, OperatorRequest
from schemas.robot import RobotState
from schemas.vda5050 import StationStatus
from schemas.vision import DetectionFrame

MESSAGES: tuple[type[BaseModel], ...] = (DetectionFrame, DeliveryEvent, JobStatus, RobotState, OperatorRequest,
                                         OperatorReply)
MESSAGES += (StationStatus,)  # the AMR bridge's station topic (MQTT, pickcell's own: docs/vda5050.md)


def json_schema(model: type[BaseModel]) -> dict:
    """The JSON Schema of one wire message (the exported file and the recorder's MCAP channel schema)."""
    schema = model.model_json_schema(mode="serialization")
    schema["$id"] = f"https://pickcell.dev/schemas/v1/{model.__name__}.schema.json"
    return schema


def export_schemas(directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for model in MESSAGES:
        path = directory / f"{model.__name__}.schema.json"
        schema = json_schema(model)
        path.write_text(json.dumps(schema, indent=2) + "\n", encoding="utf-8")
        out.append(path)
    return out
