"""The mock gripper's orientation check (robot.mock_ur.grasp) and its hook in the World."""

from __future__ import annotations

import math

import pytest

from robot.mock_ur.grasp import grasp_problem
from robot.mock_ur.world import World
from schemas import frames as F
from schemas.config import GripperConfig, MillConfig, MockConfig

BAR = (0.060, 0.020, 0.010)  # 60 mm along the part's x, 20 mm along its y


def tool_down(yaw_rad, p=(0.3, 0.0, 0.01)):
    """TCP pointing down, its closing axis (+x) at `yaw_rad` about base z."""
    return F.make_T(F.rot_z(yaw_rad) @ F.rot_x(math.pi), p)


def part(yaw_rad, p=(0.3, 0.0, 0.01)):
    return F.make_T(F.rot_z(yaw_rad), p)


@pytest.mark.parametrize("off_deg, ok", [(0, True), (9.5, True), (-9.5, True), (180, True), (10.5, False),
                                         (45, False), (90, False)])
def test_closing_axis_must_be_across_the_narrow_side(off_deg, ok):
    yaw = 0.4
    narrow = yaw + math.pi / 2  # the bar's narrow axis: its y
    why = grasp_problem(part(yaw), BAR, tool_down(narrow + math.radians(off_deg)), 0.085)
    assert (why is None) == ok
    if not ok:
        assert "off the part's narrow axis" in why


def test_round_part_any_yaw_and_too_wide_part():
    for yaw in (0.0, 0.7, 2.0):
        assert grasp_problem(part(0.3), (0.04, 0.04, 0.015), tool_down(yaw), 0.085) is None
    why = grasp_problem(part(0.0), (0.10, 0.09, 0.005), tool_down(math.pi / 2), 0.085)
    assert why is not None and "jaws open to 85.0 mm" in why


def _world():
    events = []
    w = World(GripperConfig(), MillConfig(), MockConfig(gripper_close_s=0.0),
              emit=lambda t, **kw: events.append({"type": t, **kw}))
    return w, events


def _close(w, T_tcp):
    bit = 1 << GripperConfig().close_output_bit
    w.update(0.0, 0, T_tcp)
    w.update(0.1, bit, T_tcp)
    w.update(0.2, bit, T_tcp)


def test_world_holds_a_bar_only_when_closed_across_it():
    w, events = _world()
    w.place_part("b", "bar", F.T_to_pose(part(0.0)), BAR)
    _close(w, tool_down(0.0))  # along the 60 mm length: slips
    assert w.held_id is None and w.parts["b"].location == "table"
    fault = [e for e in events if e["type"] == "fault"]
    assert fault and fault[-1]["name"] == "grasp_failed" and fault[-1]["part_id"] == "b"
    w.update(0.3, 0, tool_down(0.0))  # open again
    w.update(0.4, 0, tool_down(0.0))
    _close(w, tool_down(math.pi / 2 + math.radians(5)))  # across it, 5° off
    assert w.held_id == "b" and w.parts["b"].location == "gripper"
