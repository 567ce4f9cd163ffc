"""Non-finite or malformed targets never leave the agent: `checked_target`, `UrDriverArm` (nothing
reaches its child process) and `SimArm` refuse them the same way. Pure logic: no child, no mock
(the same refusal against the real mock is in test_mock_nonfinite.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot.arm import InvalidTarget, SimArm, checked_target
from robot.driver import UrDriverArm
from schemas.config import load_config
from schemas.errors import ArmError
from tests.conftest import EXAMPLE_CONFIG

NAN, INF = math.nan, math.inf
GOOD_POSE = [0.4, -0.02, 0.12, math.pi, 0.0, 0.0]


def _with(pose, i, v):
    p = list(pose)
    p[i] = v
    return p


@pytest.fixture
def cfg():
    return load_config(EXAMPLE_CONFIG)


# ----------------------------------------------------------------------------- the pure check


def test_checked_target_returns_the_pose_as_floats():
    out = checked_target("move_linear", np.asarray(GOOD_POSE), speed_mps=0.25, accel_mps2=np.float64(1.2))
    assert out == GOOD_POSE and all(type(v) is float for v in out)
    assert checked_target("stop_linear", decel_mps2=1) == []


@pytest.mark.parametrize("bad", [NAN, INF, -INF])
@pytest.mark.parametrize("i", range(6))
def test_checked_target_refuses_a_non_finite_pose_value(i, bad):
    with pytest.raises(InvalidTarget) as e:
        checked_target("move_linear", _with(GOOD_POSE, i, bad), speed_mps=0.25, accel_mps2=1.2)
    msg = str(e.value)
    assert msg.startswith(f"move_linear: pose[{i}] = {bad!r} is not finite")
    assert "\n" not in msg
    assert isinstance(e.value, ArmError)  # the CLI and the agent handle it as any arm refusal


@pytest.mark.parametrize("bad", [NAN, INF, -INF])
@pytest.mark.parametrize("name", ["speed_mps", "accel_mps2"])
def test_checked_target_refuses_a_non_finite_speed_or_acceleration(name, bad):
    scalars = {"speed_mps": 0.25, "accel_mps2": 1.2, name: bad}
    with pytest.raises(InvalidTarget, match=rf"^move_linear: {name} = {bad!r} is not finite"):
        checked_target("move_linear", GOOD_POSE, **scalars)


@pytest.mark.parametrize("pose", [GOOD_POSE[:5], [*GOOD_POSE, 0.0], []])
def test_checked_target_refuses_a_pose_of_the_wrong_length(pose):
    with pytest.raises(InvalidTarget, match=rf"^move_linear: pose has {len(pose)} values, not 6"):
        checked_target("move_linear", pose)


@pytest.mark.parametrize("value", ["0.25", None, True, 1j])
def test_checked_target_refuses_what_is_not_a_number(value):
    with pytest.raises(InvalidTarget, match=r"^move_joint_to_pose: speed_radps = .* is not a number"):
        checked_target("move_joint_to_pose", GOOD_POSE, speed_radps=value, accel_radps2=1.4)
    with pytest.raises(InvalidTarget, match=r"^check_targets: poses\[0\]"):
        checked_target("check_targets", 0.4, pose_name="poses[0]")


# ----------------------------------------------------------------------------- UrDriverArm

# (op name, call with a non-finite value, the bad value's name in the message)
BAD_CALLS = [
    ("move_linear", lambda a: a.move_linear(_with(GOOD_POSE, 2, NAN), 0.25, 1.2), "pose[2] = nan"),
    ("move_linear", lambda a: a.move_linear(GOOD_POSE, INF, 1.2), "speed_mps = inf"),
    ("move_linear", lambda a: a.move_linear(GOOD_POSE, 0.25, NAN), "accel_mps2 = nan"),
    ("move_linear", lambda a: a.move_linear(GOOD_POSE[:5], 0.25, 1.2), "pose has 5 values"),
    ("move_joint_to_pose", lambda a: a.move_joint_to_pose(_with(GOOD_POSE, 4, -INF), 1.05, 1.4), "pose[4] = -inf"),
    ("move_joint_to_pose", lambda a: a.move_joint_to_pose(GOOD_POSE, NAN, 1.4), "speed_radps = nan"),
    ("move_joint_to_pose", lambda a: a.move_joint_to_pose(GOOD_POSE, 1.05, INF), "accel_radps2 = inf"),
    ("check_targets", lambda a: a.check_targets([GOOD_POSE, _with(GOOD_POSE, 0, NAN)]), "poses[1][0] = nan"),
    ("check_targets", lambda a: a.check_targets([[*GOOD_POSE, 1.0]]), "poses[0] has 7 values"),
    ("stop_linear", lambda a: a.stop_linear(NAN), "decel_mps2 = nan"),
]


class _Recorder:
    """Stands in for `UrDriverArm._call`: what would have been written to the child."""

    def __init__(self):
        self.sent: list[tuple[str, dict]] = []

    def __call__(self, op, args=None, **kw):
        self.sent.append((op, args))
        return [[True, True]] * len((args or {}).get("poses", []))


@pytest.mark.parametrize(("op", "call", "what"), BAD_CALLS, ids=[c[2] for c in BAD_CALLS])
def test_driver_refuses_before_anything_reaches_the_child(cfg, op, call, what):
    arm = UrDriverArm(cfg)
    arm._call = sent = _Recorder()
    with pytest.raises(InvalidTarget) as e:
        call(arm)
    assert str(e.value).startswith(f"{op}: {what}"), str(e.value)
    assert sent.sent == []
    assert arm.pid is None  # and no child was ever started for it


def test_driver_sends_good_targets_as_plain_floats(cfg):
    """The other side of the refusal above: a good call does reach the child."""
    arm = UrDriverArm(cfg)
    arm._call = sent = _Recorder()
    arm.move_linear(np.asarray(GOOD_POSE), np.float64(0.25), 1)
    arm.move_joint_to_pose(tuple(GOOD_POSE), 1.05, 1.4)
    assert arm.check_targets([GOOD_POSE]) == [(True, True)]
    arm.stop_linear(2)
    assert sent.sent == [
        ("move_l", {"pose": GOOD_POSE, "speed_mps": 0.25, "accel_mps2": 1.0}),
        ("move_j_ik", {"pose": GOOD_POSE, "speed_radps": 1.05, "accel_radps2": 1.4}),
        ("check_targets", {"poses": [GOOD_POSE]}),
        ("stop_l", {"decel_mps2": 2.0}),
    ]
    assert all(type(v) is float for v in sent.sent[0][1]["pose"])  # JSON-safe, no numpy scalars


def test_driver_does_not_start_a_child_for_a_non_finite_tcp_offset(cfg, caplog):
    bad = cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"tcp_offset_pose": (0, 0, NAN, 0, 0, 0)})})
    arm = UrDriverArm(bad)
    spawned = []
    arm._spawn = lambda: spawned.append(True)
    assert arm.ensure_connected() is False  # never raises: logs and reports not usable
    assert spawned == []
    assert "connect: tcp_offset_pose[2] = nan is not finite" in caplog.text


# ----------------------------------------------------------------------------- SimArm


@pytest.mark.parametrize(("op", "call", "what"), BAD_CALLS, ids=[c[2] for c in BAD_CALLS])
def test_sim_arm_refuses_the_same_way(cfg, op, call, what):
    arm = SimArm(cfg)
    assert arm.ensure_connected()
    start = list(arm.pose)
    with pytest.raises(InvalidTarget) as e:
        call(arm)
    assert str(e.value).startswith(f"{op}: {what}"), str(e.value)
    assert arm.commands == []  # nothing recorded: the "controller" never saw it
    for _ in range(arm.move_polls + 1):
        st = arm.state()
    assert list(st.tcp_pose) == start and not st.async_running
    # and the arm still takes a good move afterwards
    arm.move_linear(GOOD_POSE, 0.25, 1.2)
    assert arm.moves() == [GOOD_POSE]
