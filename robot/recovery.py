"""Recovery: after any stop, reset, lost link or restart, never resume towards the last target.

A recovery re-reads the actual pose and retreats straight up at reduced speed (`retreat_height_m`,
`reduced_speed_factor`), or does not move at all. It runs at once — in the failing job, after a
protective-stop reset, after a restart — or, when the controller was not ready for it then, as a
retreat *owed* that the worker does between jobs as soon as the arm is ready (and before it takes
the next job). It never runs inside a job's checks: a rejected delivery moves nothing.

When no safe retreat is possible (the target is outside the safety limits or unreachable, the
retreat itself failed or stopped), the arm needs an operator: `attention` is set — journaled, so a
restart does not forget it — and every job is rejected until an operator clears it.
A control program that ended while the arm stood still (watchdog, a stop on the pendant) is
restored without any motion.
"""

from __future__ import annotations

import collections
import logging
import threading

from pydantic import ValidationError

from robot.arm import ArmConnectionLost, ArmState, ProtectiveStop
from robot.journal import Journal
from robot.motion import JobStopped, Motion, finite, fmt_pose
from robot.planner import offset_pose_z
from robot.targets import TargetChecks
from schemas.config import CellConfig
from schemas.errors import ArmError
from schemas.operator import CLEAR_ATTENTION, OperatorReply, OperatorRequest

log = logging.getLogger(__name__)

ATTENTION_FLAG = "attention"
LOOK_AGAIN_S = 1.0  # a controller not ready for an owed retreat is looked at again after this


class Recovery:
    def __init__(self, cfg: CellConfig, motion: Motion, targets: TargetChecks, journal: Journal,
                 counters: collections.Counter[str], stop: threading.Event, where: str) -> None:
        self.cfg, self.motion, self.targets, self.journal = cfg, motion, targets, journal
        self.arm = motion.arm
        self.counters, self._stop, self._where = counters, stop, where  # `where`: how an operator clears it
        self.owed = False  # a retreat is owed (the arm stopped somewhere mid-motion)
        self.attention: str | None = journal.flag(ATTENTION_FLAG)
        self._next_look_s = 0.0
        if self.attention:
            log.error("arm needs attention (journaled before the restart): %s; every job is rejected until an "
                      "operator clears it (%s)", self.attention, where)

    # -- attention

    def latch(self, reason: str) -> None:
        self.attention = reason
        self.counters["attention"] += 1
        try:
            self.journal.set_flag(ATTENTION_FLAG, reason)  # a restart must not forget it
        except Exception as e:
            log.error("cannot journal the attention flag: %s", e)
        log.error("arm needs attention: %s; every job is rejected until an operator clears it (%s)", reason,
                  self._where)

    def clear(self, who: str, note: str | None) -> str | None:
        """The operator vouches the arm is clear. Returns what was cleared; raises if the journal refuses."""
        was = self.attention
        self.journal.set_flag(ATTENTION_FLAG, None)
        self.attention, self.owed = None, False
        self.counters["attention_cleared"] += 1
        log.warning("operator %s cleared attention (%s)%s", who, was or "none was set", f": {note}" if note else "")
        return was

    def on_clear_attention(self, parameters: str, payload: bytes | None) -> OperatorReply:
        """`operator/clear-attention`: the operator vouches that the arm is clear; jobs are taken again."""
        def reply(ok: bool, detail: str) -> OperatorReply:
            return OperatorReply(cell_id=self.cfg.cell.id, stamp_ns=self.motion.clock.wall_ns(),
                                 action=CLEAR_ATTENTION, ok=ok, detail=detail)

        try:
            req = OperatorRequest.model_validate_json(payload or b"")
        except ValidationError as e:
            first = e.errors()[0] if e.errors() else {"msg": str(e)}
            return reply(False, f"malformed OperatorRequest: {first['msg']}")
        if req.cell_id != self.cfg.cell.id:
            return reply(False, f"request for cell {req.cell_id!r}; this is {self.cfg.cell.id!r}")
        try:
            was = self.clear(req.identity, req.note)
        except Exception as e:
            log.error("cannot clear the journaled attention flag: %s", e)
            return reply(False, f"the journal refused the change: {e}")
        return reply(True, f"cleared: {was}" if was else "nothing to clear")

    # -- control program

    def restore_control(self) -> None:
        try:
            st = self.arm.state()
            if st.connected and not st.program_running:
                log.info("control program not running: re-uploading it")
                self.arm.restart_control()
                self.targets.forget()
        except ArmError as e:
            log.warning("restoring control failed (%s): restarting the driver", e)
            self.arm.close()

    # -- the retreat

    def now(self, wait_s: float) -> str:
        """The owed retreat, now: wait up to `wait_s` for the controller, then retreat. Returns what
        happened, for the log and a failed job's reason."""
        if not self.owed:
            return "arm not moved"
        try:
            if not self.motion.wait_connected(wait_s):
                log.warning("retreat owed: the controller is not reachable yet")
                return "arm not moved: controller unreachable, retreat owed"
        except JobStopped:
            return "arm not moved: agent stopping"
        outcome = self._retreat()
        if outcome == "done":
            return "arm retreated"
        if outcome == "not ready":
            return "arm not moved: controller not ready, retreat owed"
        self.latch(outcome)
        return f"arm not moved: needs attention ({outcome})"

    def _retreat(self) -> str:
        """Stop, re-read the actual pose, move straight up at reduced speed. Returns "done", "not
        ready" (stopped, disconnected: later), or why no safe retreat is possible."""
        rc = self.cfg.robot
        try:
            self.motion.halt()
            st = self.arm.state()
            if st.connected and not st.program_running and not (st.protective_stopped or st.emergency_stopped):
                self.restore_control()
                st = self.arm.state()
            if not st.connected or st.protective_stopped or st.emergency_stopped or not st.program_running:
                log.warning("retreat owed: the arm is not ready (%s)", st)
                return "not ready"
            if st.tcp_pose is None or not finite(st.tcp_pose):
                return f"no usable TCP pose to retreat from ({st.tcp_pose})"
            target = offset_pose_z(st.tcp_pose, rc.retreat_height_m)
            (safe, ik), = self.arm.check_targets([target])
            if not (safe and ik):
                return (f"no safe retreat above {fmt_pose(st.tcp_pose)}: the target is "
                        f"{'outside the safety limits' if not safe else 'unreachable (no IK solution)'}")
            log.info("safe retreat from %s straight up %.3f m at %.0f %% speed", fmt_pose(st.tcp_pose),
                     rc.retreat_height_m, 100 * rc.reduced_speed_factor)
            self.motion.move(target, speed_factor=rc.reduced_speed_factor)
        except ProtectiveStop as e:
            return f"protective stop during the retreat: {e}"
        except ArmConnectionLost as e:
            log.warning("retreat interrupted: %s; still owed", e)
            return "not ready"
        except ArmError as e:
            return f"retreat failed: {e}"
        self.owed = False
        return "done"

    # -- after a protective stop

    def after_protective_stop(self) -> None:
        """Wait for the reset (or unlock it when configured), then retreat at once."""
        self.owed = True
        rc = self.cfg.robot
        log.warning("protective stop: waiting for the reset%s", " (auto unlock)" if rc.auto_unlock_protective_stop else "")
        unlocked_at = -1e9
        while not self._stop.is_set():
            try:
                st = self.arm.state()
                if st.connected and not st.protective_stopped and not st.emergency_stopped:
                    break
                now = self.motion.clock.monotonic_s()
                if st.connected and rc.auto_unlock_protective_stop and now - unlocked_at > 1.0:
                    unlocked_at = now
                    self.arm.unlock_protective_stop()
            except ArmError as e:
                log.debug("waiting for the reset: %s", e)
            self._stop.wait(0.1)
        if self._stop.is_set():
            raise JobStopped()
        log.info("protective stop cleared")
        self.now(rc.reconnect_timeout_s)

    # -- between jobs

    def between_jobs(self, st: ArmState | None, *, fresh: bool = False) -> None:
        """From the newest reading `st`: restore a control program that ended while idle (no
        motion), and do an owed retreat once the arm is ready. `fresh`: look now, whatever the
        look-again interval."""
        if self.attention is not None or st is None:
            return
        if not fresh and self.motion.clock.monotonic_s() < self._next_look_s:
            return
        if not st.connected or st.protective_stopped or st.emergency_stopped:
            return
        self._next_look_s = self.motion.clock.monotonic_s() + LOOK_AGAIN_S
        if not st.program_running:
            log.warning("control program not running while idle (watchdog, pendant stop): restoring it")
            self.restore_control()
        if self.owed:
            self.now(0.0)
