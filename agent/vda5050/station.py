"""The station's readiness for the fleet: what the cell says on `{interface}/{version}/pickcell/{cell_id}/station`.

`StationReadiness` (pure) turns what the bridge hears — the robot agent's RobotState, JobStatus of
every delivery at this cell, the deliveries the bridge sent — into a `StationStatus`. The station
is ready when the robot agent is heard (a RobotState within `robot_state_timeout_s`), its arm is
connected, it needs no operator, its intake runs, it is not paused, and no job is running or
waiting. `StationPublisher` publishes it retained, at start, on every change and again after every
reconnect (a broker restarted without persistence forgets retained messages); the bridge's last
will is `gone()` on the same topic.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from schemas.cell import JobStatus
from schemas.robot import RobotState
from schemas.vda5050 import StationStatus, utc_timestamp

log = logging.getLogger(__name__)


def gone(cell_id: str, reason: str = "the AMR bridge is gone") -> StationStatus:
    """The message that says the bridge is not there (its last will, and its last word at a clean stop)."""
    return StationStatus(ready=False, paused=False, zone_clear=None, current_job=None, last_delivery_id=None,
                         last_job_state=None, stamp=utc_timestamp(), reason=reason, cell_id=cell_id)


class StationReadiness:
    """Pure: feed it RobotStates, JobStatuses and sent deliveries with the monotonic time; ask `status(now_s)`."""

    def __init__(self, cell_id: str, robot_state_timeout_s: float, job_timeout_s: float) -> None:
        self.cell_id = cell_id
        self.robot_state_timeout_s, self.job_timeout_s = robot_state_timeout_s, job_timeout_s
        self._robot: RobotState | None = None
        self._robot_at_s: float | None = None
        self._open: dict[str, tuple[str, str, float]] = {}  # delivery_id -> (job_id, state, last heard, s)
        self._latest: dict[str, JobStatus] = {}
        self.last_delivery_id: str | None = None
        self.last_job_state: str | None = None

    def robot_state(self, st: RobotState, now_s: float) -> None:
        self._robot, self._robot_at_s = st, now_s

    def delivery_sent(self, delivery_id: str, now_s: float) -> None:
        """The bridge announced this delivery (before any JobStatus of it)."""
        if delivery_id not in self._latest:
            self._open[delivery_id] = (f"job-{delivery_id}", "announced", now_s)
        self._note_last(delivery_id)

    def job_status(self, st: JobStatus, now_s: float) -> None:
        prev = self._latest.get(st.delivery_id)
        if prev is not None and st.stamp_ns < prev.stamp_ns:
            return  # an older status arriving late
        self._latest[st.delivery_id] = st
        if st.state.terminal:
            self._open.pop(st.delivery_id, None)
        else:
            self._open[st.delivery_id] = (st.job_id, st.state.value, now_s)
        if self.last_delivery_id is None or st.delivery_id == self.last_delivery_id or prev is None:
            self._note_last(st.delivery_id)

    def _note_last(self, delivery_id: str) -> None:
        self.last_delivery_id = delivery_id
        st = self._latest.get(delivery_id)
        self.last_job_state = st.state.value if st is not None else None

    def status(self, now_s: float) -> StationStatus:
        # A job not heard of for job_timeout_s is given up on (its end was lost and nobody asks again).
        for did in [d for d, (_, _, t) in self._open.items() if now_s - t > self.job_timeout_s]:
            log.warning("station %s: no news of delivery %s for %.0f s; no longer waiting for it", self.cell_id,
                        did, self.job_timeout_s)
            del self._open[did]
        r = self._robot
        fresh = r is not None and self._robot_at_s is not None and now_s - self._robot_at_s <= self.robot_state_timeout_s
        current_job = r.current_job_id if (fresh and r is not None) else None
        waiting = next(iter(self._open.items()), None)
        if current_job is None and waiting is not None:
            current_job = waiting[1][0]
        reason: str | None
        if r is None:
            reason = "no RobotState heard from the robot agent yet"
        elif not fresh:
            reason = f"no RobotState from the robot agent for more than {self.robot_state_timeout_s:g} s"
        elif not r.connected:
            reason = "the robot agent has no connection to the arm's controller"
        elif r.attention is not None:
            reason = f"the arm needs an operator: {r.attention}"
        elif not r.intake_running:
            reason = "the robot agent's delivery intake is down"
        elif r.paused:
            reason = "paused by the operator"
        elif r.current_job_id is not None:
            reason = f"job {r.current_job_id} is running"
        elif waiting is not None:
            reason = f"delivery {waiting[0]} is not finished ({waiting[1][1]})"
        else:
            reason = None
        return StationStatus(ready=reason is None, paused=bool(fresh and r is not None and r.paused), zone_clear=None,
                             current_job=current_job, last_delivery_id=self.last_delivery_id,
                             last_job_state=self.last_job_state, stamp=utc_timestamp(), reason=reason,
                             cell_id=self.cell_id)


def _content(st: StationStatus) -> tuple:
    return tuple(v for k, v in st.model_dump().items() if k != "stamp")


class StationPublisher:
    """Publishes a StationStatus retained (QoS 1) when its content changes, or when forced (a reconnect)."""

    def __init__(self, publish: Callable[[str, bytes], bool], topic: str) -> None:
        self._publish, self.topic = publish, topic
        self._lock = threading.Lock()
        self._last: StationStatus | None = None
        self._sent: tuple | None = None
        self.published = 0

    @property
    def last(self) -> StationStatus | None:
        return self._last

    def update(self, st: StationStatus, *, force: bool = False) -> bool:
        """True when it was published now."""
        with self._lock:
            self._last = st
            content = _content(st)
            if not force and content == self._sent:
                return False
            if self._publish(self.topic, st.model_dump_json().encode()):
                self._sent = content
                self.published += 1
                log.info("station %s: %s%s", self.topic, "ready" if st.ready else "not ready",
                         f" ({st.reason})" if st.reason else "")
                return True
            self._sent = None  # not connected: publish on the next update (and on reconnect)
            return False
