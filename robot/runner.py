"""One job, from its checks to its end state: `JobRunner.run(rec)`.

1. Checks (`_prepare`), none of which moves the arm: attention and owed retreats, the controller's
   reachability, the mill poses (once per connection), a detection that allows the pick
   (`DetectionSource.wait_pick`: label, freshness, settling, confidence, the hand-eye gate, a
   finite plan in the pick zone), then one round trip for the arm's readiness (state, remote
   control) and the controller's verdict on the approach and grasp poses (`TargetChecks`).
   A failed check rejects the job with its reason.
2. The picking state is committed to the journal (then published) before the first motion.
3. The cell program (`robot.program.PROGRAM`) runs step by step, each step journaled first.
4. An error ends the job as failed, with what happened and the step it happened in, and the
   recovery runs at once (`robot.recovery`): after a protective stop it waits for the reset; after
   a lost link it waits for the driver to come back; then a slow retreat straight up.
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from robot.arm import ArmConnectionLost, ProtectiveStop, Readiness
from robot.checks import Pick, Refusal, arm_problem, check_pick
from robot.clock import Clock
from robot.detections import DetectionSource
from robot.jobs import JobBoard
from robot.journal import JobRecord
from robot.latency import LatencyRecorder
from robot.motion import JobStopped, Motion, finite, fmt_pose
from robot.program import PROGRAM, StepContext
from robot.recovery import Recovery
from robot.targets import TargetChecks
from schemas.cell import JobState
from schemas.config import CellConfig
from schemas.errors import ArmError

log = logging.getLogger(__name__)

REPLAN_TOL = 1e-3  # m and rad: the arm moved since the plan was made if its TCP pose differs more
ASK_AHEAD_PERIOD_S = 0.5  # between jobs, the controller is asked about the detection at hand at most this often


class JobRejected(Exception):
    """A check failed before any motion: the job is rejected with this reason."""


@dataclass(frozen=True)
class Go:
    pick: Pick
    readiness: Readiness


class Pictures:
    """The operator's record of a pick: the vision agent's newest annotated preview (≤ 2 Hz; the part
    lies still until the gripper reaches it), kept beside the journal when the pick starts."""

    def __init__(self, journal_path: Path) -> None:
        self._journal_path = journal_path
        self.jpeg: bytes | None = None  # latest wins; a reference swap, no lock needed

    def offer(self, jpeg: bytes) -> None:
        self.jpeg = jpeg

    def path(self, job_id: str) -> Path:
        p = self._journal_path
        return p.with_name(p.name + ".pictures") / f"{job_id}.jpg"

    def keep(self, job_id: str) -> None:
        jpeg = self.jpeg
        if jpeg is None or str(self._journal_path) == ":memory:":
            return
        path = self.path(job_id)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(jpeg)
        except OSError as e:
            log.warning("%s: cannot keep the pick picture at %s: %s", job_id, path, e)


def _moved(a: Sequence[float] | None, b: Sequence[float] | None) -> bool:
    if a is None or b is None:
        return True
    return any(abs(float(x) - float(y)) > REPLAN_TOL for x, y in zip(a, b, strict=True))


class JobRunner:
    def __init__(self, cfg: CellConfig, *, board: JobBoard, motion: Motion, recovery: Recovery,
                 targets: TargetChecks, detections: DetectionSource, latency: LatencyRecorder,
                 pictures: Pictures, last_state, counters: collections.Counter[str], clock: Clock,  # noqa: ANN001
                 dry_run: bool = False) -> None:
        self.cfg, self.board, self.motion, self.recovery = cfg, board, motion, recovery
        self.targets, self.detections, self.latency, self.pictures = targets, detections, latency, pictures
        self._last_state = last_state  # () -> the state loop's newest ArmState or None
        self.counters, self.clock, self.dry_run = counters, clock, dry_run
        self.current_job_id: str | None = None
        self.step: str | None = None
        self._next_ask_s = 0.0

    # -- one job

    def run(self, rec: JobRecord) -> None:
        did = rec.delivery_id
        self.current_job_id, self.step = rec.job_id, None
        self.latency.mark(did, "taken")
        try:
            go = self._prepare(rec)
        except JobRejected as e:
            self.board.set(rec, JobState.REJECTED, reason=str(e))
            return
        plan = go.pick.plan
        if self.dry_run:
            log.info("%s dry run: would approach %s, grasp %s", rec.job_id, fmt_pose(plan.approach_pose),
                     fmt_pose(plan.grasp_pose))
            self.board.set(rec, JobState.REJECTED, reason="dry run: every check passed, nothing moved",
                           grasp_pose=plan.grasp_pose)
            return
        first = [True]

        def on_command() -> None:
            if first[0]:
                first[0] = False
                self.latency.mark(did, "command")
                self.pictures.keep(rec.job_id)  # after the command: nothing slow before it

        try:
            self.motion.on_command = on_command
            try:
                rec = self._program(rec, go)
            finally:
                self.motion.on_command = lambda: None  # a recovery's moves are no first command
            self.board.set(rec, JobState.LOADED, step="done", latency_ms=self.latency.breakdown_ms(did))
        except ProtectiveStop as e:
            self._fail(rec, f"protective stop during {self.step}: {e}")
            self.recovery.after_protective_stop()
        except ArmConnectionLost as e:
            self.recovery.owed = True
            self._fail(rec, f"controller connection lost during {self.step}: {e}")
            self.recovery.now(self.cfg.robot.reconnect_timeout_s)  # at once: when the driver is back
        except JobStopped:
            self.recovery.owed = True
            self.motion.halt()
            self._fail(rec, f"interrupted: needs attention (agent stopped during {self.step})")
            raise
        except ArmError as e:
            self.recovery.owed = True
            self.motion.halt()
            self._fail(rec, f"{e} (during {self.step})")
            self.recovery.now(self.cfg.robot.reconnect_timeout_s)

    def _fail(self, rec: JobRecord, reason: str) -> None:
        current = self.board.journal.get(rec.delivery_id) or rec
        self.board.set(current, JobState.FAILED, reason=reason, latency_ms=self.latency.breakdown_ms(rec.delivery_id))

    def fail_unexpected(self, rec: JobRecord, e: Exception) -> None:
        """A bug ended the job: it still ends (failed), and the arm is made safe if it was moving."""
        self.counters["job_errors"] += 1
        moving = self.step is not None
        if moving:
            self.recovery.owed = True
            self.motion.halt()
        current = self.board.journal.get(rec.delivery_id) or rec
        if not current.state.terminal:
            self.board.set(current, JobState.FAILED,
                           reason=f"internal error during {self.step or 'checks'}: {type(e).__name__}: {e}")
        if moving:
            self.recovery.now(self.cfg.robot.reconnect_timeout_s)

    def _program(self, rec: JobRecord, go: Go) -> JobRecord:
        ctx = StepContext(cfg=self.cfg, motion=self.motion, grasp=go.pick.plan, state=go.readiness.state)
        for step in PROGRAM:
            self.step = step.name
            if step.phase != rec.state:
                started = rec.state == JobState.QUEUED
                kw = {"grasp_pose": go.pick.plan.grasp_pose, "started": True} if started else {}
                rec = self.board.set(rec, step.phase, step=step.name, **kw)
                if started:
                    self.latency.mark(rec.delivery_id, "journal")
            elif rec.step != step.name:
                rec = self.board.set(rec, step=step.name)
            step.run(ctx)
        return rec

    # -- the checks (nothing here moves the arm)

    def _plan_pose(self) -> Sequence[float]:
        """The TCP pose to plan the wrist yaw from: the state loop's newest reading (no round trip)."""
        st = self._last_state()
        if st is not None and st.connected and st.tcp_pose is not None and finite(st.tcp_pose):
            return st.tcp_pose
        try:
            st = self.motion.arm.state()
        except ArmError as e:
            raise JobRejected(f"arm not ready: {e}") from None
        if st.tcp_pose is None or not finite(st.tcp_pose):
            raise JobRejected(f"arm not ready: no usable TCP pose ({st.tcp_pose})")
        return st.tcp_pose

    def _readiness(self, pick: Pick) -> tuple[Readiness, str | None]:
        named = [("approach", pick.plan.approach_pose), ("grasp", pick.plan.grasp_pose)]
        try:
            rd, reason = self.targets.readiness(named)
        except ArmError as e:
            raise JobRejected(f"arm not ready: {e}") from None
        problem = arm_problem(rd)
        if problem:
            raise JobRejected(problem)
        return rd, reason

    def _prepare(self, rec: JobRecord) -> Go:
        rc, pick_cfg, rec_label = self.cfg.robot, self.cfg.pick, rec.label
        if self.recovery.attention is not None:
            raise JobRejected(f"arm needs attention: {self.recovery.attention} (an operator must clear it)")
        if not self.motion.wait_connected(rc.reconnect_timeout_s):
            raise JobRejected(f"arm not ready: controller unreachable for {rc.reconnect_timeout_s:.0f} s")
        if self.recovery.owed:
            raise JobRejected("arm not ready: its recovery retreat has not been possible yet")
        try:
            mill_reason = self.targets.mill_problem()
        except ArmError as e:
            raise JobRejected(f"arm not ready: {e}") from None
        min_stamp_ns = rec.delivery_ns - int(pick_cfg.detection_lead_s * 1e9)
        planned_from: list[Sequence[float]] = []

        def plan_pose() -> Sequence[float]:
            planned_from[:] = [self._plan_pose()]
            return planned_from[0]

        got = self.detections.wait_pick(rec_label, min_stamp_ns, plan_pose,
                                        on_found=lambda: self.latency.mark(rec.delivery_id, "detection"))
        if isinstance(got, Refusal):
            raise JobRejected(got.reason)
        rd, target_reason = self._readiness(got)
        if _moved(rd.state.tcp_pose, planned_from[0] if planned_from else None):
            # The arm is not where the plan assumed (a reading older than a motion): plan again.
            again = check_pick(got.frame, rec_label, min_stamp_ns, self.clock.wall_ns(), rd.state.tcp_pose, self.cfg)
            if isinstance(again, Refusal):
                raise JobRejected(again.reason)
            got = again
            rd, target_reason = self._readiness(got)
        if target_reason:
            raise JobRejected(target_reason)
        if mill_reason:
            raise JobRejected(mill_reason)
        if self.recovery.attention is not None or self.recovery.owed:  # raised meanwhile
            raise JobRejected(f"arm not ready: {self.recovery.attention or 'a recovery retreat is owed'}")
        self.latency.mark(rec.delivery_id, "checks")
        return Go(got, rd)

    def resolve_interrupted(self, interrupted: list[JobRecord]) -> None:
        """Jobs the journal says were moving when the agent stopped: failed (or, when the mill says
        so unambiguously, loaded), the arm retreated at once."""
        for rec in interrupted:
            self.current_job_id = rec.job_id
            if self._loaded_unambiguously(rec):
                self.board.set(rec, JobState.LOADED, reason="recovered after restart: the mill reports the cycle")
                continue
            self.recovery.owed = True
            what = self.recovery.now(self.cfg.robot.reconnect_timeout_s)
            self.board.set(rec, JobState.FAILED,
                           reason=f"interrupted: needs attention (agent restarted during {rec.state.value}/{rec.step}; "
                                  f"{what})")
        self.current_job_id = None

    def _loaded_unambiguously(self, rec: JobRecord) -> bool:
        if rec.state != JobState.LOADING or rec.step != "cycle_start":
            return False
        if not self.motion.wait_connected(self.cfg.robot.reconnect_timeout_s):
            return False
        try:
            st = self.motion.arm.state()
        except ArmError:
            return False
        m = self.cfg.mill
        return st.din(m.busy_input_bit) or st.din(m.cycle_complete_input_bit)

    # -- between jobs

    def ask_ahead(self) -> None:
        """Ask the controller now about the poses of the detection at hand, so that a delivery of a
        part already seen finds them answered (`TargetChecks`)."""
        now_s = self.clock.monotonic_s()
        if now_s < self._next_ask_s:
            return
        self._next_ask_s = now_s + ASK_AHEAD_PERIOD_S  # a noisy detection would ask every tick otherwise
        st = self._last_state()
        frame = self.detections.latest()
        if st is None or frame is None or not st.connected or not st.program_running or st.tcp_pose is None:
            return
        got = check_pick(frame, None, 0, self.clock.wall_ns(), st.tcp_pose, self.cfg)
        if isinstance(got, Refusal):
            return
        poses = [got.plan.approach_pose, got.plan.grasp_pose]
        if not self.targets.known(poses):
            try:
                self.targets.ask_ahead(poses)
            except ArmError as e:
                log.debug("asking ahead: %s", e)
