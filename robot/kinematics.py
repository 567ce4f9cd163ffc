"""UR5e kinematics: forward kinematics, the analytic inverse (all 8 branches) and joint limits.

Frames: the base frame is the UR controller's base frame (DH frame 0, +z up); `fk` gives
`T_base_flange` (the tool flange, DH frame 6). A TCP offset is applied by the caller:
`T_base_tcp = T_base_flange @ T_flange_tcp`. Joint angles in rad, lengths in m.

DH parameters are the ones Universal Robots publishes for the UR5e
(standard DH: T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from schemas import frames
from schemas.frames import inv

# UR5e, published DH parameters (m, rad)
D_M = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
A_M = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
ALPHA_RAD = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

# Joint position limits (rad). The elbow is limited to +-pi by self-collision (as in UR's own
# ur_description joint_limits.yaml); the other joints to +-2 pi.
Q_MIN_RAD = (-2 * math.pi, -2 * math.pi, -math.pi, -2 * math.pi, -2 * math.pi, -2 * math.pi)
Q_MAX_RAD = (2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)
QD_MAX_RADPS = (math.pi,) * 6  # 180 deg/s on every UR5e joint

HOME_Q_RAD = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)


def dh_T(i: int, theta_rad: float) -> np.ndarray:
    """T_{i-1}_{i}: the transform of DH link i (0-based) at joint angle `theta_rad`."""
    ct, st = math.cos(theta_rad), math.sin(theta_rad)
    ca, sa = math.cos(ALPHA_RAD[i]), math.sin(ALPHA_RAD[i])
    return np.array([
        [ct, -st * ca, st * sa, A_M[i] * ct],
        [st, ct * ca, -ct * sa, A_M[i] * st],
        [0.0, sa, ca, D_M[i]],
        [0.0, 0.0, 0.0, 1.0],
    ])


def fk(q_rad: Sequence[float]) -> np.ndarray:
    """T_base_flange for joint angles `q_rad` (6,)."""
    T = dh_T(0, q_rad[0])
    for i in range(1, 6):
        T = T @ dh_T(i, q_rad[i])
    return T


def within_joint_limits(q_rad: Sequence[float], margin_rad: float = 0.0) -> bool:
    return all(lo + margin_rad <= q <= hi - margin_rad for q, lo, hi in zip(q_rad, Q_MIN_RAD, Q_MAX_RAD, strict=True))


def ik_all(T_base_flange: np.ndarray, q6_default_rad: float = 0.0) -> list[np.ndarray]:
    """All analytic IK solutions (up to 8) of a flange pose, each joint wrapped to [-pi, pi).

    At a wrist singularity (sin q5 ~ 0) q6 is not determined; `q6_default_rad` is used.
    Returns an empty list when the pose is out of reach.
    """
    T = np.asarray(T_base_flange, dtype=float)
    d1, d4, d6 = D_M[0], D_M[3], D_M[5]
    a2, a3 = A_M[1], A_M[2]
    p05 = T @ np.array([0.0, 0.0, -d6, 1.0])
    r_xy = math.hypot(p05[0], p05[1])
    if r_xy < abs(d4) - 1e-12:
        return []
    phi1 = math.atan2(p05[1], p05[0])
    phi2 = math.acos(max(-1.0, min(1.0, d4 / r_xy)))
    T60 = inv(T)
    sols: list[np.ndarray] = []
    for s1 in (1.0, -1.0):
        q1 = phi1 + s1 * phi2 + math.pi / 2
        s_1, c_1 = math.sin(q1), math.cos(q1)
        c5 = (T[0, 3] * s_1 - T[1, 3] * c_1 - d4) / d6
        if abs(c5) > 1.0 + 1e-9:
            continue
        c5 = max(-1.0, min(1.0, c5))
        for s5 in (1.0, -1.0):
            q5 = s5 * math.acos(c5)
            sin5 = math.sin(q5)
            if abs(sin5) < 1e-9:
                q6 = q6_default_rad
            else:
                q6 = math.atan2((-T60[1, 0] * s_1 + T60[1, 1] * c_1) / sin5,
                                (T60[0, 0] * s_1 - T60[0, 1] * c_1) / sin5)
            T14 = inv(dh_T(0, q1)) @ T @ inv(dh_T(4, q5) @ dh_T(5, q6))
            p13 = T14 @ np.array([0.0, -d4, 0.0, 1.0])
            r2 = p13[0] ** 2 + p13[1] ** 2
            c3 = (r2 - a2 * a2 - a3 * a3) / (2 * a2 * a3)
            if abs(c3) > 1.0 + 1e-9:
                continue
            c3 = max(-1.0, min(1.0, c3))
            r = math.sqrt(r2)
            for s3 in (1.0, -1.0):
                q3 = s3 * math.acos(c3)
                q2 = -math.atan2(p13[1], -p13[0]) + math.asin(max(-1.0, min(1.0, a3 * math.sin(q3) / r)))
                T34 = inv(dh_T(1, q2) @ dh_T(2, q3)) @ T14
                q4 = math.atan2(T34[1, 0], T34[0, 0])
                sols.append(np.array([frames.wrap_pi(x) for x in (q1, q2, q3, q4, q5, q6)]))
    del d1
    return sols


def _nearest_equivalent(q: np.ndarray, q_near: np.ndarray) -> np.ndarray:
    """Shift each joint by multiples of 2 pi towards `q_near`, staying inside the joint limits."""
    out = q.copy()
    for j in range(6):
        best = out[j]
        for k in (-2, -1, 0, 1, 2):
            cand = q[j] + 2 * math.pi * k
            if Q_MIN_RAD[j] <= cand <= Q_MAX_RAD[j] and abs(cand - q_near[j]) < abs(best - q_near[j]):
                best = cand
        out[j] = best
    return out


def ik_nearest(T_base_flange: np.ndarray, q_near_rad: Sequence[float],
               max_error_m: float = 1e-6) -> np.ndarray | None:
    """The IK solution closest (max joint distance) to `q_near_rad`, inside the joint limits.

    Every candidate is checked by forward kinematics; None when no solution exists.
    """
    q_near = np.asarray(q_near_rad, dtype=float)
    best: np.ndarray | None = None
    best_d = math.inf
    for q in ik_all(T_base_flange, q6_default_rad=float(q_near[5])):
        qq = _nearest_equivalent(q, q_near)
        if not within_joint_limits(qq):
            continue
        d = float(np.max(np.abs(qq - q_near)))
        if d < best_d:
            T = fk(qq)
            if np.linalg.norm(T[:3, 3] - T_base_flange[:3, 3]) > max_error_m:
                continue
            best, best_d = qq, d
    return best
