"""Motion primitives of the robot agent: a move polled to its end, an input waited for, a halt.

Every primitive polls the arm at `robot.move_poll_hz` and raises at once on what makes going on
unsafe: `ProtectiveStop` (protective or emergency stop), `ArmConnectionLost`, `ArmError` (the
control program stopped, a timeout, a move that ended short of its target) — and `JobStopped` when
the agent is shutting down. A move times out after `robot.move_timeout_s` with a stopL.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Sequence

from robot.arm import Arm, ArmConnectionLost, ArmState, ProtectiveStop
from robot.clock import Clock
from schemas.config import CellConfig
from schemas.errors import ArmError

log = logging.getLogger(__name__)

SETTLE_S = 0.5  # a move whose program went idle this long without reaching its target ended short
STOP_FLAGS_LAG_S = 0.05  # a program that ended is looked at again after this, for the stop behind it


class JobStopped(Exception):
    """The agent is shutting down."""


def dist_m(a: Sequence[float], b: Sequence[float]) -> float:
    return math.dist(a[:3], b[:3])


def finite(values: Sequence[float] | None) -> bool:
    return values is not None and all(math.isfinite(float(v)) for v in values)


def fmt_pose(pose: Sequence[float] | None) -> str:
    if pose is None:
        return "None"
    return "[" + ", ".join(f"{v:.4f}" for v in pose) + "]"


class Motion:
    """The arm's motions as the job program and the recovery use them (one caller at a time)."""

    def __init__(self, cfg: CellConfig, arm: Arm, stop: threading.Event, clock: Clock) -> None:
        self.cfg, self.arm, self._stop, self.clock = cfg, arm, stop, clock
        self.on_command: Callable[[], None] = lambda: None  # called right after each move command is sent

    def check_stop(self) -> None:
        if self._stop.is_set():
            raise JobStopped()

    def poll(self) -> ArmState:
        """The arm's state, or the exception that says why no motion may go on."""
        st = self.arm.state()
        self._raise_stop(st)
        if not st.program_running:
            # A stop ends the program in the same control cycle that raises it; its safety flags
            # may reach us a package later. Look once more before calling it something else.
            self._stop.wait(STOP_FLAGS_LAG_S)
            st = self.arm.state()
            self._raise_stop(st)
            if not st.program_running:
                raise ArmError("the control program stopped, not by a protective or emergency stop (the "
                               "controller watchdog, a stop on the pendant or a script error; safety mode "
                               f"{st.safety_mode}, runtime state {st.runtime_state})")
        return st

    @staticmethod
    def _raise_stop(st: ArmState) -> None:
        if not st.connected:
            raise ArmConnectionLost("controller not connected")
        if st.protective_stopped:
            raise ProtectiveStop(f"safety status bits 0x{st.safety_status_bits:x}, safety mode {st.safety_mode}")
        if st.emergency_stopped:
            raise ProtectiveStop(f"emergency stop (safety status bits 0x{st.safety_status_bits:x})")

    def _command(self, send: Callable[[], None]) -> None:
        """Send a motion command; when the controller refuses it, say why (a stop that came first)."""
        try:
            send()
        except ArmConnectionLost:
            raise
        except ArmError as e:
            try:
                self.poll()  # raises the stop, the lost link or the ended program behind the refusal
            except ArmError as why:
                raise why from e
            raise

    def _sleep(self) -> None:
        if self._stop.wait(1.0 / self.cfg.robot.move_poll_hz):
            raise JobStopped()

    def move(self, pose: Sequence[float], *, speed_factor: float = 1.0, joint: bool = False) -> None:
        """One motion to `pose`, polled to its end. `joint`: a joint-space transfer (moveJ_IK)."""
        rc = self.cfg.robot
        pose = [float(v) for v in pose]
        if len(pose) != 6 or not finite(pose):
            raise ArmError(f"refusing to move to a non-finite or malformed pose {pose}")
        self.check_stop()
        if joint:
            self._command(lambda: self.arm.move_joint_to_pose(pose, rc.joint_speed_radps * speed_factor,
                                                              rc.joint_accel_radps2 * speed_factor))
        else:
            self._command(lambda: self.arm.move_linear(pose, rc.speed_mps * speed_factor, rc.accel_mps2 * speed_factor))
        self.on_command()
        t0 = self.clock.monotonic_s()
        idle_since: float | None = None
        while True:
            st = self.poll()
            now = self.clock.monotonic_s()
            d = dist_m(st.tcp_pose or pose, pose)
            if st.async_running:
                idle_since = None
            elif d <= rc.position_tolerance_m:
                return
            elif idle_since is None:
                idle_since = now
            elif now - idle_since > SETTLE_S:
                raise ArmError(f"move ended {d * 1000:.1f} mm short of its target {fmt_pose(pose)}")
            if now - t0 > rc.move_timeout_s:
                self.halt()
                raise ArmError(f"move timed out after {rc.move_timeout_s:.1f} s ({d * 1000:.1f} mm to go)")
            self._sleep()

    def wait_input(self, bit: int, value: bool, timeout_s: float, what: str) -> None:
        deadline = self.clock.monotonic_s() + timeout_s
        while True:
            st = self.poll()
            if st.din(bit) == value:
                return
            if self.clock.monotonic_s() > deadline:
                raise ArmError(f"timeout after {timeout_s:.1f} s waiting for {what} (input {bit} = {int(value)})")
            self._sleep()

    def wait_any_input(self, bits: Sequence[int], timeout_s: float) -> bool:
        """True once any of `bits` is on, False after `timeout_s`."""
        deadline = self.clock.monotonic_s() + timeout_s
        while True:
            st = self.poll()
            if any(st.din(b) for b in bits):
                return True
            if self.clock.monotonic_s() > deadline:
                return False
            self._sleep()

    def set_output(self, bit: int, value: bool) -> None:
        self.arm.set_output(bit, value)

    def halt(self) -> None:
        try:
            self.arm.stop_linear(self.cfg.robot.accel_mps2)
        except ArmError as e:
            log.warning("stopL failed: %s", e)

    def wait_connected(self, timeout_s: float) -> bool:
        deadline = self.clock.monotonic_s() + timeout_s
        while not self.arm.connected:
            if self._stop.is_set():
                raise JobStopped()
            if self.clock.monotonic_s() > deadline:
                return False
            self._stop.wait(0.05)
        return True
