"""Cell messages: the mobile robot's delivery and the status of the job it triggers."""

from __future__ import annotations

from enum import StrEnum

from pydantic import Field

from schemas.base import Message


class JobState(StrEnum):
    QUEUED = "queued"
    PICKING = "picking"
    LOADING = "loading"
    LOADED = "loaded"
    FAILED = "failed"
    REJECTED = "rejected"

    @property
    def terminal(self) -> bool:
        return self in (JobState.LOADED, JobState.FAILED, JobState.REJECTED)


class DeliveryEvent(Message):
    """The mobile robot has dropped a part in the delivery zone (`pickcell/{cell_id}/amr/delivery`)."""

    delivery_id: str = Field(min_length=1)
    label: str | None = None  # expected object name; None = any configured object
    amr_id: str | None = None


class JobStatus(Message):
    """A job's state, published at every change on `pickcell/{cell_id}/jobs/{job_id}`."""

    job_id: str = Field(min_length=1)
    delivery_id: str = Field(min_length=1)
    state: JobState
    reason: str | None = None
    grasp_pose_base: tuple[float, float, float, float, float, float] | None = None  # [x,y,z,rx,ry,rz]
    cycle_s: float | None = None
