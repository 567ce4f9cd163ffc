"""The arm boundary: the `Arm` Protocol, the state it reports, and `SimArm` (an in-memory fake).

The real implementation is `robot.driver.UrDriverArm`, which runs `ur_rtde` in a supervised child
process. Poses are UR poses `[x, y, z, rx, ry, rz]` in the base frame (m, rotation vector rad) of
the TCP that the agent set with `setTcp` (the gripper's grasp point). Digital IO bits are numbered
as in `actual_digital_*_bits`: 0-7 standard, 8-15 configurable, 16-17 tool.

Moves are asynchronous: `move_linear` starts the motion and returns; the caller polls `state()`
(its `async_running`, `tcp_pose`, safety flags) and calls `stop_linear` on a timeout. That keeps
every caller responsive (watchdog kicks, bus traffic) during a motion.
"""

from __future__ import annotations

import math
import numbers
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from schemas.errors import ArmError


class ArmConnectionLost(ArmError):
    """The controller link (or the driver process holding it) is gone; reconnect before moving."""


class ProtectiveStop(ArmError):
    """The controller reports a protective or emergency stop."""


class InvalidTarget(ArmError):
    """A pose, speed or acceleration that must never reach the controller: not a finite number,
    or a pose that is not 6 numbers. Raised before anything is sent."""


POSE_LEN = 6  # [x, y, z, rx, ry, rz] (m, rotation vector rad), or 6 joint angles (rad)


def checked_target(op: str, pose: Any = None, *, pose_name: str = "pose", **scalars: Any) -> list[float]:
    """Check one motion call's arguments before they leave the process; return the pose as floats
    (empty when no pose is given).

    `pose` (when given) must be 6 finite real numbers; every keyword (e.g. `speed_mps=`,
    `accel_mps2=`) one finite real number. Raises `InvalidTarget` with one line naming the op and
    the bad value. NaN or inf in a target is a bug upstream (a failed transform, a division by
    zero): refusing it here keeps it from ever becoming a motion. Pure; used by every `Arm`.
    """

    def number(name: str, v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise InvalidTarget(f"{op}: {name} = {v!r} is not a number: refused before reaching the controller")
        f = float(v)
        if not math.isfinite(f):
            raise InvalidTarget(f"{op}: {name} = {f!r} is not finite: refused before reaching the controller")
        return f

    out: list[float] = []
    if pose is not None:
        try:
            vals = list(pose)
        except TypeError:
            raise InvalidTarget(f"{op}: {pose_name} = {pose!r} is not a sequence of {POSE_LEN} numbers") from None
        if len(vals) != POSE_LEN:
            raise InvalidTarget(f"{op}: {pose_name} has {len(vals)} values, not {POSE_LEN} "
                                "([x, y, z, rx, ry, rz]): refused before reaching the controller")
        out = [number(f"{pose_name}[{i}]", v) for i, v in enumerate(vals)]
    for name, v in scalars.items():
        number(name, v)
    return out


@dataclass(frozen=True)
class ArmState:
    """One snapshot of the controller as the receive/control interfaces see it."""

    connected: bool
    program_running: bool = False
    tcp_pose: tuple[float, ...] | None = None
    q_rad: tuple[float, ...] | None = None
    robot_mode: int | None = None
    safety_mode: int | None = None
    runtime_state: int | None = None
    safety_status_bits: int = 0
    protective_stopped: bool = False
    emergency_stopped: bool = False
    digital_in_bits: int = 0
    digital_out_bits: int = 0
    async_running: bool = False
    async_op_id: int = -1
    stamp_s: float = 0.0  # time.monotonic() of the snapshot

    def din(self, bit: int) -> bool:
        return bool((self.digital_in_bits >> bit) & 1)

    def dout(self, bit: int) -> bool:
        return bool((self.digital_out_bits >> bit) & 1)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ArmState:
        d = dict(d)
        for k in ("tcp_pose", "q_rad"):
            if d.get(k) is not None:
                d[k] = tuple(d[k])
        return cls(**d)


@dataclass(frozen=True)
class Readiness:
    """What the agent checks right before a job's first motion, read in one round trip."""

    state: ArmState
    remote: bool
    targets: tuple[tuple[bool, bool], ...] = ()  # per pose: (within safety limits, IK solution)


class Arm(Protocol):
    """A UR arm as the robot agent drives it. Every method may raise `ArmError`
    (`ArmConnectionLost` when the link is gone)."""

    @property
    def generation(self) -> int:
        """Increments on every successful (re)connect: the agent re-checks the arm when it changes."""
        ...

    @property
    def connected(self) -> bool: ...

    def ensure_connected(self) -> bool:
        """(Re)connect if needed, verify that control works; True when usable. Never raises."""
        ...

    def state(self) -> ArmState: ...

    def check_targets(self, poses: Sequence[Sequence[float]]) -> list[tuple[bool, bool]]:
        """For each pose: (isPoseWithinSafetyLimits, getInverseKinematicsHasSolution)."""
        ...

    def in_remote_control(self) -> bool: ...

    def readiness(self, poses: Sequence[Sequence[float]] = ()) -> Readiness:
        """One round trip before a motion: the state, remote control, and `check_targets(poses)`."""
        ...

    def move_linear(self, pose: Sequence[float], speed_mps: float, accel_mps2: float) -> None:
        """Start an asynchronous moveL; raise `ArmError` if the controller refused it."""
        ...

    def move_joint_to_pose(self, pose: Sequence[float], speed_radps: float, accel_radps2: float) -> None:
        """Start an asynchronous moveJ_IK (joint-space transfer to a TCP pose); raise `ArmError` if refused.

        For the large transfers (e.g. to the approach pose): a straight line from an arbitrary
        pose can pass the base's singular column; the short moves stay linear (moveL)."""
        ...

    def stop_linear(self, decel_mps2: float) -> None: ...

    def set_output(self, bit: int, value: bool) -> None: ...

    def kick(self) -> None:
        """Kick the controller watchdog."""
        ...

    def unlock_protective_stop(self) -> None: ...

    def restart_control(self) -> None:
        """Re-upload the control script (after a stop) and re-apply TCP, payload and watchdog."""
        ...

    def close(self) -> None: ...


# ----------------------------------------------------------------------------- the fake


@dataclass
class SimWorld:
    """What SimArm's IO reacts to: a part that can be grasped, and a cooperative mill."""

    part_xyz_m: tuple[float, float, float] | None = None
    grasp_tolerance_m: float = 0.004
    door_open: bool = False
    clamped: bool = False
    busy: bool = False
    cycle_complete: bool = False
    part_in_vise: bool = False
    mill_responds: bool = True


@dataclass
class SimCommand:
    op: str
    args: tuple
    t_s: float = field(default_factory=time.monotonic)


class SimArm:
    """In-memory arm for unit tests: moves finish after `move_polls` state reads, IO answers at once.

    It records every command in `commands` (e.g. `[c for c in arm.commands if c.op == "move_linear"]`),
    and can inject faults: `pstop_on_move=n` raises a protective stop during the n-th move (1-based),
    `drop_on_move=n` loses the connection during it.
    """

    def __init__(self, cfg: Any, *, start_pose: Sequence[float] = (0.3, 0.0, 0.3, math.pi, 0.0, 0.0),
                 world: SimWorld | None = None, move_polls: int = 2) -> None:
        self.cfg = cfg
        self.world = world or SimWorld()
        self.pose = [float(v) for v in start_pose]
        self.commands: list[SimCommand] = []
        self.move_polls = move_polls
        self.pstop_on_move: int | None = None
        self.drop_on_move: int | None = None
        self.reject_safety: set[int] = set()  # indices (into check_targets' argument) reported unsafe
        self.remote = True
        self.program_running = True
        self.protective_stopped = False
        self._connected = False
        self._generation = 0
        self._target: list[float] | None = None
        self._polls_left = 0
        self._moves = 0
        self._dout = 0
        self._held = False
        self.grasp_tcp: list[list[float]] = []  # TCP poses where the gripper closed
        self.reconnects = 0
        self._lock = threading.Lock()

    # -- lifecycle
    @property
    def generation(self) -> int:
        return self._generation

    @property
    def connected(self) -> bool:
        return self._connected

    def ensure_connected(self) -> bool:
        with self._lock:
            if not self._connected:
                self._connected = True
                self._generation += 1
                self.reconnects += 1
                self.program_running = True
            return True

    def drop(self) -> None:
        """Simulate a lost controller link."""
        with self._lock:
            self._connected = False
            self._target = None

    def close(self) -> None:
        self._connected = False

    def _need(self) -> None:
        if not self._connected:
            raise ArmConnectionLost("sim arm: not connected")

    def _log(self, op: str, *args: Any) -> None:
        self.commands.append(SimCommand(op, args))

    # -- state
    def _inputs(self) -> int:
        g, m, w = self.cfg.gripper, self.cfg.mill, self.world
        bits = 0
        if self._held:
            bits |= 1 << g.held_input_bit
        if w.mill_responds:
            w.door_open = bool((self._dout >> m.door_open_output_bit) & 1)
            if (self._dout >> m.vise_clamp_output_bit) & 1:
                w.clamped = True
            else:
                w.clamped = False
            if (self._dout >> m.cycle_start_output_bit) & 1 and w.clamped and not w.door_open:
                w.busy, w.cycle_complete = False, True
        for bit, on in ((m.door_open_input_bit, w.door_open), (m.door_closed_input_bit, not w.door_open),
                        (m.vise_clamped_input_bit, w.clamped), (m.busy_input_bit, w.busy),
                        (m.cycle_complete_input_bit, w.cycle_complete)):
            if on:
                bits |= 1 << bit
        return bits

    def state(self) -> ArmState:
        with self._lock:
            if not self._connected:
                return ArmState(connected=False, tcp_pose=tuple(self.pose), stamp_s=time.monotonic())
            if self._target is not None:
                self._polls_left -= 1
                if self._polls_left <= 0:
                    self.pose = list(self._target)
                    self._target = None
            return ArmState(connected=True, program_running=self.program_running, tcp_pose=tuple(self.pose),
                            q_rad=(0.0,) * 6, robot_mode=7, safety_mode=3 if self.protective_stopped else 1,
                            runtime_state=2 if self.program_running else 1,
                            safety_status_bits=0b101 if self.protective_stopped else 0b1,
                            protective_stopped=self.protective_stopped, digital_in_bits=self._inputs(),
                            digital_out_bits=self._dout, async_running=self._target is not None,
                            stamp_s=time.monotonic())

    # -- checks
    def check_targets(self, poses: Sequence[Sequence[float]]) -> list[tuple[bool, bool]]:
        poses = [checked_target("check_targets", p, pose_name=f"poses[{i}]") for i, p in enumerate(poses)]
        self._need()
        self._log("check_targets", [list(p) for p in poses])
        lo, hi = self.cfg.mock.safety_min_m, self.cfg.mock.safety_max_m
        out = []
        for i, p in enumerate(poses):
            ok = i not in self.reject_safety and all(a <= v <= b for v, a, b in zip(p[:3], lo, hi, strict=True))
            out.append((ok, ok))
        return out

    def in_remote_control(self) -> bool:
        self._need()
        return self.remote

    def readiness(self, poses: Sequence[Sequence[float]] = ()) -> Readiness:
        targets = self.check_targets(poses) if poses else []
        st = self.state()
        if not st.connected:
            raise ArmConnectionLost("sim arm: not connected")
        self._log("readiness", len(poses))
        return Readiness(state=st, remote=self.in_remote_control(), targets=tuple(targets))

    # -- motion
    def move_linear(self, pose: Sequence[float], speed_mps: float, accel_mps2: float) -> None:
        target = checked_target("move_linear", pose, speed_mps=speed_mps, accel_mps2=accel_mps2)
        self._start_move("moveL", "move_linear", target, speed_mps, accel_mps2)

    def move_joint_to_pose(self, pose: Sequence[float], speed_radps: float, accel_radps2: float) -> None:
        target = checked_target("move_joint_to_pose", pose, speed_radps=speed_radps, accel_radps2=accel_radps2)
        self._start_move("moveJ_IK", "move_joint_to_pose", target, speed_radps, accel_radps2)

    def _start_move(self, ur_name: str, op: str, pose: Sequence[float], speed: float, accel: float) -> None:
        with self._lock:
            self._need()
            if self.protective_stopped or not self.program_running:
                raise ArmError(f"{ur_name} refused: protective stop or program not running")
            self._moves += 1
            self._log(op, list(pose), speed, accel)
            if self.pstop_on_move == self._moves:
                self.protective_stopped = True
                self.program_running = False
                return
            if self.drop_on_move == self._moves:
                self._connected = False
                return
            self._target = [float(v) for v in pose]
            self._polls_left = self.move_polls

    def stop_linear(self, decel_mps2: float) -> None:
        checked_target("stop_linear", decel_mps2=decel_mps2)
        with self._lock:
            self._need()
            self._log("stop_linear", decel_mps2)
            self._target = None

    def set_output(self, bit: int, value: bool) -> None:
        with self._lock:
            self._need()
            self._log("set_output", bit, value)
            if value:
                self._dout |= 1 << bit
            else:
                self._dout &= ~(1 << bit)
            if bit == self.cfg.gripper.close_output_bit:
                self._gripper(value)

    def _gripper(self, close: bool) -> None:
        w = self.world
        if close:
            self.grasp_tcp.append(list(self.pose))
            if w.part_xyz_m is not None and math.dist(self.pose[:3], w.part_xyz_m) <= w.grasp_tolerance_m:
                self._held = True
                w.part_xyz_m = None
        else:
            if self._held:
                vise = self.cfg.mill.vise_pose
                w.part_in_vise = math.dist(self.pose[:3], vise[:3]) <= w.grasp_tolerance_m
            self._held = False

    def kick(self) -> None:
        self._need()

    def unlock_protective_stop(self) -> None:
        self._need()
        self._log("unlock_protective_stop")
        self.protective_stopped = False

    def restart_control(self) -> None:
        self._need()
        self._log("restart_control")
        self.program_running = True

    # -- test helpers
    def moves(self) -> list[list[float]]:
        return [c.args[0] for c in self.commands if c.op in ("move_linear", "move_joint_to_pose")]
