"""The robot agent: deliveries in, one pick-and-load job each, JobStatus out (`pickcell robot`).

This module is the wiring. The parts, one job each:
- `robot.intake.Intake`: takes and acknowledges deliveries (journal first), "queue full" beyond
  `[pick] max_queued`;
- `robot.detections.DetectionSource`: the newest frame (refused: other cell, future stamp, too many
  detections), the `vision/latest` query only while no frame has arrived;
- `robot.checks`: the checks, pure; `robot.targets.TargetChecks`: the controller's verdict on poses;
- `robot.runner.JobRunner`: one job from its checks to its end state, over the cell program
  `robot.program.PROGRAM` (the steps as data) and the primitives of `robot.motion.Motion`;
- `robot.recovery.Recovery`: the slow retreat at once after a failure, attention when none is safe;
- `robot.supervision`: the driver supervisor (reconnect, watchdog kicks) and the RobotState loop;
- `robot.latency.LatencyRecorder`: delivery -> first motion, by part (on the terminal JobStatus).

Threads — supervisor, intake, worker (the only one that moves the arm), state — each run under
`robot.threads.Supervised`: an unexpected exception is logged and counted and the thread restarted;
while the intake or the worker is down the liveliness token is withdrawn and RobotState says so.
The Zenoh callbacks only check and enqueue or store; payloads are size-checked before parsing
(`[limits]`) and the models refuse non-finite numbers and unsafe ids.

Safety rules: no motion unless every check passed; every state change is committed to the
journal before it is published and before the motion it announces; after any stop, reset,
reconnect during motion or restart the agent never resumes towards its last target; a rejected
delivery moves nothing; when no safe retreat is possible every job is rejected until an operator
clears it (`pickcell/{cell}/operator/clear-attention`).
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
from pathlib import Path

from robot.arm import Arm, ArmState
from robot.clock import Clock
from robot.detections import DetectionSource
from robot.intake import Intake
from robot.jobs import JobBoard
from robot.journal import JobRecord, Journal
from robot.latency import LatencyRecorder
from robot.motion import JobStopped, Motion
from robot.operator import OperatorActions, PauseGate, wait_while_paused
from robot.recovery import Recovery
from robot.runner import JobRunner, Pictures
from robot.supervision import DriverSupervisor, StatePublisher
from robot.targets import TargetChecks
from robot.threads import Supervised, down
from schemas import keys
from schemas.bus import Bus, Handle
from schemas.cell import DeliveryEvent, JobState
from schemas.config import CellConfig
from schemas.errors import ArmError
from schemas.operator import CLEAR_ATTENTION
from schemas.vision import DetectionFrame

log = logging.getLogger(__name__)

TAKES_DELIVERIES = ("robot-intake", "robot-worker")  # while either is down, the liveliness token is withdrawn


class RobotAgent:
    """See the module docstring. `start()` / `stop()`, or use as a context manager."""

    def __init__(self, cfg: CellConfig, bus: Bus, arm: Arm, journal: Journal, *, dry_run: bool = False,
                 clock: Clock | None = None) -> None:
        self.cfg, self.bus, self.arm, self.journal = cfg, bus, arm, journal
        self.cell_id = cfg.cell.id
        self.clock = clock or Clock()
        self.counters: collections.Counter[str] = collections.Counter()
        self._stop = threading.Event()
        self._jobs: queue.Queue[str] = queue.Queue()
        self._held: str | None = None  # a job the worker took as a pause came: the first after the resume
        self.idle = threading.Event()  # set while the worker waits for a job (tests, bench)
        self.board = JobBoard(self.cell_id, journal, bus, self.counters, self.clock)
        self.latency = LatencyRecorder(self.clock)
        self.intake = Intake(cfg, self.board, self._jobs, self.counters,
                             on_arrival=lambda d: self.latency.mark(d, "arrival"))
        self.detections = DetectionSource(cfg, bus, self.counters, self.clock, self._stop)
        self.motion = Motion(cfg, arm, self._stop, self.clock)
        self.targets = TargetChecks(cfg, arm)
        self.recovery = Recovery(cfg, self.motion, self.targets, journal, self.counters, self._stop,
                                 keys.operator_key(self.cell_id, CLEAR_ATTENTION))
        self.state = StatePublisher(cfg, bus, arm, self.clock, self.counters, self._health)
        self.pictures = Pictures(journal.path)
        self.pause = PauseGate(journal)  # operator pause: the worker takes no new job while set
        self.runner = JobRunner(cfg, board=self.board, motion=self.motion, recovery=self.recovery,
                                targets=self.targets, detections=self.detections, latency=self.latency,
                                pictures=self.pictures, last_state=lambda: self.state.last,
                                counters=self.counters, clock=self.clock, dry_run=dry_run)
        self.operator = OperatorActions(self.cell_id, journal=journal, board=self.board, jobs=self._jobs,
                                        pause=self.pause, arm=arm, clock=self.clock,
                                        current_job=lambda: self.runner.current_job_id, picture_path=self.pictures.path)
        self._supervised: list[Supervised] = []
        self._handles: list[Handle] = []
        self._token: Handle | None = None
        self._token_lock = threading.Lock()
        self._interrupted: list[JobRecord] = []

    # ------------------------------------------------------------------ lifecycle

    def __enter__(self) -> RobotAgent:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        # Resolve the journal before any new delivery can be enqueued, so arrival order is kept.
        for rec in self.journal.unfinished():
            if rec.state == JobState.QUEUED:
                log.info("journal: re-queueing %s (delivery %s)", rec.job_id, rec.delivery_id)
                self._jobs.put(rec.delivery_id)
            else:
                log.warning("journal: %s was %s at step %s when the agent stopped", rec.job_id, rec.state.value,
                            rec.step)
                self._interrupted.append(rec)
        lim, c = self.cfg.limits, self.cell_id
        self._set_token(True)
        self._handles += [
            self.bus.subscribe(keys.detections_key(c), DetectionFrame, self.detections.offer,
                               max_bytes=lim.detection_frame_bytes),
            self.bus.subscribe(keys.delivery_key(c), DeliveryEvent, self.intake.offer,
                               max_bytes=lim.delivery_event_bytes),
            self.bus.subscribe_bytes(keys.preview_key(c), self.pictures.offer, max_bytes=lim.preview_bytes),
            self.bus.queryable(keys.operator_key(c, CLEAR_ATTENTION), self.recovery.on_clear_attention,
                               max_bytes=lim.query_bytes),
        ]
        self._handles += [self.bus.queryable(k, h, max_bytes=lim.query_bytes)  # type: ignore[arg-type]
                          for k, h in self.operator.handlers().items()]
        rc = self.cfg.robot
        bodies = {"supervisor": DriverSupervisor(self.cfg, self.arm).run, "intake": self.intake.run,
                  "worker": self._work, "state": self.state.run}
        for name, body in bodies.items():
            t = Supervised(f"robot-{name}", lambda b=body: b(self._stop), self._stop, on_change=self._on_thread,
                           quiet=(JobStopped,), backoff_initial_s=rc.reconnect_initial_s,
                           backoff_max_s=rc.reconnect_max_s)
            self._supervised.append(t)
            t.start()
        log.info("robot agent for cell %s started (dry_run=%s)", c, self.runner.dry_run)

    def stop(self) -> None:
        self._stop.set()
        for t in self._supervised:
            t.join(10.0)
        for h in self._handles:
            h.undeclare()
        self._handles.clear()
        self._set_token(False)
        self.arm.close()

    # ------------------------------------------------------------------ health

    @property
    def dry_run(self) -> bool:
        return self.runner.dry_run

    @dry_run.setter
    def dry_run(self, value: bool) -> None:
        self.runner.dry_run = value

    @property
    def current_job_id(self) -> str | None:
        return self.runner.current_job_id

    @property
    def attention(self) -> str | None:
        return self.recovery.attention

    @property
    def threads_down(self) -> tuple[str, ...]:
        return down(self._supervised)

    @property
    def rejected_payloads(self) -> int:
        """Payloads refused at the bus (size, schema) and by the agent (cell, clock, detection count)."""
        return sum(self.bus.rejected.values()) + self.counters["rejected_frames"] + self.counters["rejected_deliveries"]

    def _health(self) -> dict:
        down_now = self.threads_down
        return {"current_job_id": self.current_job_id, "intake_running": "robot-intake" not in down_now,
                "threads_down": down_now, "attention": self.attention, "rejected_payloads": self.rejected_payloads,
                "paused": self.pause.paused}

    def _set_token(self, alive: bool) -> None:
        with self._token_lock:
            if alive and self._token is None and not self._stop.is_set():
                try:
                    self._token = self.bus.liveliness_token(keys.alive_key(self.cell_id, "robot", "arm"))
                except Exception as e:  # the bus may be reconnecting; the next change tries again
                    log.warning("cannot declare the liveliness token: %s", e)
            elif not alive and self._token is not None:
                self._token.undeclare()
                self._token = None

    def _on_thread(self, name: str, running: bool) -> None:
        if not running:
            self.counters[f"thread_crashes.{name}"] += 1
            log.error("%s is down: %s", name, "deliveries are not acknowledged until it restarts"
                      if name == "robot-intake" else "restarting it")
        if name in TAKES_DELIVERIES:
            self._set_token(running and not any(n in TAKES_DELIVERIES for n in self.threads_down))

    # ------------------------------------------------------------------ worker

    def _fresh_state(self) -> ArmState | None:
        """The state loop's reading when it is recent, else one read now (this process may have been
        stopped: a reading from before that says nothing about now)."""
        st = self.state.last
        if st is not None and self.clock.monotonic_s() - st.stamp_s <= 2.0 / self.cfg.robot.state_rate_hz:
            return st
        try:
            return self.arm.state()
        except ArmError as e:
            log.debug("state: %s", e)
            return None

    def _work(self, stop: threading.Event) -> None:
        if self._interrupted:
            self.runner.resolve_interrupted(self._interrupted)
            self._interrupted.clear()
        while not stop.is_set():
            self.recovery.between_jobs(self.state.last)
            if self._jobs.empty():
                self.runner.ask_ahead()
            if wait_while_paused(self.pause, stop, self.idle):
                continue
            delivery_id, self._held = self._held, None
            if delivery_id is None:
                try:
                    delivery_id = self._jobs.get_nowait()
                except queue.Empty:
                    self.idle.set()
                    try:
                        delivery_id = self._jobs.get(timeout=0.1)
                    except queue.Empty:
                        continue
                if self.pause.paused:  # paused while the worker waited for it: it waits for the resume too
                    self._held = delivery_id
                    continue
            self.idle.clear()
            rec = self.journal.get(delivery_id)
            if rec is None or rec.state.terminal:
                continue
            if self.recovery.owed and self.recovery.attention is None:
                # A retreat is owed (the controller was away when it was due): give the arm the
                # reconnect time to come back and do it now, before this job starts.
                self.recovery.now(self.cfg.robot.reconnect_timeout_s)
            self.recovery.between_jobs(self._fresh_state(), fresh=True)
            try:
                self.runner.run(rec)
            except JobStopped:
                return
            except Exception as e:  # a bug: the job must still end, and the arm be made safe
                log.exception("%s: unexpected error", rec.job_id)
                self.runner.fail_unexpected(rec, e)
            finally:
                self.runner.current_job_id = None

    def wait_idle(self, timeout_s: float) -> bool:
        """True once the worker has no job running or queued (for tests and the bench)."""
        deadline = self.clock.monotonic_s() + timeout_s
        while self.clock.monotonic_s() < deadline:
            if self.idle.is_set() and self._jobs.empty() and self._held is None and self.intake.empty():
                return True
            self._stop.wait(0.01)
        return False

    def picture_path(self, job_id: str) -> Path:
        """Where a job's picture is kept: beside the journal, `<journal>.pictures/<job_id>.jpg`."""
        return self.pictures.path(job_id)


# ----------------------------------------------------------------------------- CLI


def run_robot(config_path: object, connect: list[str], *, dry_run: bool = False,
              journal_path: str | None = None, tls_dir: Path | None = None, identity: str | None = None) -> None:
    """`pickcell robot`: run the agent until SIGINT/SIGTERM."""
    import signal

    from robot.driver import UrDriverArm
    from schemas.config import load_config
    from schemas.tls import open_bus

    cfg = load_config(config_path)  # type: ignore[arg-type]
    log.info("config: %s", cfg.model_dump_json(include={"robot", "handeye", "pick", "gripper", "mill", "limits"}))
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
