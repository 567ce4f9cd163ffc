"""The operator's actions and history queries, served by the robot agent.

Queryables (keys in `schemas.keys`, models in `schemas.operator`), each answering one
`OperatorReply` to an `OperatorRequest`, every action kept in the journal's `operator_log` with its
time and the identity that asked:

- `operator/pause`: intake paused (journaled, so a restart stays paused). The current job finishes;
  new deliveries are still journaled and acknowledged as `queued`, and wait.
- `operator/resume`: the queued jobs run again, in arrival order.
- `operator/retry` (`target` = delivery id): a new attempt of a failed or rejected job — the
  journal keeps the attempt that ended and queues the job with its attempt number + 1. Refused
  while another job runs (and for a job that is not failed or rejected: a loaded part is never
  picked twice).
- `operator/ack` (`target` = alarm id): the operator has seen an alarm (the view raises alarms;
  the agent keeps the acknowledgement in its log).
- `operator/unlock-protective-stop`: the dashboard server's "unlock protective stop". The agent's
  recovery, waiting for the reset, then retreats as after any stop (never towards the old target).

History, so that a view started at any time shows what happened before it:
- `robot/jobs` (`JobsRequest`) -> `JobHistory`, newest first;
- `robot/picture` (`PictureRequest`) -> the JPEG kept when the job's pick started (no reply: none).

The handlers run in Zenoh's callback threads: they commit to the journal or read it, and never
move the arm (the unlock is one dashboard command; the motion after it is the worker's).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

from pydantic import ValidationError

from robot.arm import Arm
from robot.clock import Clock
from robot.jobs import JobBoard
from robot.journal import JobRecord, Journal
from schemas import keys
from schemas.errors import ArmError
from schemas.operator import (
    ACK,
    PAUSE,
    RESUME,
    RETRY,
    UNLOCK_PROTECTIVE_STOP,
    JobEntry,
    JobHistory,
    JobsRequest,
    OperatorReply,
    OperatorRequest,
    PictureRequest,
)

log = logging.getLogger(__name__)

PAUSED_FLAG = "paused"
# How long the unlock looks for the controller to report the stop gone (a few RTDE cycles; it runs
# in a Zenoh callback, so it stays short, and the arm is stopped meanwhile).
UNLOCK_CONFIRM_S = 0.5


class PauseGate:
    """Whether an operator has paused intake; journaled (a restarted agent stays paused)."""

    def __init__(self, journal: Journal) -> None:
        self._journal = journal
        self._paused = journal.flag(PAUSED_FLAG) is not None
        if self._paused:
            log.warning("intake paused (journaled before the restart): queued jobs wait for an operator's resume")

    @property
    def paused(self) -> bool:
        return self._paused

    def set(self, paused: bool, who: str) -> None:
        self._journal.set_flag(PAUSED_FLAG, who if paused else None)  # first: a restart must agree
        self._paused = paused


def entry(rec: JobRecord, has_picture: bool) -> JobEntry:
    return JobEntry(job_id=rec.job_id, delivery_id=rec.delivery_id, label=rec.label, state=rec.state, step=rec.step,
                    reason=rec.reason, cycle_s=rec.cycle_s, created_ns=rec.created_ns, updated_ns=rec.updated_ns,
                    attempt=rec.attempt, picture=has_picture)


class OperatorActions:
    """The handlers of the operator queryables; `handles()` maps each key to its handler."""

    def __init__(self, cell_id: str, *, journal: Journal, board: JobBoard, jobs: queue.Queue[str], pause: PauseGate,
                 arm: Arm, clock: Clock, current_job: Callable[[], str | None],
                 picture_path: Callable[[str], Path]) -> None:
        self.cell_id, self.journal, self.board, self.jobs, self.pause = cell_id, journal, board, jobs, pause
        self.arm, self.clock, self._current_job, self._picture_path = arm, clock, current_job, picture_path
        self._lock = threading.Lock()  # one action at a time (a retry's checks and its enqueue together)

    def handlers(self) -> dict[str, Callable[[str, bytes | None], object]]:
        c = self.cell_id
        acts = {PAUSE: self._pause, RESUME: self._resume, RETRY: self._retry, ACK: self._ack,
                UNLOCK_PROTECTIVE_STOP: self._unlock}
        out: dict[str, Callable[[str, bytes | None], object]] = {
            keys.operator_key(c, name): (lambda p, b, n=name, f=fn: self.act(n, f, b)) for name, fn in acts.items()}
        out[keys.recent_jobs_key(c)] = self.on_jobs
        out[keys.job_picture_key(c)] = self.on_picture
        return out

    # -- the actions

    def _reply(self, action: str, ok: bool, detail: str) -> OperatorReply:
        return OperatorReply(cell_id=self.cell_id, stamp_ns=self.clock.wall_ns(), action=action, ok=ok, detail=detail,
                             paused=self.pause.paused)

    def act(self, action: str, fn: Callable[[OperatorRequest], tuple[bool, str]], payload: bytes | None) -> OperatorReply:
        try:
            req = OperatorRequest.model_validate_json(payload or b"")
        except ValidationError as e:
            first = e.errors()[0] if e.errors() else {"msg": str(e)}
            return self._reply(action, False, f"malformed OperatorRequest: {first['msg']}")
        if req.cell_id != self.cell_id:
            return self._reply(action, False, f"request for cell {req.cell_id!r}; this is {self.cell_id!r}")
        with self._lock:
            try:
                ok, detail = fn(req)
            except Exception as e:  # the journal refused, the driver failed: say so, keep serving
                log.error("operator %s: %s failed: %s", req.identity, action, e)
                ok, detail = False, f"{action} failed: {e}"
            try:
                self.journal.log_operator(req.identity, action, req.target, req.note, ok, detail)
            except Exception as e:
                log.error("cannot keep operator %s's %s in the journal: %s", req.identity, action, e)
        log.warning("operator %s: %s%s -> %s: %s%s", req.identity, action, f" {req.target}" if req.target else "",
                    "done" if ok else "refused", detail, f" ({req.note})" if req.note else "")
        return self._reply(action, ok, detail)

    def _pause(self, req: OperatorRequest) -> tuple[bool, str]:
        if self.pause.paused:
            return True, "already paused"
        self.pause.set(True, req.identity)
        running = self._current_job()
        return True, (f"paused: {running} finishes, new deliveries wait queued" if running
                      else "paused: new deliveries wait queued")

    def _resume(self, req: OperatorRequest) -> tuple[bool, str]:
        if not self.pause.paused:
            return True, "not paused"
        self.pause.set(False, req.identity)
        return True, f"resumed: {self.jobs.qsize()} queued job(s) run in arrival order"

    def _retry(self, req: OperatorRequest) -> tuple[bool, str]:
        if req.target is None:
            return False, "retry needs the delivery id as target"
        running = self._current_job()
        if running is not None:
            return False, f"{running} is running: retry once it has ended"
        try:
            rec = self.journal.retry(req.target, req.identity)
        except KeyError:
            return False, f"unknown delivery {req.target!r}"
        except ValueError as e:
            return False, str(e)
        self.board.publish(rec)
        self.jobs.put(rec.delivery_id)
        log.info("%s: attempt %d queued by operator %s", rec.job_id, rec.attempt, req.identity)
        return True, f"{rec.job_id} attempt {rec.attempt} queued" + (" (paused: waits for resume)"
                                                                     if self.pause.paused else "")

    def _ack(self, req: OperatorRequest) -> tuple[bool, str]:
        if req.target is None:
            return False, "ack needs the alarm id as target"
        return True, f"alarm {req.target} acknowledged"

    def _unlock(self, req: OperatorRequest) -> tuple[bool, str]:
        try:
            st = self.arm.state()
        except ArmError as e:
            return False, f"controller not reachable: {e}"
        if st.emergency_stopped:
            return False, "emergency stop: release it on the pendant first (an unlock does not clear it)"
        if not st.protective_stopped:
            return True, "no protective stop to unlock"
        self.arm.unlock_protective_stop()
        deadline_s = self.clock.monotonic_s() + UNLOCK_CONFIRM_S
        while True:  # the controller may refuse (a real one does within 5 s of the stop): look
            try:
                if not self.arm.state().protective_stopped:
                    return True, "protective stop unlocked; the arm retreats straight up before the next job"
            except ArmError as e:
                log.debug("after the unlock: %s", e)
            if self.clock.monotonic_s() > deadline_s:
                return False, ("the controller still reports the protective stop (it refuses an unlock within "
                               "5 s of the stop): inspect the cause, then try again")
            time.sleep(0.02)

    # -- history

    def on_jobs(self, parameters: str, payload: bytes | None) -> JobHistory | None:
        try:
            req = JobsRequest.model_validate_json(payload or b"")
        except ValidationError:
            return None
        if req.cell_id != self.cell_id:
            return None
        jobs = tuple(entry(r, self._picture_path(r.job_id).is_file()) for r in self.journal.recent(req.limit))
        return JobHistory(cell_id=self.cell_id, stamp_ns=self.clock.wall_ns(), jobs=jobs, paused=self.pause.paused)

    def on_picture(self, parameters: str, payload: bytes | None) -> bytes | None:
        try:
            req = PictureRequest.model_validate_json(payload or b"")
        except ValidationError:
            return None
        if req.cell_id != self.cell_id:
            return None
        try:
            return self._picture_path(req.job_id).read_bytes()
        except OSError:
            return None


def wait_while_paused(pause: PauseGate, stop: threading.Event, idle: threading.Event) -> bool:
    """The worker's gate before it takes a job: True while paused (it waits a tick, idle)."""
    if not pause.paused:
        return False
    idle.set()
    stop.wait(0.1)
    return True

