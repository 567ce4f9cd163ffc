import math

import numpy as np

from robot import kinematics as K
from schemas import frames as F


def test_fk_home_matches_the_published_ur5e_geometry():
    # home: upper arm straight up (a2), forearm horizontal (a3), wrist 2 offset d5 along it,
    # shoulder offset d4 sideways, the flange d6 below the wrist, pointing down.
    T = K.fk(K.HOME_Q_RAD)
    np.testing.assert_allclose(T[:3, 3], [-0.3922 - 0.0997, -0.1333, 0.1625 + 0.425 - 0.0996], atol=1e-9)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-9)


def test_fk_zero_pose_is_the_stretched_arm():
    T = K.fk([0.0] * 6)
    np.testing.assert_allclose(T[:3, 3], [-(0.425 + 0.3922), -(0.1333 + 0.0996), 0.1625 - 0.0997], atol=1e-9)


def test_ik_returns_up_to_8_solutions_that_all_reproduce_the_pose():
    rng = np.random.default_rng(3)
    counts = []
    for _ in range(300):
        q = rng.uniform(-math.pi, math.pi, 6)
        T = K.fk(q)
        sols = K.ik_all(T)
        counts.append(len(sols))
        assert sols, f"no IK solution for a reachable pose (q = {q})"
        for s in sols:
            np.testing.assert_allclose(K.fk(s), T, atol=1e-9)
        assert len(sols) <= 8
    assert max(counts) == 8


def test_ik_nearest_picks_the_branch_of_the_current_joints():
    rng = np.random.default_rng(4)
    for _ in range(200):
        q = rng.uniform(-math.pi, math.pi, 6)
        q[2] = rng.uniform(-2.8, 2.8)
        sol = K.ik_nearest(K.fk(q), q + rng.normal(scale=0.01, size=6))
        assert sol is not None
        np.testing.assert_allclose(sol, q, atol=1e-6)


def test_ik_nearest_unwraps_beyond_pi_within_limits():
    q = np.array([4.0, -1.2, 1.0, -1.5, -1.6, -5.0])  # joints 1 and 6 beyond +-pi
    sol = K.ik_nearest(K.fk(q), q)
    np.testing.assert_allclose(sol, q, atol=1e-6)


def test_unreachable_pose_has_no_solution():
    T = F.make_T(np.eye(3), [2.0, 0.0, 0.5])  # 2 m away: the UR5e reaches 0.85 m
    assert K.ik_all(T) == []
    assert K.ik_nearest(T, K.HOME_Q_RAD) is None


def test_joint_limits():
    assert K.within_joint_limits(K.HOME_Q_RAD)
    assert not K.within_joint_limits([0, 0, math.pi + 0.01, 0, 0, 0])  # elbow is +-pi
    assert not K.within_joint_limits([2 * math.pi + 0.01, 0, 0, 0, 0, 0])
