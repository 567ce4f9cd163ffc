"""Operator actions: typed request and reply of the queryables on `pickcell/{cell_id}/operator/{action}`.

The robot agent serves them; a caller (an operator tool, the operator view, the soak's simulated
operator) sends an `OperatorRequest` as the query payload and gets one `OperatorReply`. Actions:
clear-attention, pause, resume, retry (`target`: the delivery id), ack (`target`: the alarm id),
unlock-protective-stop. The robot agent also answers the history queries the operator view starts
from: `robot/jobs` (`JobsRequest` -> `JobHistory`) and `robot/picture` (`PictureRequest` -> JPEG).
"""

from __future__ import annotations

from pydantic import Field

from schemas.base import JobId, KeyChunk, Message, WireModel
from schemas.cell import JobState

CLEAR_ATTENTION = "clear-attention"  # the operator vouches the arm is clear: the agent takes jobs again


PAUSE = "pause"  # intake paused: the current job finishes; new deliveries are acknowledged queued and wait
RESUME = "resume"  # queued jobs run again, in arrival order
RETRY = "retry"  # a new attempt of a failed or rejected delivery (`target`: its delivery id)
ACK = "ack"  # the operator has seen an alarm (`target`: the alarm id)
UNLOCK_PROTECTIVE_STOP = "unlock-protective-stop"  # the dashboard server's "unlock protective stop"
ACTIONS = (CLEAR_ATTENTION, PAUSE, RESUME, RETRY, ACK, UNLOCK_PROTECTIVE_STOP)


class OperatorRequest(Message):
    identity: KeyChunk = "operator"  # who asks (logged with the action)
    note: str | None = Field(default=None, max_length=200)
    target: KeyChunk | None = None  # retry: the delivery id; ack: the alarm id


class OperatorReply(Message):
    action: KeyChunk
    ok: bool
    detail: str = ""
    paused: bool | None = None  # the agent's pause state after the action (None: not said)


class JobsRequest(Message):
    """Query payload of `robot/jobs`: the newest `limit` jobs."""

    limit: int = Field(default=100, ge=1, le=1000)


class JobEntry(WireModel):
    """One job as the journal holds it."""

    job_id: JobId
    delivery_id: KeyChunk
    label: KeyChunk | None = None
    state: JobState
    step: str | None = None
    reason: str | None = None
    cycle_s: float | None = None
    created_ns: int = Field(ge=0)
    updated_ns: int = Field(ge=0)
    attempt: int = Field(default=1, ge=1)
    picture: bool = False  # a picture of the pick is kept (`robot/picture`)


class JobHistory(Message):
    """Reply of `robot/jobs`: newest first (arrival order, descending)."""

    jobs: tuple[JobEntry, ...] = Field(default=(), max_length=1000)
    paused: bool = False


class PictureRequest(Message):
    """Query payload of `robot/picture`: the reply is the JPEG kept when the job's pick started."""

    job_id: JobId
