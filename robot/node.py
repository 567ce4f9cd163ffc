"""The robot agent: deliveries in, one pick-and-load job each, JobStatus out (`pickcell robot`).

Threads (the Zenoh callbacks only enqueue or store; nothing blocks in them):
- intake: journals each DeliveryEvent (idempotent by `delivery_id`), publishes `queued` for a new
  one, and re-publishes the job's current JobStatus for a repeated one. That re-publication is the
  delivery's acknowledgement (see `schemas.cell.DeliveryEvent`).
- worker: runs the jobs one at a time, in arrival order (steps 1-6 of issue 4). Every state
  change is committed to the journal before it is published and before the motion it announces.
- supervisor: keeps the driver alive: restarts it with back-off when it died or lost the link,
  and kicks the controller watchdog between requests.
- state: RobotState at `robot.state_rate_hz`, with the agent's health (`intake_running`,
  `threads_down`, `attention`, `rejected_payloads`).
Each runs under `robot.threads.Supervised`: an unexpected exception is logged and counted and the
thread restarted; while the intake or the worker is down the liveliness token is withdrawn.

Hostile input never reaches the threads: payloads are size-checked before they are parsed
(`[limits]`), the models refuse non-finite numbers and unsafe ids, frames of another cell, from
the future or with too many detections are refused and counted, the callback's intake queue is
bounded (a copy of a delivery already waiting is coalesced; a sender re-sends anything dropped),
and deliveries beyond `[pick] max_queued` waiting jobs are rejected with "queue full".

Safety rules kept here: no motion unless every check passed (zone, detection freshness, settled,
confidence, finite poses, the controller's own isPoseWithinSafetyLimits and
getInverseKinematicsHasSolution, the arm's readiness); after any stop, reset, reconnect during
motion or restart, the agent never resumes towards its last target: it re-reads the actual pose
and retreats straight up at reduced speed, or does not move at all. That recovery runs at once —
in the failing job, after a protective-stop reset, after a restart, or (a retreat that had to wait
for the controller) in the worker between jobs — never inside a job's checks: a rejected delivery
moves nothing. A control program that ended while idle is restored without any motion. When no safe retreat is possible the agent sets
`attention` on RobotState and rejects every job until an operator clears it
(`operator/clear-attention`).
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from robot import planner
from robot.arm import Arm, ArmConnectionLost, ArmState, ProtectiveStop
from robot.journal import JobRecord, Journal
from robot.threads import Supervised, down
from schemas import keys
from schemas.base import now_ns
from schemas.bus import Bus, Handle
from schemas.cell import DeliveryEvent, JobState, JobStatus
from schemas.config import CellConfig
from schemas.errors import ArmError, BusError
from schemas.operator import CLEAR_ATTENTION, OperatorReply, OperatorRequest
from schemas.robot import RobotState
from schemas.vision import Detection, DetectionFrame

log = logging.getLogger(__name__)

# Steps of a job, in order. Those under `queued` move nothing; "picking"/"loading" may be mid-motion.
PICK_STEPS = ("approach", "descend", "grip", "lift")
LOAD_STEPS = ("mill_ready", "door_open", "to_mill", "place", "release", "retreat", "clamp", "door_close",
              "cycle_start")


_KEEP_TIMINGS = 1000  # deliveries whose latency instrumentation is kept in memory
INTAKE_QUEUE_MAX = 256  # distinct deliveries waiting for the intake thread; beyond it a copy is dropped


class JobRejected(Exception):
    """A check failed before any motion: the job is rejected with this reason."""


class JobStopped(Exception):
    """The agent is shutting down."""


@dataclass
class _Plan:
    frame: DetectionFrame
    detection: Detection
    grasp: planner.GraspPlan


def dist_m(a: Sequence[float], b: Sequence[float]) -> float:
    return math.dist(a[:3], b[:3])


def finite(values: Sequence[float] | None) -> bool:
    return values is not None and all(math.isfinite(float(v)) for v in values)


class RobotAgent:
    """See the module docstring. `start()` / `stop()`, or use as a context manager."""

    def __init__(self, cfg: CellConfig, bus: Bus, arm: Arm, journal: Journal, *, dry_run: bool = False) -> None:
        self.cfg = cfg
        self.bus = bus
        self.arm = arm
        self.journal = journal
        self.dry_run = dry_run
        self.cell_id = cfg.cell.id
        self.counters: collections.Counter[str] = collections.Counter()
        self.first_motion_ns: dict[str, int] = {}  # delivery_id -> wall clock when its first move was sent
        self.arrival_s: dict[str, float] = {}  # delivery_id -> monotonic time its first copy arrived
        self.timings_s: dict[str, dict[str, float]] = {}  # delivery_id -> latency breakdown (instrumentation)
        self._deliveries: queue.Queue[DeliveryEvent] = queue.Queue()
        self._pending_ids: set[str] = set()  # delivery ids waiting in _deliveries (bounded, coalesced)
        self._intake_lock = threading.Lock()
        self._warned: set[str] = set()
        self._last_state: ArmState | None = None  # the state loop's newest reading
        self._attention: str | None = None  # set: the arm needs an operator; every job is rejected
        self._next_recovery_s = 0.0
        self._token: Handle | None = None
        self._token_lock = threading.Lock()
        self._supervised: list[Supervised] = []
        self._jobs: queue.Queue[str] = queue.Queue()
        self._frame: DetectionFrame | None = None
        self._frame_cond = threading.Condition()
        self._preview_jpeg: bytes | None = None  # the vision agent's newest annotated preview
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._handles: list = []
        self._interrupted: list[JobRecord] = []
        self.current_job_id: str | None = None
        self._step: str | None = None
        self._needs_retreat = False
        self._mill_checked_gen = -1
        self._mill_reason: str | None = None
        self.idle = threading.Event()  # set while the worker waits for a job (tests, bench)
        self._t_breakdown: tuple | None = None
        self._timing_lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle

    def __enter__(self) -> RobotAgent:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        self._attention = self.journal.flag("attention")
        if self._attention:
            log.error("arm needs attention (journaled before the restart): %s; every job is rejected until an "
                      "operator clears it (%s)", self._attention, keys.operator_key(self.cell_id, CLEAR_ATTENTION))
        # Resolve the journal before any new delivery can be enqueued, so arrival order is kept.
        for rec in self.journal.unfinished():
            if rec.state == JobState.QUEUED:
                log.info("journal: re-queueing %s (delivery %s)", rec.job_id, rec.delivery_id)
                self._jobs.put(rec.delivery_id)
            else:
                log.warning("journal: %s was %s at step %s when the agent stopped", rec.job_id, rec.state.value,
                            rec.step)
                self._interrupted.append(rec)
        lim = self.cfg.limits
        self._set_token(True)
        self._handles.append(self.bus.subscribe(keys.detections_key(self.cell_id), DetectionFrame, self._on_frame,
                                                max_bytes=lim.detection_frame_bytes))
        self._handles.append(self.bus.subscribe(keys.delivery_key(self.cell_id), DeliveryEvent, self._on_delivery,
                                                max_bytes=lim.delivery_event_bytes))
        self._handles.append(self.bus.subscribe_bytes(keys.preview_key(self.cell_id), self._on_preview,
                                                      max_bytes=lim.preview_bytes))
        self._handles.append(self.bus.queryable(keys.operator_key(self.cell_id, CLEAR_ATTENTION),
                                                self._on_clear_attention, max_bytes=lim.query_bytes))
        rc = self.cfg.robot
        for name, fn in (("supervisor", self._supervise), ("intake", self._intake), ("worker", self._work),
                         ("state", self._publish_state_loop)):
            t = Supervised(f"robot-{name}", fn, self._stop, on_change=self._on_thread_change, quiet=(JobStopped,),
                           backoff_initial_s=rc.reconnect_initial_s, backoff_max_s=rc.reconnect_max_s)
            self._supervised.append(t)
            t.start()
            self._threads.append(t.thread)
        log.info("robot agent for cell %s started (dry_run=%s)", self.cell_id, self.dry_run)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=10.0)
        for h in self._handles:
            h.undeclare()
        self._handles.clear()
        self._set_token(False)
        self.arm.close()

    @property
    def rejected_payloads(self) -> int:
        """Payloads refused at the bus (size, schema) and by the agent (cell, clock, detection count)."""
        return sum(self.bus.rejected.values()) + self.counters["rejected_frames"] + \
            self.counters["rejected_deliveries"]

    @property
    def attention(self) -> str | None:
        return self._attention

    @property
    def threads_down(self) -> tuple[str, ...]:
        return down(self._supervised)

    def _set_token(self, alive: bool) -> None:
        """The liveliness token is held while the agent takes deliveries (intake and worker up)."""
        with self._token_lock:
            if alive and self._token is None and not self._stop.is_set():
                try:
                    self._token = self.bus.liveliness_token(keys.alive_key(self.cell_id, "robot", "arm"))
                except Exception as e:  # the bus may be reconnecting; the next change tries again
                    log.warning("cannot declare the liveliness token: %s", e)
            elif not alive and self._token is not None:
                self._token.undeclare()
                self._token = None

    def _on_thread_change(self, name: str, running: bool) -> None:
        if not running:
            self.counters[f"thread_crashes.{name}"] += 1
            log.error("%s is down: %s", name, "deliveries are not acknowledged until it restarts"
                      if name == "robot-intake" else "restarting it")
        if name in ("robot-intake", "robot-worker"):
            self._set_token(running and not any(n in ("robot-intake", "robot-worker") for n in self.threads_down))

    def _count_rejection(self, counter: str, what: str, why: str) -> None:
        self.counters[counter] += 1
        level = logging.WARNING if what not in self._warned else logging.DEBUG
        self._warned.add(what)
        log.log(level, "rejected %s: %s (rejected so far: %d)", what, why, self.counters[counter])

    # ------------------------------------------------------------------ callbacks (enqueue only)

    def _frame_problem(self, frame: DetectionFrame) -> str | None:
        """Why a frame (subscribed or queried) is refused before it is even considered, or None."""
        if frame.cell_id != self.cell_id:
            return f"frame for cell {frame.cell_id!r} (this is cell {self.cell_id!r})"
        if len(frame.detections) > self.cfg.limits.max_detections:
            return f"{len(frame.detections)} detections > limits.max_detections {self.cfg.limits.max_detections}"
        ahead_s = (frame.stamp_ns - now_ns()) / 1e9
        if ahead_s > self.cfg.pick.max_clock_skew_s:
            return f"stamped {ahead_s:.2f} s in the future > pick.max_clock_skew_s {self.cfg.pick.max_clock_skew_s}"
        return None

    def _on_frame(self, frame: DetectionFrame) -> None:
        problem = self._frame_problem(frame)
        if problem is not None:
            self._count_rejection("rejected_frames", "DetectionFrame", problem)
            return
        with self._frame_cond:  # latest wins
            if self._frame is None or frame.stamp_ns >= self._frame.stamp_ns:
                self._frame = frame
            self._frame_cond.notify_all()

    def _on_delivery(self, event: DeliveryEvent) -> None:
        if event.cell_id != self.cell_id:
            self._count_rejection("rejected_deliveries", "DeliveryEvent",
                                  f"delivery {event.delivery_id} for cell {event.cell_id!r} (this is {self.cell_id!r})")
            return
        with self._intake_lock:
            if event.delivery_id in self._pending_ids:
                self.counters["coalesced_deliveries"] += 1  # the waiting copy's answer acknowledges this one too
                return
            if len(self._pending_ids) >= INTAKE_QUEUE_MAX:
                self._count_rejection("rejected_deliveries", "DeliveryEvent (intake full)",
                                      f"{INTAKE_QUEUE_MAX} deliveries wait for the intake; the sender re-sends")
                return
            self._pending_ids.add(event.delivery_id)
        with self._timing_lock:
            if len(self.arrival_s) > _KEEP_TIMINGS:  # instrumentation only: keep the newest
                for d in list(self.arrival_s)[: _KEEP_TIMINGS // 2]:
                    self.arrival_s.pop(d, None)
                    self.first_motion_ns.pop(d, None)
                    self.timings_s.pop(d, None)
            self.arrival_s.setdefault(event.delivery_id, time.monotonic())
        self._deliveries.put(event)

    # ------------------------------------------------------------------ intake (acknowledgement)

    def _intake(self) -> None:
        while not self._stop.is_set():
            try:
                ev = self._deliveries.get(timeout=0.1)
            except queue.Empty:
                continue
            with self._intake_lock:
                self._pending_ids.discard(ev.delivery_id)
            rec, created = self.journal.create(ev.delivery_id, ev.label, ev.stamp_ns)
            if created:
                self.counters["deliveries"] += 1
                waiting = self._jobs.qsize()
                if waiting >= self.cfg.pick.max_queued:
                    self.counters["queue_full"] += 1
                    rec = self.journal.update(ev.delivery_id, state=JobState.REJECTED,
                                              reason=f"queue full: {waiting} deliveries already waiting "
                                                     f"(pick.max_queued {self.cfg.pick.max_queued})")
                    log.warning("delivery %s -> %s rejected: %s", ev.delivery_id, rec.job_id, rec.reason)
                    self._publish(rec)
                    continue
                log.info("delivery %s -> %s queued", ev.delivery_id, rec.job_id)
                self._publish(rec)
                self._jobs.put(ev.delivery_id)
            else:
                self.counters["duplicate_deliveries"] += 1
                log.info("delivery %s repeated: re-publishing %s %s (acknowledgement)", ev.delivery_id,
                         rec.job_id, rec.state.value)
                self._publish(rec)

    def _publish(self, rec: JobRecord) -> None:
        try:
            msg = JobStatus(cell_id=self.cell_id, stamp_ns=now_ns(), job_id=rec.job_id, delivery_id=rec.delivery_id,
                            state=rec.state, reason=rec.reason, step=rec.step,
                            grasp_pose_base=tuple(rec.grasp_pose) if rec.grasp_pose else None, cycle_s=rec.cycle_s)
            key = keys.job_key(self.cell_id, rec.job_id)
        except (ValidationError, BusError) as e:  # a journal row from before the id checks, say
            self._count_rejection("unpublishable_jobs", f"JobStatus of {rec.job_id!r}", str(e).splitlines()[0])
            return
        try:
            self.bus.publish(key, msg, reliable=True)
        except Exception as e:  # zenoh's own error while the router is away: the sender asks again
            log.warning("publishing %s %s failed: %s", rec.job_id, rec.state.value, e)

    def _set(self, rec: JobRecord, state: JobState | None = None, **kw: object) -> JobRecord:
        new = self.journal.update(rec.delivery_id, state=state, **kw)  # type: ignore[arg-type]
        if state is not None and state != rec.state:
            log.info("%s: %s -> %s%s", rec.job_id, rec.state.value, state.value,
                     f" ({new.reason})" if new.reason and state in (JobState.FAILED, JobState.REJECTED) else "")
            self._publish(new)
        return new

    # ------------------------------------------------------------------ supervisor

    def _supervise(self) -> None:
        rc = self.cfg.robot
        kick_period_s = 1.0 / (3.0 * rc.watchdog_min_hz)
        backoff_s = rc.reconnect_initial_s
        while not self._stop.is_set():
            if not self.arm.connected:
                if self.arm.ensure_connected():
                    log.info("arm connected (generation %d)", self.arm.generation)
                    backoff_s = rc.reconnect_initial_s
                else:
                    log.warning("arm not reachable; retrying in %.1f s", backoff_s)
                    self._stop.wait(backoff_s)
                    backoff_s = min(2.0 * backoff_s, rc.reconnect_max_s)
                    continue
            try:
                self.arm.kick()
            except ArmError as e:
                log.warning("watchdog kick failed: %s", e)
            self._stop.wait(kick_period_s)

    # ------------------------------------------------------------------ state

    def _publish_state_loop(self) -> None:
        period_s = 1.0 / self.cfg.robot.state_rate_hz
        key = keys.robot_state_key(self.cell_id)
        while not self._stop.wait(period_s):
            try:
                st = self.arm.state()
            except ArmError:
                st = ArmState(connected=False)
            self._last_state = st
            down_now = self.threads_down
            fields = dict(cell_id=self.cell_id, stamp_ns=now_ns(), connected=st.connected,
                          robot_mode=st.robot_mode, safety_mode=st.safety_mode, runtime_state=st.runtime_state,
                          digital_in_bits=st.digital_in_bits, digital_out_bits=st.digital_out_bits,
                          current_job_id=self.current_job_id, intake_running="robot-intake" not in down_now,
                          threads_down=down_now, attention=self._attention,
                          rejected_payloads=self.rejected_payloads)
            poses = dict(tcp_pose_rotvec=tuple(st.tcp_pose) if st.tcp_pose else None,
                         joints_rad=tuple(st.q_rad) if st.q_rad else None)
            try:
                msg = RobotState(**fields, **poses)
            except ValidationError:  # a non-finite reading from the controller: say so, without it
                self.counters["nonfinite_states"] += 1
                msg = RobotState(**fields)
            try:
                self.bus.publish(key, msg)
            except Exception as e:  # zenoh's own error while the router is away
                log.debug("publishing the robot state failed: %s", e)

    # ------------------------------------------------------------------ operator

    def _on_clear_attention(self, parameters: str, payload: bytes | None) -> OperatorReply:
        """`operator/clear-attention`: the operator vouches that the arm is clear; jobs are taken again."""
        try:
            req = OperatorRequest.model_validate_json(payload or b"")
        except ValidationError as e:
            first = e.errors()[0] if e.errors() else {"msg": str(e)}
            return OperatorReply(cell_id=self.cell_id, stamp_ns=now_ns(), action=CLEAR_ATTENTION, ok=False,
                                 detail=f"malformed OperatorRequest: {first['msg']}")
        if req.cell_id != self.cell_id:
            return OperatorReply(cell_id=self.cell_id, stamp_ns=now_ns(), action=CLEAR_ATTENTION, ok=False,
                                 detail=f"request for cell {req.cell_id!r}; this is {self.cell_id!r}")
        was = self._attention
        try:
            self.journal.set_flag("attention", None)
        except Exception as e:
            log.error("cannot clear the journaled attention flag: %s", e)
            return OperatorReply(cell_id=self.cell_id, stamp_ns=now_ns(), action=CLEAR_ATTENTION, ok=False,
                                 detail=f"the journal refused the change: {e}")
        self._attention = None
        self._needs_retreat = False
        self.counters["attention_cleared"] += 1
        log.warning("operator %s cleared attention (%s)%s", req.identity, was or "none was set",
                    f": {req.note}" if req.note else "")
        return OperatorReply(cell_id=self.cell_id, stamp_ns=now_ns(), action=CLEAR_ATTENTION, ok=True,
                             detail=f"cleared: {was}" if was else "nothing to clear")

    def _latch_attention(self, reason: str) -> None:
        self._attention = reason
        try:
            self.journal.set_flag("attention", reason)  # a restart must not forget it
        except Exception as e:
            log.error("cannot journal the attention flag: %s", e)
        self.counters["attention"] += 1
        log.error("arm needs attention: %s; every job is rejected until an operator clears it "
                  "(%s)", reason, keys.operator_key(self.cell_id, CLEAR_ATTENTION))

    # ------------------------------------------------------------------ worker

    def _work(self) -> None:
        if self._interrupted:
            self._resolve_interrupted()
        while not self._stop.is_set():
            self._recover_between_jobs()
            try:
                delivery_id = self._jobs.get_nowait()
            except queue.Empty:
                self.idle.set()
                try:
                    delivery_id = self._jobs.get(timeout=0.1)
                except queue.Empty:
                    continue
            self.idle.clear()
            rec = self.journal.get(delivery_id)
            if rec is None or rec.state.terminal:
                continue
            if self._needs_retreat and self._attention is None:
                # A retreat is owed (the controller was away when it was due): give the arm the
                # reconnect time to come back and do it now, before this job starts.
                self._recover_now(self.cfg.robot.reconnect_timeout_s)
            try:  # the state loop's reading may be old (this process was stopped, say): a fresh one
                self._recover_between_jobs(self.arm.state())
            except ArmError as e:
                log.debug("state before %s: %s", rec.job_id, e)
            try:
                self._run_job(rec)
            except JobStopped:
                return
            except Exception as e:  # a bug: the job must still end, and the arm be made safe
                log.exception("%s: unexpected error", rec.job_id)
                self.counters["job_errors"] += 1
                self._needs_retreat = self._needs_retreat or self._step is not None
                self._halt()
                current = self.journal.get(rec.delivery_id) or rec
                if not current.state.terminal:
                    self._set(current, JobState.FAILED, reason=f"internal error during {self._step or 'checks'}: "
                                                              f"{type(e).__name__}: {e}")
                if self._needs_retreat:
                    self._recover_now(self.cfg.robot.reconnect_timeout_s)
            finally:
                self.current_job_id = None

    def wait_idle(self, timeout_s: float) -> bool:
        """True once the worker has no job running or queued (for tests and the bench)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.idle.is_set() and self._jobs.empty() and self._deliveries.empty():
                return True
            time.sleep(0.01)
        return False

    # -- recovery after a restart

    def _resolve_interrupted(self) -> None:
        for rec in self._interrupted:
            self.current_job_id = rec.job_id
            if self._loaded_unambiguously(rec):
                self._set(rec, JobState.LOADED, reason="recovered after restart: the mill reports the cycle")
                continue
            self._needs_retreat = True
            what = self._recover_now(self.cfg.robot.reconnect_timeout_s)
            self._set(rec, JobState.FAILED,
                      reason=f"interrupted: needs attention (agent restarted during {rec.state.value}/{rec.step}; "
                             f"{what})")
        self._interrupted.clear()
        self.current_job_id = None

    def _loaded_unambiguously(self, rec: JobRecord) -> bool:
        if rec.state != JobState.LOADING or rec.step != "cycle_start":
            return False
        if not self._wait_arm(self.cfg.robot.reconnect_timeout_s):
            return False
        try:
            st = self.arm.state()
        except ArmError:
            return False
        m = self.cfg.mill
        return st.din(m.busy_input_bit) or st.din(m.cycle_complete_input_bit)

    # -- one job

    def _run_job(self, rec: JobRecord) -> None:
        self.current_job_id = rec.job_id
        self._step = None
        t_start = time.monotonic()
        try:
            plan = self._prepare(rec)
            t_checked = time.monotonic()
        except JobRejected as e:
            self._set(rec, JobState.REJECTED, reason=str(e))
            return
        if self.dry_run:
            log.info("%s dry run: would approach %s, grasp %s", rec.job_id, _fmt(plan.grasp.approach_pose),
                     _fmt(plan.grasp.grasp_pose))
            self._set(rec, JobState.REJECTED, reason="dry run: every check passed, nothing moved",
                      grasp_pose=plan.grasp.grasp_pose)
            return
        try:
            rec = self._set(rec, JobState.PICKING, step="approach", grasp_pose=plan.grasp.grasp_pose, started=True)
            with self._timing_lock:
                t_arrival = self.arrival_s.get(rec.delivery_id, t_start)
            self._t_breakdown = (rec.delivery_id, t_arrival, t_start, t_checked, time.monotonic())
            rec = self._pick(rec, plan.grasp)
            rec = self._set(rec, JobState.LOADING, step="mill_ready")
            rec = self._load(rec)
            self._set(rec, JobState.LOADED, step="done")
        except ProtectiveStop as e:
            self._set(rec, JobState.FAILED, reason=f"protective stop during {self._step}: {e}")
            self._after_protective_stop()
        except ArmConnectionLost as e:
            self._needs_retreat = True
            self._set(rec, JobState.FAILED, reason=f"controller connection lost during {self._step}: {e}")
            self._recover_now(self.cfg.robot.reconnect_timeout_s)  # at once: when the driver is back
        except JobStopped:
            self._needs_retreat = True
            self._halt()
            self._set(rec, JobState.FAILED, reason=f"interrupted: needs attention (agent stopped during {self._step})")
            raise
        except ArmError as e:
            self._needs_retreat = True
            self._halt()
            self._set(rec, JobState.FAILED, reason=f"{e} (during {self._step})")
            self._recover_now(self.cfg.robot.reconnect_timeout_s)

    def _halt(self) -> None:
        try:
            self.arm.stop_linear(self.cfg.robot.accel_mps2)
        except ArmError as e:
            log.warning("stopL failed: %s", e)

    # -- checks (no motion before they all pass)

    def _prepare(self, rec: JobRecord) -> _Plan:
        """Every check, in order; nothing here moves the arm (a rejected delivery moves nothing)."""
        he = self.cfg.handeye
        if self._attention is not None:
            raise JobRejected(f"arm needs attention: {self._attention} (an operator must clear it)")
        if not self._wait_arm(self.cfg.robot.reconnect_timeout_s):
            raise JobRejected(f"arm not ready: controller unreachable for {self.cfg.robot.reconnect_timeout_s:.0f} s")
        if self._needs_retreat:
            raise JobRejected("arm not ready: its recovery retreat has not been possible yet")
        self._check_mill_poses()
        frame, det = self._wait_detection(rec)
        if frame.frame_id == "camera" and he.calibration_status == "failed":
            raise JobRejected(f"hand-eye calibration {he.calibration_id or '?'} failed its gate: not picking")
        st = self._ready_state()
        try:
            grasp = planner.plan_grasp(det, frame, self.cfg, st.tcp_pose or (0, 0, 0, math.pi, 0, 0))
        except ValueError as e:
            raise JobRejected(str(e)) from None
        reason = planner.check_plan(grasp, now_ns(), self.cfg.pick)
        if reason:
            raise JobRejected(reason)
        if self._attention is not None or self._needs_retreat:  # raised meanwhile (a stop while checking)
            raise JobRejected(f"arm not ready: {self._attention or 'a recovery retreat is owed'}")
        for name, pose, (safe, ik) in zip(("approach", "grasp"), (grasp.approach_pose, grasp.grasp_pose),
                                          self.arm.check_targets([grasp.approach_pose, grasp.grasp_pose]),
                                          strict=True):
            if not safe:
                raise JobRejected(f"{name} pose {_fmt(pose)} is not within the controller's safety limits")
            if not ik:
                raise JobRejected(f"{name} pose {_fmt(pose)} has no inverse-kinematics solution")
        if self._mill_reason:
            raise JobRejected(self._mill_reason)
        self._ready_state()  # once more, right before the first motion
        return _Plan(frame, det, grasp)

    def _ready_state(self) -> ArmState:
        try:
            st = self.arm.state()
        except ArmError as e:
            raise JobRejected(f"arm not ready: {e}") from None
        if not st.connected:
            raise JobRejected("arm not ready: controller not connected")
        if st.protective_stopped:
            raise JobRejected("arm not ready: protective stop")
        if st.emergency_stopped:
            raise JobRejected("arm not ready: emergency stop")
        if not st.program_running:
            raise JobRejected("arm not ready: control program not running")
        if st.tcp_pose is None:
            raise JobRejected("arm not ready: no TCP pose")
        try:
            remote = self.arm.in_remote_control()
        except ArmError as e:
            raise JobRejected(f"arm not ready: {e}") from None
        if not remote:
            raise JobRejected("arm not ready: not in remote control")
        return st

    def _mill_poses(self) -> list[list[float]]:
        m = self.cfg.mill
        vise = list(m.vise_pose)
        return [list(p) for p in m.waypoints_pose] + [planner.offset_pose_z(vise, self.cfg.pick.approach_height_m),
                                                       vise]

    def _check_mill_poses(self) -> None:
        """The configured mill poses are static: check them once per controller connection."""
        if self._mill_checked_gen == self.arm.generation:
            return
        self._mill_reason = None
        poses = self._mill_poses()
        try:
            results = self.arm.check_targets(poses)
        except ArmError as e:
            raise JobRejected(f"arm not ready: {e}") from None
        for pose, (safe, ik) in zip(poses, results, strict=True):
            if not safe:
                self._mill_reason = f"mill pose {_fmt(pose)} is not within the controller's safety limits"
            elif not ik:
                self._mill_reason = f"mill pose {_fmt(pose)} has no inverse-kinematics solution"
            if self._mill_reason:
                log.error("%s", self._mill_reason)
                break
        self._mill_checked_gen = self.arm.generation

    def _wait_detection(self, rec: JobRecord) -> tuple[DetectionFrame, Detection]:
        """A settled, fresh, confident detection newer than the delivery, within detection_timeout_s."""
        pick = self.cfg.pick
        min_stamp_ns = rec.delivery_ns - int(pick.detection_lead_s * 1e9)
        deadline = time.monotonic() + pick.detection_timeout_s
        next_query = time.monotonic()
        last_reason = "no detection"
        while True:
            if self._stop.is_set():
                raise JobStopped()
            with self._frame_cond:
                frame = self._frame
            candidates = [frame] if frame is not None else []
            if time.monotonic() >= next_query and not self._usable(frame, rec, min_stamp_ns)[0]:
                next_query = time.monotonic() + 1.0
                try:
                    for f in self.bus.query(keys.latest_key(self.cell_id), DetectionFrame, timeout_s=0.2,
                                            max_bytes=self.cfg.limits.detection_frame_bytes):
                        problem = self._frame_problem(f)
                        if problem is None:
                            candidates.append(f)
                        else:
                            self._count_rejection("rejected_frames", "DetectionFrame (vision/latest)", problem)
                except Exception as e:  # the bus may be reconnecting; the subscription still works
                    log.debug("query %s: %s", keys.latest_key(self.cell_id), e)
            for f in sorted(candidates, key=lambda f: -f.stamp_ns):
                det, reason = self._usable(f, rec, min_stamp_ns)
                if det is not None:
                    return f, det
                last_reason = reason
            left = deadline - time.monotonic()
            if left <= 0:
                raise JobRejected(f"{last_reason} within detection_timeout_s {pick.detection_timeout_s:.1f}")
            with self._frame_cond:
                if self._frame is frame:
                    self._frame_cond.wait(min(left, 0.2))

    def _usable(self, frame: DetectionFrame | None, rec: JobRecord, min_stamp_ns: int) -> tuple[Detection | None, str]:
        what = rec.label or "any object"
        if frame is None:
            return None, f"no detection of {what}"
        if frame.stamp_ns < min_stamp_ns:
            return None, f"no detection of {what} newer than the delivery"
        det = planner.select_detection(frame, rec.label)
        if det is None:
            return None, f"no detection of {what}"
        pick = self.cfg.pick
        if det.confidence < pick.min_confidence:
            return None, f"low confidence: {det.confidence:.2f} < min_confidence {pick.min_confidence:.2f}"
        if not det.settled:
            return None, "unsettled detection: the part is still moving or the filter has not converged"
        age_s = (now_ns() - frame.stamp_ns) / 1e9
        if age_s > pick.max_detection_age_s:
            return None, f"stale detection: {age_s:.2f} s old > max_detection_age_s {pick.max_detection_age_s:.2f}"
        return det, ""

    # -- motion primitives

    def _check_stop(self) -> None:
        if self._stop.is_set():
            raise JobStopped()

    def _poll_state(self) -> ArmState:
        st = self.arm.state()
        if not st.connected:
            raise ArmConnectionLost("controller not connected")
        if st.protective_stopped:
            raise ProtectiveStop(f"safety status bits 0x{st.safety_status_bits:x}, safety mode {st.safety_mode}")
        if st.emergency_stopped:
            raise ProtectiveStop(f"emergency stop (safety status bits 0x{st.safety_status_bits:x})")
        if not st.program_running:
            raise ArmError("the control program stopped")
        return st

    def _move(self, pose: Sequence[float], *, speed_factor: float = 1.0, joint: bool = False) -> None:
        """One motion to `pose`, polled to the end. `joint`: a joint-space transfer (moveJ_IK)."""
        rc = self.cfg.robot
        pose = [float(v) for v in pose]
        if len(pose) != 6 or not finite(pose):
            raise ArmError(f"refusing to move to a non-finite or malformed pose {pose}")
        self._check_stop()
        if self.current_job_id is not None:
            d = self.current_job_id.removeprefix("job-")
            with self._timing_lock:
                self.first_motion_ns.setdefault(d, now_ns())
        breakdown, self._t_breakdown = self._t_breakdown, None
        if joint:
            self.arm.move_joint_to_pose(pose, rc.joint_speed_radps * speed_factor, rc.joint_accel_radps2 * speed_factor)
        else:
            self.arm.move_linear(pose, rc.speed_mps * speed_factor, rc.accel_mps2 * speed_factor)
        self.counters["moves"] += 1
        if breakdown is not None:
            did, t_arr, t_start, t_checked, t_journal = breakdown
            t_cmd = time.monotonic()
            b = {"queue_s": t_start - t_arr, "detection_and_checks_s": t_checked - t_start,
                 "journal_and_publish_s": t_journal - t_checked, "move_command_s": t_cmd - t_journal,
                 "arrival_to_command_s": t_cmd - t_arr}
            with self._timing_lock:
                self.timings_s[did] = b
            log.info("%s first motion commanded %.1f ms after the delivery arrived (%s)", self.current_job_id,
                     1e3 * b["arrival_to_command_s"],
                     ", ".join(f"{k.removesuffix('_s')} {1e3 * v:.1f} ms" for k, v in b.items()
                               if k != "arrival_to_command_s"))
        t0 = time.monotonic()
        period_s = 1.0 / rc.move_poll_hz
        idle_since: float | None = None
        while True:
            st = self._poll_state()
            now = time.monotonic()
            d = dist_m(st.tcp_pose or pose, pose)
            if st.async_running:
                idle_since = None
            elif d <= rc.position_tolerance_m:
                return
            elif idle_since is None:
                idle_since = now
            elif now - idle_since > 0.5:
                raise ArmError(f"move ended {d * 1000:.1f} mm short of its target {_fmt(pose)}")
            if now - t0 > rc.move_timeout_s:
                self._halt()
                raise ArmError(f"move timed out after {rc.move_timeout_s:.1f} s ({d * 1000:.1f} mm to go)")
            if self._stop.wait(period_s):
                raise JobStopped()

    def _wait_input(self, bit: int, value: bool, timeout_s: float, what: str) -> None:
        period_s = 1.0 / self.cfg.robot.move_poll_hz
        deadline = time.monotonic() + timeout_s
        while True:
            st = self._poll_state()
            if st.din(bit) == value:
                return
            if time.monotonic() > deadline:
                raise ArmError(f"timeout after {timeout_s:.1f} s waiting for {what} (input {bit} = {int(value)})")
            if self._stop.wait(period_s):
                raise JobStopped()

    def _step_to(self, rec: JobRecord, step: str) -> JobRecord:
        self._step = step
        if rec.step == step:
            return rec
        return self._set(rec, step=step)

    # -- pick

    def _on_preview(self, jpeg: bytes) -> None:
        self._preview_jpeg = jpeg  # latest-wins; a reference swap, no lock needed

    def picture_path(self, job_id: str) -> Path:
        """Where a job's picture is kept: beside the journal, `<journal>.pictures/<job_id>.jpg`."""
        return self.journal.path.with_name(self.journal.path.name + ".pictures") / f"{job_id}.jpg"

    def _keep_picture(self, rec: JobRecord) -> None:
        """The operator's record of the pick: the vision agent's annotated preview (≤ 2 Hz; the
        part lies still until the gripper reaches it) at the moment the pick starts."""
        jpeg = self._preview_jpeg
        if jpeg is None or str(self.journal.path) == ":memory:":
            return
        path = self.picture_path(rec.job_id)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(jpeg)
        except OSError as e:
            log.warning("%s: cannot keep the pick picture at %s: %s", rec.job_id, path, e)

    def _pick(self, rec: JobRecord, g: planner.GraspPlan) -> JobRecord:
        self._keep_picture(rec)
        gr = self.cfg.gripper
        self._step = "approach"
        st = self._poll_state()
        if st.dout(gr.close_output_bit):
            self.arm.set_output(gr.close_output_bit, False)  # open before descending
        self._move(g.approach_pose, joint=True)  # the transfer; descent and lift are straight lines
        rec = self._step_to(rec, "descend")
        self._move(g.grasp_pose)
        rec = self._step_to(rec, "grip")
        self.arm.set_output(gr.close_output_bit, True)
        try:
            self._wait_input(gr.held_input_bit, True, gr.close_timeout_s, "the gripper to confirm the part")
        except ProtectiveStop:
            raise
        except ArmError:
            # Nothing held: open again and leave straight up, then fail the job.
            self.arm.set_output(gr.close_output_bit, False)
            self._step = "lift"
            self._move(g.approach_pose)
            raise ArmError(f"gripper did not confirm the part (held input {gr.held_input_bit}) "
                           f"within close_timeout_s {gr.close_timeout_s:.1f}") from None
        rec = self._step_to(rec, "lift")
        self._move(g.approach_pose)
        return rec

    # -- load the mill

    def _load(self, rec: JobRecord) -> JobRecord:
        m, gr, pick = self.cfg.mill, self.cfg.gripper, self.cfg.pick
        self._step = "mill_ready"
        self._wait_input(m.busy_input_bit, False, m.cycle_timeout_s, "the mill to finish its cycle")
        if self._poll_state().dout(m.vise_clamp_output_bit):
            self.arm.set_output(m.vise_clamp_output_bit, False)
            self._wait_input(m.vise_clamped_input_bit, False, m.step_timeout_s, "the vise to open")
        rec = self._step_to(rec, "door_open")
        self.arm.set_output(m.door_open_output_bit, True)
        self._wait_input(m.door_open_input_bit, True, m.door_timeout_s, "the mill door to open")
        rec = self._step_to(rec, "to_mill")
        vise = list(m.vise_pose)
        above_vise = planner.offset_pose_z(vise, pick.approach_height_m)
        for wp in m.waypoints_pose:
            self._move(wp)
        self._move(above_vise)
        rec = self._step_to(rec, "place")
        self._move(vise)
        rec = self._step_to(rec, "release")
        self.arm.set_output(gr.close_output_bit, False)
        self._wait_input(gr.held_input_bit, False, gr.close_timeout_s, "the gripper to release the part")
        rec = self._step_to(rec, "retreat")
        self._move(above_vise)
        for wp in reversed(m.waypoints_pose):
            self._move(wp)
        rec = self._step_to(rec, "clamp")
        self.arm.set_output(m.vise_clamp_output_bit, True)
        self._wait_input(m.vise_clamped_input_bit, True, m.step_timeout_s, "the vise to clamp")
        rec = self._step_to(rec, "door_close")
        self.arm.set_output(m.door_open_output_bit, False)
        self._wait_input(m.door_closed_input_bit, True, m.door_timeout_s, "the mill door to close")
        rec = self._step_to(rec, "cycle_start")
        self.arm.set_output(m.cycle_start_output_bit, True)
        deadline = time.monotonic() + m.step_timeout_s
        while True:
            st = self._poll_state()
            if st.din(m.busy_input_bit) or st.din(m.cycle_complete_input_bit):
                break
            if time.monotonic() > deadline:
                self.arm.set_output(m.cycle_start_output_bit, False)
                raise ArmError(f"timeout after {m.step_timeout_s:.1f} s waiting for the mill to start its cycle "
                               f"(busy input {m.busy_input_bit} / complete input {m.cycle_complete_input_bit})")
            if self._stop.wait(1.0 / self.cfg.robot.move_poll_hz):
                raise JobStopped()
        self.arm.set_output(m.cycle_start_output_bit, False)
        return rec

    # -- stops, resets, reconnects

    def _wait_arm(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.arm.connected:
            if self._stop.is_set():
                raise JobStopped()
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True

    def _after_protective_stop(self) -> None:
        """Wait for the reset (or unlock it when configured), restore control, then retreat slowly."""
        self._needs_retreat = True
        rc = self.cfg.robot
        log.warning("protective stop: waiting for the reset%s", " (auto unlock)" if rc.auto_unlock_protective_stop else "")
        unlocked_at = 0.0
        while not self._stop.is_set():
            try:
                st = self.arm.state()
                if st.connected and not st.protective_stopped and not st.emergency_stopped:
                    break
                if st.connected and rc.auto_unlock_protective_stop and time.monotonic() - unlocked_at > 1.0:
                    unlocked_at = time.monotonic()
                    self.arm.unlock_protective_stop()
            except ArmError as e:
                log.debug("waiting for the reset: %s", e)
            self._stop.wait(0.1)
        if self._stop.is_set():
            raise JobStopped()
        log.info("protective stop cleared")
        self._recover_now(rc.reconnect_timeout_s)  # at once, so the arm is clear before anything else happens

    def _restore_control(self) -> None:
        try:
            st = self.arm.state()
            if st.connected and not st.program_running:
                log.info("control program not running: re-uploading it")
                self.arm.restart_control()
        except ArmError as e:
            log.warning("restoring control failed (%s): restarting the driver", e)
            self.arm.close()

    def _recover_between_jobs(self, st: ArmState | None = None) -> None:
        """Recovery between jobs, from the state loop's newest reading (or `st`): a control program
        that ended while idle (watchdog, a stop on the pendant) is restored — no motion: the arm was
        standing still, and the next job plans from its actual pose — and a retreat that was owed
        (the controller was away when a failed job wanted it) is done as soon as the arm is ready."""
        if self._attention is not None or (st is None and time.monotonic() < self._next_recovery_s):
            return
        st = st or self._last_state
        if st is None or not st.connected or st.protective_stopped or st.emergency_stopped:
            return
        self._next_recovery_s = time.monotonic() + 1.0  # a controller that is not ready: look again in 1 s
        if not st.program_running:
            log.warning("control program not running while idle (watchdog, pendant stop): restoring it")
            self._restore_control()
            self._last_state = None  # read again by the state loop before the next look
        if self._needs_retreat:
            self._recover_now(0.0)
            self._last_state = None

    def _recover_now(self, wait_s: float) -> str:
        """The owed retreat, now: wait up to `wait_s` for the controller, then `_retreat()`. Returns
        what happened, for the log and a failed job's reason. A retreat that is impossible latches
        `attention`; one the controller is not ready for stays owed (done between jobs)."""
        if not self._needs_retreat:
            return "arm not moved"
        try:
            if not self._wait_arm(wait_s):
                log.warning("retreat owed: the controller is not reachable yet")
                return "arm not moved: controller unreachable, retreat owed"
        except JobStopped:
            return "arm not moved: agent stopping"
        outcome = self._retreat()
        if outcome == "done":
            return "arm retreated"
        if outcome == "not ready":
            return "arm not moved: controller not ready, retreat owed"
        self._latch_attention(outcome)
        return f"arm not moved: needs attention ({outcome})"

    def _retreat(self) -> str:
        """Stop, re-read the actual pose, move straight up at reduced speed.

        Returns "done", "not ready" (stopped, disconnected: try again later), or the reason no safe
        retreat is possible (the operator must look)."""
        rc = self.cfg.robot
        try:
            self._halt()
            st = self.arm.state()
            if st.connected and not st.program_running and not (st.protective_stopped or st.emergency_stopped):
                self._restore_control()
                st = self.arm.state()
            if not st.connected or st.protective_stopped or st.emergency_stopped or not st.program_running:
                log.warning("retreat owed: the arm is not ready (%s)", st)
                return "not ready"
            if st.tcp_pose is None or not finite(st.tcp_pose):
                return f"no usable TCP pose to retreat from ({st.tcp_pose})"
            target = planner.offset_pose_z(st.tcp_pose, rc.retreat_height_m)
            (safe, ik), = self.arm.check_targets([target])
            if not (safe and ik):
                return (f"no safe retreat above {_fmt(st.tcp_pose)}: the target is "
                        f"{'outside the safety limits' if not safe else 'unreachable (no IK solution)'}")
            log.info("safe retreat from %s straight up %.3f m at %.0f %% speed", _fmt(st.tcp_pose),
                     rc.retreat_height_m, 100 * rc.reduced_speed_factor)
            self._move(target, speed_factor=rc.reduced_speed_factor)
        except ProtectiveStop as e:
            return f"protective stop during the retreat: {e}"
        except ArmConnectionLost as e:
            log.warning("retreat interrupted: %s; still owed", e)
            return "not ready"
        except ArmError as e:
            return f"retreat failed: {e}"
        self._needs_retreat = False
        return "done"


def _fmt(pose: Sequence[float] | None) -> str:
    if pose is None:
        return "None"
    return "[" + ", ".join(f"{v:.4f}" for v in pose) + "]"


# ----------------------------------------------------------------------------- CLI


def run_robot(config_path: object, connect: list[str], *, dry_run: bool = False,
              journal_path: str | None = None, tls_dir: Path | None = None, identity: str | None = None) -> None:
    """`pickcell robot`: run the agent until SIGINT/SIGTERM."""
    import signal

    from robot.driver import UrDriverArm
    from schemas.config import load_config
    from schemas.tls import open_bus

    cfg = load_config(config_path)  # type: ignore[arg-type]
    log.info("config: %s", cfg.model_dump_json(include={"robot", "handeye", "pick", "gripper", "mill"}))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with Journal(journal_path or cfg.pick.journal_path) as journal, \
            open_bus(cfg.zenoh, connect=connect, tls_dir=tls_dir, identity=identity) as bus:
        arm = UrDriverArm(cfg)
        agent = RobotAgent(cfg, bus, arm, journal, dry_run=dry_run)
        agent.start()
        try:
            while not stop.wait(0.2):
                pass
        finally:
            agent.stop()
