"""Rigid transforms: 4x4 homogeneous matrices named `T_to_from`, UR rotation vectors <-> matrices.

`T_base_camera` maps camera-frame points into the base frame: `p_base = T_base_camera @ p_camera`.
Chains cancel inner names: `T_base_object = T_base_camera @ T_camera_object`.
UR poses are `[x, y, z, rx, ry, rz]` (m, rotation vector rad), named `*_pose`.
Points (w = 1) are translated; directions (w = 0) are only rotated.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

_EPS = 1e-12


def check_T(T: np.ndarray, name: str = "T") -> np.ndarray:
    """Validate a 4x4 homogeneous transform; raise ValueError naming what is wrong."""
    from schemas.config import check_transform

    T = np.asarray(T, dtype=float)
    check_transform(T, name)
    return T


def make_T(R: np.ndarray | None = None, t: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float)
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: `inv(T_a_b) == T_b_a`."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def rotvec_to_R(rotvec: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (axis * angle, rad) -> 3x3 rotation matrix."""
    r = np.asarray(rotvec, dtype=float)
    theta = float(np.linalg.norm(r))
    if theta < _EPS:
        return np.eye(3)
    k = r / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * K + (1.0 - math.cos(theta)) * (K @ K)


def R_to_rotvec(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> rotation vector with angle in [0, pi], accurate at every angle.

    The angle comes from atan2(|w|/2, (tr - 1)/2) (well conditioned everywhere, unlike acos near
    0 and pi). Below pi/2 the axis is the antisymmetric part w; above it, where w shrinks to
    nothing near pi (the tool-pointing-down case), the axis comes from the symmetric part
    (R + R^T)/2 - cos(theta) I = (1 - cos(theta)) k k^T, its sign from w.
    """
    R = np.asarray(R, dtype=float)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s2 = float(np.linalg.norm(w))  # 2 sin(theta)
    c = (float(np.trace(R)) - 1.0) / 2.0
    theta = math.atan2(s2 / 2.0, c)
    if theta < 1e-12:
        return 0.5 * w  # first order: w / (2 sin theta) * theta
    if theta < math.pi / 2:
        return w / s2 * theta
    B = (R + R.T) / 2.0 - c * np.eye(3)
    i = int(np.argmax(np.diag(B)))
    k = B[:, i] / math.sqrt(max(B[i, i], _EPS) * (1.0 - c))
    k /= np.linalg.norm(k)
    if float(k @ w) < 0:
        k = -k
    return k * theta


def pose_to_T(pose: Sequence[float] | np.ndarray) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] -> 4x4."""
    p = np.asarray(pose, dtype=float)
    if p.shape != (6,):
        raise ValueError(f"a UR pose has 6 values [x, y, z, rx, ry, rz], got shape {p.shape}")
    return make_T(rotvec_to_R(p[3:]), p[:3])


def T_to_pose(T: np.ndarray) -> list[float]:
    """4x4 -> UR pose [x, y, z, rx, ry, rz]."""
    return [float(v) for v in (*T[:3, 3], *R_to_rotvec(T[:3, :3]))]


def transform_point(T_to_from: np.ndarray, p_from: Sequence[float] | np.ndarray) -> np.ndarray:
    return T_to_from[:3, :3] @ np.asarray(p_from, dtype=float) + T_to_from[:3, 3]


def transform_direction(T_to_from: np.ndarray, d_from: Sequence[float] | np.ndarray) -> np.ndarray:
    return T_to_from[:3, :3] @ np.asarray(d_from, dtype=float)


def yaw_to_direction(yaw_rad: float) -> np.ndarray:
    """Unit direction in a frame's xy plane at `yaw_rad` from +x, counter-clockwise about +z."""
    return np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])


def direction_to_yaw(d: Sequence[float] | np.ndarray) -> float:
    """Yaw about +z of a direction's projection onto the xy plane."""
    return math.atan2(float(d[1]), float(d[0]))


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def wrap_pi(a_rad: float) -> float:
    """An angle to [-pi, pi): the one angle wrap of the project."""
    return (a_rad + math.pi) % (2.0 * math.pi) - math.pi


def wrap_half_turn(a_rad: float) -> float:
    """A pi-periodic angle (an axis, e.g. a box's width axis; not a direction) to (-pi/2, pi/2]."""
    return math.pi / 2.0 - (math.pi / 2.0 - a_rad) % math.pi


def rotation_angle_rad(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of the rotation between two orientations (geodesic distance on SO(3))."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, c)))
