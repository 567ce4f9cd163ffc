"""Motion primitives (SimArm): a refused command or an ended program says what is behind it."""

from __future__ import annotations

import threading

import pytest

from robot.arm import ProtectiveStop, SimArm
from robot.clock import Clock
from robot.motion import Motion
from schemas.config import load_config
from schemas.errors import ArmError
from tests.conftest import EXAMPLE_CONFIG

POSE = [0.3, 0.0, 0.25, 3.14159, 0.0, 0.0]


def motion() -> tuple[Motion, SimArm]:
    cfg = load_config(EXAMPLE_CONFIG)
    arm = SimArm(cfg)
    assert arm.ensure_connected()
    return Motion(cfg, arm, threading.Event(), Clock()), arm


def test_a_move_refused_by_a_stop_is_reported_as_the_stop():
    m, arm = motion()
    arm.protective_stopped = True  # the stop came between the checks and the command
    with pytest.raises(ProtectiveStop, match="safety mode 3"):
        m.move(POSE)


def test_an_ended_program_is_named_as_not_a_stop():
    m, arm = motion()
    arm.program_running = False
    with pytest.raises(ArmError, match="not by a protective or emergency stop") as e:
        m.move(POSE)
    assert not isinstance(e.value, ProtectiveStop)


def test_non_finite_target_never_reaches_the_arm():
    m, arm = motion()
    with pytest.raises(ArmError, match="non-finite"):
        m.move([float("nan")] * 6)
    assert arm.moves() == []
