"""The AMR side of a delivery: publish a DeliveryEvent until the robot agent acknowledges it.

Acknowledgement protocol: the robot agent answers every DeliveryEvent (first or repeated) with the
current JobStatus of that delivery's job on `pickcell/{cell_id}/jobs/{job_id}`; jobs are
idempotent by `delivery_id`. So the sender re-publishes the same event (same `delivery_id`) every
`retry_s` until it sees a JobStatus carrying that `delivery_id`. A router restart in between can
lose a publication (zenoh drops puts while the router is down, silently) but neither drops the
delivery (it is re-sent) nor duplicates the job (the agent deduplicates).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from schemas import keys
from schemas.base import now_ns
from schemas.bus import Bus
from schemas.cell import DeliveryEvent, JobStatus
from schemas.config import LimitsConfig
from schemas.errors import PickcellError

log = logging.getLogger(__name__)


class DeliveryNotAcknowledged(PickcellError):
    pass


class DeliveryTracker:
    """Follows every JobStatus of one cell; `deliver()` sends an event until it is acknowledged."""

    def __init__(self, bus: Bus, cell_id: str, on_status: Callable[[JobStatus], None] | None = None, *,
                 max_status_bytes: int = LimitsConfig().job_status_bytes) -> None:
        self._bus = bus
        self.cell_id = cell_id
        self._cond = threading.Condition()
        self.latest: dict[str, JobStatus] = {}  # delivery_id -> newest status seen
        self.history: dict[str, list[JobStatus]] = {}  # delivery_id -> every status, in arrival order
        self._on_status = on_status
        self._events: dict[str, DeliveryEvent] = {}
        self._sub = bus.subscribe(keys.jobs_wildcard(cell_id), JobStatus, self._status, max_bytes=max_status_bytes)

    def _status(self, st: JobStatus) -> None:
        with self._cond:
            prev = self.latest.get(st.delivery_id)
            hist = self.history.setdefault(st.delivery_id, [])
            if not hist or hist[-1].state != st.state or hist[-1].stamp_ns != st.stamp_ns:
                hist.append(st)
            if prev is None or st.stamp_ns >= prev.stamp_ns:
                self.latest[st.delivery_id] = st
            self._cond.notify_all()
        if self._on_status is not None:
            self._on_status(st)

    def deliver(self, delivery_id: str, *, label: str | None = None, amr_id: str | None = "amr-sim",
                retry_s: float = 0.5, timeout_s: float = 30.0) -> JobStatus:
        """Publish the event until a JobStatus for it arrives; return that status."""
        event = DeliveryEvent(cell_id=self.cell_id, stamp_ns=now_ns(), delivery_id=delivery_id,
                              label=label, amr_id=amr_id)
        self._events[delivery_id] = event
        key = keys.delivery_key(self.cell_id)
        deadline_ns = now_ns() + int(timeout_s * 1e9)
        sends = 0
        with self._cond:
            while delivery_id not in self.latest:
                if now_ns() > deadline_ns:
                    raise DeliveryNotAcknowledged(
                        f"delivery {delivery_id} on cell {self.cell_id} not acknowledged after {timeout_s} s "
                        f"({sends} publications): is `pickcell robot` running for this cell?")
                self._cond.release()
                try:
                    self._bus.publish(key, event, reliable=True)
                finally:
                    self._cond.acquire()
                sends += 1
                if sends > 1:
                    # a few re-sends are routine (the agent's subscription still propagating)
                    log.log(logging.INFO if sends > 4 else logging.DEBUG, "delivery %s re-sent (%d)", delivery_id, sends)
                self._cond.wait(retry_s)
            return self.latest[delivery_id]

    def wait_terminal(self, delivery_id: str, timeout_s: float, resend_s: float = 3.0) -> JobStatus | None:
        """Block until that delivery's job reaches loaded, failed or rejected (or the timeout).

        A JobStatus published while the router is down is lost. So when no new status has come
        for `resend_s`, the same DeliveryEvent is sent again: the robot agent answers a repeat with
        the job's current status (and never starts a second job for it).
        """
        deadline_ns = now_ns() + int(timeout_s * 1e9)
        key = keys.delivery_key(self.cell_id)
        with self._cond:
            last_change_ns, seen = now_ns(), len(self.history.get(delivery_id, []))
            while True:
                st = self.latest.get(delivery_id)
                if st is not None and st.state.terminal:
                    return st
                t_ns = now_ns()
                if t_ns >= deadline_ns:
                    return st
                n = len(self.history.get(delivery_id, []))
                if n != seen:
                    seen, last_change_ns = n, t_ns
                elif t_ns - last_change_ns > resend_s * 1e9 and delivery_id in self._events:
                    log.debug("delivery %s: no status for %.1f s, asking again", delivery_id, resend_s)
                    last_change_ns = t_ns
                    self._cond.release()
                    try:
                        self._bus.publish(key, self._events[delivery_id], reliable=True)
                    finally:
                        self._cond.acquire()
                self._cond.wait(min((deadline_ns - t_ns) / 1e9, 0.5))

    def resend(self, delivery_id: str) -> bool:
        """Publish that delivery's event again (same id and stamp: the robot agent answers with the
        job's current status); False when this tracker never sent it."""
        event = self._events.get(delivery_id)
        if event is None:
            return False
        self._bus.publish(keys.delivery_key(self.cell_id), event, reliable=True)
        return True

    def close(self) -> None:
        self._sub.undeclare()


def run_deliver(config_path: object, delivery_id: str, *, label: str | None, connect: list[str],
                wait: bool, timeout_s: float, tls_dir: object = None, identity: str | None = None) -> int:
    """`pickcell deliver`: the AMR bridge's one-shot — announce a delivery, wait for its
    acknowledgement (and with `wait`, for the job's end), print each JobStatus as a JSON line."""
    from schemas.config import load_config
    from schemas.tls import open_bus

    cfg = load_config(config_path)  # type: ignore[arg-type]
    with open_bus(cfg.zenoh, connect=connect, tls_dir=tls_dir, identity=identity) as bus:  # type: ignore[arg-type]
        tracker = DeliveryTracker(bus, cfg.cell.id, max_status_bytes=cfg.limits.job_status_bytes)
        try:
            st = tracker.deliver(delivery_id, label=label, amr_id="amr-cli", timeout_s=timeout_s)
            print(st.model_dump_json(), flush=True)  # noqa: T201 - the command's data output
            if wait:
                end = tracker.wait_terminal(delivery_id, timeout_s)
                if end is not None and end != st:
                    print(end.model_dump_json(), flush=True)  # noqa: T201
                if end is None or not end.state.terminal:
                    raise DeliveryNotAcknowledged(f"job of delivery {delivery_id} did not end within {timeout_s} s")
                return 0 if end.state.value == "loaded" else 1
            return 0
        finally:
            tracker.close()
