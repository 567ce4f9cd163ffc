"""The job board: every job change is committed to the journal, then published as a JobStatus.

The commit comes first, always: the journal is what a restarted agent trusts, and a published
state (or the motion it announces) must never be ahead of it. Publishing never raises: a JobStatus
lost while the router is away is asked for again by its sender's re-sent DeliveryEvent.
"""

from __future__ import annotations

import collections
import logging

from pydantic import ValidationError

from robot.clock import Clock
from robot.journal import JobRecord, Journal
from schemas import keys
from schemas.bus import Bus
from schemas.cell import JobState, JobStatus
from schemas.errors import BusError

log = logging.getLogger(__name__)


class JobBoard:
    def __init__(self, cell_id: str, journal: Journal, bus: Bus, counters: collections.Counter[str],
                 clock: Clock) -> None:
        self.cell_id, self.journal, self.bus, self.counters, self.clock = cell_id, journal, bus, counters, clock

    def publish(self, rec: JobRecord, *, latency_ms: dict[str, float] | None = None) -> None:
        try:
            msg = JobStatus(cell_id=self.cell_id, stamp_ns=self.clock.wall_ns(), job_id=rec.job_id,
                            delivery_id=rec.delivery_id, state=rec.state, reason=rec.reason, step=rec.step,
                            grasp_pose_base=tuple(rec.grasp_pose) if rec.grasp_pose else None, cycle_s=rec.cycle_s,
                            latency_ms=latency_ms, attempt=rec.attempt)
            key = keys.job_key(self.cell_id, rec.job_id)
        except (ValidationError, BusError) as e:  # a journal row from before the id checks, say
            self.counters["unpublishable_jobs"] += 1
            log.error("cannot publish %r: %s", rec.job_id, str(e).splitlines()[0])
            return
        try:
            self.bus.publish(key, msg, reliable=True)
        except Exception as e:  # zenoh's own error while the router is away: the sender asks again
            log.warning("publishing %s %s failed: %s", rec.job_id, rec.state.value, e)

    def set(self, rec: JobRecord, state: JobState | None = None, *, latency_ms: dict[str, float] | None = None,
            **kw: object) -> JobRecord:
        """Commit a change; publish it when the state changed."""
        new = self.journal.update(rec.delivery_id, state=state, **kw)  # type: ignore[arg-type]
        if state is not None and state != rec.state:
            log.info("%s: %s -> %s%s", rec.job_id, rec.state.value, state.value,
                     f" ({new.reason})" if new.reason and state in (JobState.FAILED, JobState.REJECTED) else "")
            self.publish(new, latency_ms=latency_ms)
        return new
