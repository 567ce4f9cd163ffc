"""The view's side of the operator actions and history queries: Zenoh queries to the robot agent."""

from __future__ import annotations

import logging
import threading

from agent.operator.cache import CellView
from schemas import keys
from schemas.base import now_ns
from schemas.bus import Bus
from schemas.operator import JobHistory, JobsRequest, OperatorReply, OperatorRequest, PictureRequest

log = logging.getLogger(__name__)

ACTION_TIMEOUT_S = 5.0  # an unlock waits up to 1 s for the controller; a retry commits to the journal
HISTORY_LIMIT = 200


class RobotLink:
    def __init__(self, bus: Bus, cell_id: str, *, max_picture_bytes: int, max_reply_bytes: int) -> None:
        self.bus, self.cell_id = bus, cell_id
        self.max_picture_bytes, self.max_reply_bytes = max_picture_bytes, max_reply_bytes

    def act(self, action: str, identity: str, target: str | None = None, note: str | None = None) -> OperatorReply | None:
        """One action; None when no robot agent answered (down, or this identity may not ask)."""
        req = OperatorRequest(cell_id=self.cell_id, stamp_ns=now_ns(), identity=identity, target=target, note=note)
        replies = self.bus.query(keys.operator_key(self.cell_id, action), OperatorReply, payload=req,
                                 timeout_s=ACTION_TIMEOUT_S, max_bytes=self.max_reply_bytes)
        return replies[0] if replies else None

    def history(self, timeout_s: float = 2.0) -> JobHistory | None:
        req = JobsRequest(cell_id=self.cell_id, stamp_ns=now_ns(), limit=HISTORY_LIMIT)
        replies = self.bus.query(keys.recent_jobs_key(self.cell_id), JobHistory, payload=req, timeout_s=timeout_s)
        return replies[0] if replies else None

    def picture(self, job_id: str, timeout_s: float = 2.0) -> bytes | None:
        req = PictureRequest(cell_id=self.cell_id, stamp_ns=now_ns(), job_id=job_id)
        got = self.bus.query_bytes(keys.job_picture_key(self.cell_id), payload=req, timeout_s=timeout_s,
                                   max_bytes=self.max_picture_bytes)
        return got[0] if got else None


class HistoryLoader:
    """Asks the robot agent for its recent jobs until it answers, and again whenever its token
    comes back (a restarted agent): the view shows what happened before it started."""

    def __init__(self, link: RobotLink, view: CellView, stop: threading.Event) -> None:
        self.link, self.view, self._stop = link, view, stop
        self._wanted = threading.Event()
        self._wanted.set()
        self._thread = threading.Thread(target=self._run, name="operator-history", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def again(self) -> None:
        self._wanted.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._wanted.wait(0.5):
                continue
            try:
                hist = self.link.history()
            except Exception as e:  # the router is away: try again
                log.debug("history: %s", e)
                hist = None
            if hist is None:
                self._stop.wait(1.0)
                continue
            self._wanted.clear()
            n = self.view.merge_history(hist)
            log.info("history: %d jobs from the robot agent's journal (%d new to the view)", len(hist.jobs), n)

    def join(self, timeout_s: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout_s)
