"""Cell messages: the mobile robot's delivery and the status of the job it triggers."""

from __future__ import annotations

from enum import StrEnum

from pydantic import Field

from schemas.base import JobId, KeyChunk, Message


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
    """The mobile robot has dropped a part in the delivery zone (`pickcell/{cell_id}/amr/delivery`).

    `stamp_ns` is the time the part was dropped (or the event first sent); every re-publication of
    the same delivery keeps its `delivery_id` and `stamp_ns`. The robot agent only picks from a
    detection frame stamped after it (less `[pick] detection_lead_s`).

    Acknowledgement protocol (no delivery lost or doubled when the network or the router blinks):
    - the sender (AMR bridge, delivery simulator: `agent.cell.amr.DeliveryTracker`) publishes the event
      reliably (congestion BLOCK) and re-publishes the identical event every `retry_s` until it sees
      a `JobStatus` with this `delivery_id` on `pickcell/{cell_id}/jobs/*`;
    - the robot agent journals the delivery durably (SQLite, keyed by `delivery_id`) before it
      answers, and answers every copy: a new delivery with `queued`, a repeated one with the job's
      current JobStatus (re-published; that is the acknowledgement). Job ids are deterministic
      (`job-{delivery_id}`), so a repeat never starts a second job, even after an agent restart.
    """

    delivery_id: KeyChunk
    label: KeyChunk | None = None  # expected object name; None = any configured object
    amr_id: KeyChunk | None = None


class JobStatus(Message):
    """A job's state, published at every change on `pickcell/{cell_id}/jobs/{job_id}`.

    Published reliably (congestion BLOCK). Also re-published, unchanged in state, whenever its
    DeliveryEvent arrives again: the acknowledgement of that delivery (see `DeliveryEvent`).
    `step` is the last step reached inside picking/loading (e.g. "descend", "door_close").
    """

    job_id: JobId
    delivery_id: KeyChunk
    state: JobState
    reason: str | None = None
    grasp_pose_base: tuple[float, float, float, float, float, float] | None = None  # [x,y,z,rx,ry,rz]
    cycle_s: float | None = None
    step: str | None = None
    # On the terminal status of a job that moved: delivery -> first motion command, by part, in ms
    # (queue, detection, checks, journal, command, total), measured by the robot agent.
    latency_ms: dict[str, float] | None = None
    attempt: int = Field(default=1, ge=1)  # 1, then 2, 3, ... for each operator retry of the delivery
