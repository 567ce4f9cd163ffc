"""The mock arm: joint state, TCP offset and pose, payload, the safety limits of a step, and the
record of the motion it executes (`move_start` / `move_end` events). Pure logic: the controller
advances the motion each control cycle and decides what a violation does.
"""

from __future__ import annotations

import numpy as np

from robot import kinematics as K
from robot.mock_ur import motion as M
from robot.mock_ur.events import Emit
from schemas import frames as F
from schemas.config import MockConfig

_ZERO_TWIST = (0.0,) * 6


class Arm:
    """UR5e joints `q` (rad), speeds `qd` (rad/s), `T_flange_tcp`, the TCP pose in the base frame
    and the current motion with its motion clock."""

    def __init__(self, mock_cfg: MockConfig, emit: Emit) -> None:
        self.mock = mock_cfg
        self._emit = emit
        self.reset()

    def reset(self) -> None:
        """At the initial joints, at rest, no TCP offset, no payload."""
        self.q = np.asarray(self.mock.initial_q_rad, dtype=float)
        self.qd = np.zeros(6)
        self.T_flange_tcp = np.eye(4)
        self.payload_kg = 0.0
        self.payload_cog_m = (0.0, 0.0, 0.0)
        self.motion: M.Motion | None = None
        self.motion_elapsed_s = 0.0  # motion time (scaled), what the profile is evaluated at
        self.motion_last_s = 0.0  # wall time of the last motion step
        self.motion_async = False
        self.motion_target: list[float] | None = None
        self.reported_progress = 0  # the path waypoint last written to the progress word
        self.tcp_speed: tuple[float, ...] = _ZERO_TWIST
        self.update_tcp(0.0, moving=False)

    # ------------------------------------------------------------------ kinematics

    def update_tcp(self, dt_s: float, moving: bool) -> None:
        """TCP pose from `q`; its speed by finite difference over `dt_s` while moving."""
        T = K.fk(self.q) @ self.T_flange_tcp
        pose = F.T_to_pose(T)
        if moving and dt_s > 0:
            lin = [(pose[i] - self.tcp_pose[i]) / dt_s for i in range(3)]
            w = F.R_to_rotvec(T[:3, :3] @ self.T_base_tcp[:3, :3].T) / dt_s
            self.tcp_speed = (*lin, *w.tolist())
        else:
            self.tcp_speed = _ZERO_TWIST
        self.T_base_tcp = T
        self.tcp_pose = pose

    def flange_pose(self) -> list[float]:
        return F.T_to_pose(K.fk(self.q))

    def ik(self, T_base_tcp: np.ndarray, q_near: np.ndarray | list[float]) -> np.ndarray | None:
        """Joints putting the TCP at `T_base_tcp` (nearest branch to `q_near`), None if none."""
        return K.ik_nearest(T_base_tcp @ F.inv(self.T_flange_tcp), q_near)

    def set_tcp_offset(self, T_flange_tcp: np.ndarray) -> np.ndarray:
        """A new TCP offset; returns T_tcpnew_tcpold (what re-hangs a held part)."""
        T_old = self.T_flange_tcp
        self.T_flange_tcp = T_flange_tcp
        self.update_tcp(0.0, moving=False)
        return F.inv(self.T_flange_tcp) @ T_old

    def in_box(self, p_base_m: np.ndarray) -> bool:
        """Inside the [mock] safety box?"""
        lo, hi = self.mock.safety_min_m, self.mock.safety_max_m
        return all(lo[i] <= p_base_m[i] <= hi[i] for i in range(3))

    def violation(self, q_new: np.ndarray, step_s: float) -> str | None:
        """Why moving to `q_new` in `step_s` of motion time is a protective stop, else None."""
        if not K.within_joint_limits(q_new):
            return f"joint limit: q = {np.round(q_new, 4).tolist()}"
        dq = np.abs(q_new - self.q)
        # the joint speed limit (with margin) per motion second; a jump of more than 0.02 rad
        # in a cycle with no time step would be an IK branch flip
        if np.any(dq > np.asarray(K.QD_MAX_RADPS) * 1.5 * step_s + 0.02):
            return f"joint speed limit: {np.round(dq / max(step_s, 1e-9), 3).tolist()} rad/s"
        p = (K.fk(q_new) @ self.T_flange_tcp)[:3, 3]
        if not self.in_box(p):
            lo, hi = self.mock.safety_min_m, self.mock.safety_max_m
            return f"safety box: TCP at {np.round(p, 4).tolist()} outside {list(lo)}..{list(hi)}"
        return None

    # ------------------------------------------------------------------ the motion record

    def start(self, mot: M.Motion, now_s: float, async_: bool, target: list[float] | None) -> None:
        """Execute `mot` from now (a running motion is replaced)."""
        if self.motion is not None:
            self.drop_motion("replaced")
        self.motion = mot
        self.motion_last_s = now_s
        self.motion_elapsed_s = 0.0
        self.motion_async = async_
        self.motion_target = target
        self._emit("move_start", kind=mot.kind, target=target, async_=async_, tcp_pose=self.tcp_pose,
                   q=self.q.tolist(), duration_s=getattr(mot, "duration_s", None))

    def step_s(self, now_s: float, speed_fraction: float, slow_factor: float) -> float:
        """Advance the motion clock to `now_s`: wall time scaled by [mock] speed_scale, the speed
        slider and slow_moves (speeds are reported and limited per motion second, the arm's
        physical speeds)."""
        step = max(0.0, (now_s - self.motion_last_s) * self.mock.speed_scale * speed_fraction / slow_factor)
        self.motion_last_s = now_s
        self.motion_elapsed_s += step
        return step

    def drop_motion(self, result: str) -> None:
        """The motion ends here without coming to rest (replaced, or turned into a stop)."""
        if self.motion is not None:
            self._emit("move_end", kind=self.motion.kind, result=result, tcp_pose=self.tcp_pose)
            self.motion = None

    def finish(self, result: str) -> None:
        """The motion ended (arrived or stopped)."""
        mot, self.motion = self.motion, None
        if mot is not None:
            self._emit("move_end", kind=mot.kind, result=result, tcp_pose=self.tcp_pose, q=self.q.tolist())

    def abort(self, result: str) -> None:
        """Motion cut off (a stop, a halt, the program ending): at rest where it is."""
        self.finish(result)
        self.qd = np.zeros(6)
