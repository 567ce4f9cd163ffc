"""Motion of the mock arm: trapezoidal profiles for moveJ (joint space) and moveL (Cartesian,
orientation by slerp), stops with a deceleration, speed and servo modes.

Pure logic: each motion is advanced by `update(t_s, q_rad)` with the elapsed motion time and
returns the next joint vector (None when the path has no IK solution).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from robot import kinematics as K
from schemas import frames as F

# Orientation limits for moveL when rotation, not translation, dominates a move (UR's own
# controller uses the tool speed for both; an equivalent lever arm of 0.1 m is our choice).
ROT_LEVER_M = 0.1


def trapezoid_duration_s(dist: float, v: float, a: float) -> float:
    """Time of a rest-to-rest trapezoidal (or triangular) profile over `dist` at v, a."""
    dist = abs(dist)
    if dist <= 0.0:
        return 0.0
    if dist >= v * v / a:
        return dist / v + v / a
    return 2.0 * math.sqrt(dist / a)


def trapezoid_pos(t: float, dist: float, v: float, a: float) -> float:
    """Distance covered at time t of that profile (0 <= result <= dist)."""
    dist = abs(dist)
    if dist <= 0.0:
        return 0.0
    T = trapezoid_duration_s(dist, v, a)
    if t >= T:
        return dist
    if t <= 0:
        return 0.0
    if dist >= v * v / a:
        ta = v / a
        if t < ta:
            return 0.5 * a * t * t
        if t < T - ta:
            return 0.5 * a * ta * ta + v * (t - ta)
        r = T - t
        return dist - 0.5 * a * r * r
    th = T / 2.0
    if t < th:
        return 0.5 * a * t * t
    r = T - t
    return dist - 0.5 * a * r * r


class Motion:
    """Base: `kind` names it in events; `done` once it has arrived or stopped."""

    kind = "motion"
    done = False
    progress = 0  # waypoint index for path moves

    def update(self, t_s: float, q_rad: np.ndarray) -> np.ndarray | None:
        raise NotImplementedError


@dataclass
class JointMove(Motion):
    q0: np.ndarray
    q1: np.ndarray
    speed_radps: float
    accel_radps2: float
    kind: str = "moveJ"
    done: bool = False
    duration_s: float = field(init=False)

    def __post_init__(self) -> None:
        self.dq = self.q1 - self.q0
        self.dist = float(np.max(np.abs(self.dq))) if self.dq.size else 0.0
        self.duration_s = trapezoid_duration_s(self.dist, self.speed_radps, self.accel_radps2)

    def update(self, t_s: float, q_rad: np.ndarray) -> np.ndarray | None:
        if t_s >= self.duration_s or self.dist == 0.0:
            self.done = True
            return self.q1.copy()
        u = trapezoid_pos(t_s, self.dist, self.speed_radps, self.accel_radps2) / self.dist
        return self.q0 + u * self.dq


@dataclass
class LinearMove(Motion):
    """moveL: the TCP goes straight from T0 to T1 (orientation slerped), IK each step."""

    T_base_tcp0: np.ndarray
    T_base_tcp1: np.ndarray
    T_flange_tcp: np.ndarray
    speed_mps: float
    accel_mps2: float
    kind: str = "moveL"
    done: bool = False
    duration_s: float = field(init=False)

    def __post_init__(self) -> None:
        self.p0 = self.T_base_tcp0[:3, 3].copy()
        self.dp = self.T_base_tcp1[:3, 3] - self.p0
        self.R0 = self.T_base_tcp0[:3, :3].copy()
        self.rv = F.R_to_rotvec(self.R0.T @ self.T_base_tcp1[:3, :3])
        self.L = float(np.linalg.norm(self.dp))
        self.theta = float(np.linalg.norm(self.rv))
        t_lin = trapezoid_duration_s(self.L, self.speed_mps, self.accel_mps2)
        w, al = self.speed_mps / ROT_LEVER_M, self.accel_mps2 / ROT_LEVER_M
        w = min(w, math.pi)
        t_rot = trapezoid_duration_s(self.theta, w, al)
        if t_lin >= t_rot:
            self._prof = (self.L, self.speed_mps, self.accel_mps2)
        else:
            self._prof = (self.theta, w, al)
        self.duration_s = max(t_lin, t_rot)
        self.T_tcp_flange = F.inv(self.T_flange_tcp)

    def pose_at(self, u: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R0 @ F.rotvec_to_R(u * self.rv)
        T[:3, 3] = self.p0 + u * self.dp
        return T

    def update(self, t_s: float, q_rad: np.ndarray) -> np.ndarray | None:
        dist, v, a = self._prof
        if t_s >= self.duration_s or dist == 0.0:
            u = 1.0
        else:
            u = trapezoid_pos(t_s, dist, v, a) / dist
        q = K.ik_nearest(self.pose_at(u) @ self.T_tcp_flange, q_rad)
        if q is not None and u >= 1.0:
            self.done = True
        return q


@dataclass
class PathMove(Motion):
    """A sequence of moves (moveL/moveJ path, command 45); `progress` = current waypoint."""

    legs: list[tuple[str, np.ndarray, float, float]]  # (kind 'L'|'J', target pose or q, v, a)
    T_flange_tcp: np.ndarray
    kind: str = "movePath"
    done: bool = False

    def __post_init__(self) -> None:
        self._i = -1
        self._leg: Motion | None = None
        self._t0 = 0.0

    def update(self, t_s: float, q_rad: np.ndarray) -> np.ndarray | None:
        if self._leg is None or self._leg.done:
            self._i += 1
            if self._i >= len(self.legs):
                self.done = True
                return q_rad
            self.progress = self._i
            kind, target, v, a = self.legs[self._i]
            self._t0 = t_s
            if kind == "J":
                self._leg = JointMove(q_rad.copy(), np.asarray(target, dtype=float), v, a)
            else:
                T0 = K.fk(q_rad) @ self.T_flange_tcp
                self._leg = LinearMove(T0, F.pose_to_T(target), self.T_flange_tcp, v, a)
        return self._leg.update(t_s - self._t0, q_rad)


@dataclass
class StopMotion(Motion):
    """Decelerate every joint from `qd0` to rest in the same time T = speed / decel."""

    q0: np.ndarray
    qd0: np.ndarray
    duration_s: float
    kind: str = "stop"
    done: bool = False

    def update(self, t_s: float, q_rad: np.ndarray) -> np.ndarray | None:
        T = self.duration_s
        if T <= 0 or t_s >= T:
            self.done = True
            t_s = T
        if T <= 0:
            return q_rad
        return self.q0 + self.qd0 * (t_s - t_s * t_s / (2 * T))


@dataclass
class SpeedJ(Motion):
    """speedJ: ramp the joint speeds to `qd_target` at `accel`; runs until replaced or stopped."""

    qd_target: np.ndarray
    accel_radps2: float
    qd: np.ndarray
    kind: str = "speedJ"
    done: bool = False
    last_t: float = 0.0

    def update(self, t_s: float, q_rad: np.ndarray) -> np.ndarray | None:
        dt = max(0.0, t_s - self.last_t)
        self.last_t = t_s
        step = self.accel_radps2 * dt
        self.qd = self.qd + np.clip(self.qd_target - self.qd, -step, step)
        return q_rad + self.qd * dt


@dataclass
class SpeedL(Motion):
    """speedL: TCP twist [vx, vy, vz, wx, wy, wz] (base frame), ramped at `accel`."""

    xd_target: np.ndarray
    accel_mps2: float
    xd: np.ndarray
    T_flange_tcp: np.ndarray
    kind: str = "speedL"
    done: bool = False
    last_t: float = 0.0

    def update(self, t_s: float, q_rad: np.ndarray) -> np.ndarray | None:
        dt = max(0.0, t_s - self.last_t)
        self.last_t = t_s
        step = self.accel_mps2 * dt
        self.xd = self.xd + np.clip(self.xd_target - self.xd, -step, step)
        T = K.fk(q_rad) @ self.T_flange_tcp
        T1 = T.copy()
        T1[:3, 3] += self.xd[:3] * dt
        T1[:3, :3] = F.rotvec_to_R(self.xd[3:] * dt) @ T[:3, :3]
        return K.ik_nearest(T1 @ F.inv(self.T_flange_tcp), q_rad)


@dataclass
class Servo(Motion):
    """servoJ/servoL: track the latest target, limited by the joint speed limits."""

    q_target: np.ndarray
    kind: str = "servo"
    done: bool = False
    last_t: float = 0.0

    def update(self, t_s: float, q_rad: np.ndarray) -> np.ndarray | None:
        dt = max(0.0, t_s - self.last_t)
        self.last_t = t_s
        step = np.asarray(K.QD_MAX_RADPS) * dt
        return q_rad + np.clip(self.q_target - q_rad, -step, step)
