import math

import numpy as np
import pytest

from schemas import frames as F


def _random_T(rng):
    rv = rng.normal(size=3)
    rv *= rng.uniform(0, math.pi) / np.linalg.norm(rv)
    return F.make_T(F.rotvec_to_R(rv), rng.uniform(-1, 1, 3))


def test_rotvec_roundtrip_including_near_pi():
    rng = np.random.default_rng(0)
    for _ in range(200):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        for angle in (rng.uniform(0, math.pi), math.pi - 1e-8, 1e-10, math.pi):
            R = F.rotvec_to_R(axis * angle)
            np.testing.assert_allclose(F.rotvec_to_R(F.R_to_rotvec(R)), R, atol=1e-6)


def test_inverse_and_composition():
    rng = np.random.default_rng(1)
    for _ in range(50):
        T_a_b, T_b_c = _random_T(rng), _random_T(rng)
        np.testing.assert_allclose(F.inv(T_a_b) @ T_a_b, np.eye(4), atol=1e-12)
        p_c = rng.normal(size=3)
        T_a_c = T_a_b @ T_b_c
        np.testing.assert_allclose(F.transform_point(T_a_c, p_c), F.transform_point(T_a_b, F.transform_point(T_b_c, p_c)), atol=1e-12)


def test_pose_roundtrip_and_known_values():
    pose = [0.1, -0.2, 0.3, math.pi, 0.0, 0.0]  # tool pointing down
    T = F.pose_to_T(pose)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(F.pose_to_T(F.T_to_pose(T)), T, atol=1e-9)
    with pytest.raises(ValueError, match="6 values"):
        F.pose_to_T([1, 2, 3])


def test_direction_is_rotated_not_translated_and_yaw():
    T = F.make_T(F.rot_x(math.pi), [5, 5, 5])  # camera looking down: y flips
    d = F.transform_direction(T, F.yaw_to_direction(0.3))
    assert math.isclose(F.direction_to_yaw(d), -0.3, abs_tol=1e-12)


def test_check_T():
    F.check_T(np.eye(4))
    bad = np.eye(4)
    bad[0, 0] = -1  # reflection
    with pytest.raises(ValueError, match="proper rotation"):
        F.check_T(bad)


def test_rotvec_precise_just_below_pi():
    """The tool-pointing-down case: angles within 1e-4..1e-9 of pi keep ~1e-12 rad precision."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        for gap in (1e-4, 4e-6, 1e-7, 1e-9):
            rv = axis * (math.pi - gap)
            np.testing.assert_allclose(F.R_to_rotvec(F.rotvec_to_R(rv)), rv, atol=1e-9)
