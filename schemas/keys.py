"""Every Zenoh key expression of the project is built here, and only here."""

from __future__ import annotations

import re

from schemas.errors import BusError

ROOT = "pickcell"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _chunk(name: str, what: str) -> str:
    if not _CHUNK.fullmatch(name or ""):
        raise BusError(f"invalid {what} {name!r}: use letters, digits, '-', '_' or '.'")
    return name


def detections_key(cell_id: str) -> str:
    return f"{ROOT}/{_chunk(cell_id, 'cell id')}/vision/detections"


def latest_key(cell_id: str) -> str:
    return f"{ROOT}/{_chunk(cell_id, 'cell id')}/vision/latest"


def preview_key(cell_id: str) -> str:
    return f"{ROOT}/{_chunk(cell_id, 'cell id')}/vision/preview"


def delivery_key(cell_id: str) -> str:
    return f"{ROOT}/{_chunk(cell_id, 'cell id')}/amr/delivery"


def robot_state_key(cell_id: str) -> str:
    return f"{ROOT}/{_chunk(cell_id, 'cell id')}/robot/state"


def job_key(cell_id: str, job_id: str) -> str:
    return f"{ROOT}/{_chunk(cell_id, 'cell id')}/jobs/{_chunk(job_id, 'job id')}"


def jobs_wildcard(cell_id: str) -> str:
    return f"{ROOT}/{_chunk(cell_id, 'cell id')}/jobs/*"


def alive_key(cell_id: str, role: str, name: str) -> str:
    """Liveliness token of one agent, e.g. `pickcell/cell-1/alive/vision/cam-1`."""
    return f"{ROOT}/{_chunk(cell_id, 'cell id')}/alive/{_chunk(role, 'role')}/{_chunk(name, 'name')}"


def operator_key(cell_id: str, action: str) -> str:
    """An operator action served by the robot agent as a queryable, e.g. `pickcell/cell-1/operator/clear-attention`."""
    return f"{ROOT}/{_chunk(cell_id, 'cell id')}/operator/{_chunk(action, 'operator action')}"


def recent_jobs_key(cell_id: str) -> str:
    """The robot agent's queryable of the recent jobs (the journal, newest first): `JobsRequest` -> `JobHistory`."""
    return f"{ROOT}/{_chunk(cell_id, 'cell id')}/robot/jobs"


def job_picture_key(cell_id: str) -> str:
    """The robot agent's queryable of a job's picture: `PictureRequest` -> the JPEG bytes (no reply: none kept)."""
    return f"{ROOT}/{_chunk(cell_id, 'cell id')}/robot/picture"
