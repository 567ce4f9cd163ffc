"""The mock's world through the real ur_rtde clients: gripper, parts, the CNC mill handshake."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot.mock_ur.launcher import MockUR
from schemas.config import GripperConfig, MillConfig
from tests.conftest import wait_for

pytestmark = pytest.mark.integration

HOST = "127.0.0.32"
G = GripperConfig()
MILL = MillConfig()
TOOL_DOWN = [3.14159265, 0.0, 0.0]
TCP_OFFSET = [0.0, 0.0, 0.15, 0.0, 0.0, 0.0]


@pytest.fixture(scope="module")
def mock(tmp_path_factory):
    # motion 4x faster than real time: these tests are about the world, not the timing
    cfg = tmp_path_factory.mktemp("mockcfg") / "cell.toml"
    cfg.write_text("[mock]\nspeed_scale = 4.0\n")
    with MockUR(HOST, config_path=cfg) as m:
        yield m


@pytest.fixture
def arm(mock):
    """(mock, receive, control, io) with a 0.15 m TCP offset, arm over the table."""
    import rtde_control
    import rtde_io
    import rtde_receive

    mock.control.reset()
    r = rtde_receive.RTDEReceiveInterface(HOST)
    c = rtde_control.RTDEControlInterface(HOST)
    io = rtde_io.RTDEIOInterface(HOST)
    try:
        assert c.setTcp(TCP_OFFSET)
        assert c.moveJ_IK([0.35, 0.0, 0.15, *TOOL_DOWN], 2.0, 3.0)
        yield mock, r, c, io
    finally:
        io.disconnect()
        c.disconnect()
        r.disconnect()


def _gripper(io, close: bool) -> None:
    bit = G.close_output_bit
    if bit >= 16:
        io.setToolDigitalOut(bit - 16, close)
    elif bit >= 8:
        io.setConfigurableDigitalOut(bit - 8, close)
    else:
        io.setStandardDigitalOut(bit, close)


def _out(io, bit: int, value: bool) -> None:
    assert bit < 8
    io.setStandardDigitalOut(bit, value)


def test_gripper_grasps_carries_and_releases_a_part_onto_the_table(arm):
    mock, r, c, io = arm
    mock.control.place_part("p1", "cube", [0.35, 0.0, 0.03, 0.0, 0.0, 0.4], width_m=0.04, thickness_m=0.03)
    assert c.moveL([0.35, 0.0, 0.031, *TOOL_DOWN], 0.25, 1.2)  # 1 mm above the top-face centre
    _gripper(io, True)
    wait_for(lambda: r.getDigitalInState(G.held_input_bit), 2, what="object held input")
    part = mock.control.part("p1")
    assert part["location"] == "gripper"
    closed = [e for e in mock.control.events(types=["gripper"]) if e["state"] == "closed"][-1]
    assert closed["part_id"] == "p1"
    assert np.linalg.norm(np.subtract(closed["tcp_pose"][:3], [0.35, 0.0, 0.03])) < 0.0015
    # carried with the TCP
    assert c.moveL([0.30, 0.10, 0.20, *TOOL_DOWN], 0.5, 2.0)
    part = mock.control.part("p1")
    np.testing.assert_allclose(part["pose"][:3], [0.30, 0.10, 0.20 - 0.001], atol=1e-4)
    # released: falls onto the table upright, keeping its yaw
    _gripper(io, False)
    wait_for(lambda: not r.getDigitalInState(G.held_input_bit), 2, what="held input off")
    part = mock.control.part("p1")
    assert part["location"] == "table"
    np.testing.assert_allclose(part["pose"][:3], [0.30, 0.10, 0.03], atol=1e-4)
    np.testing.assert_allclose(part["pose"][3:], [0.0, 0.0, 0.4], atol=1e-3)


def test_gripper_closing_away_from_the_part_holds_nothing(arm):
    mock, r, c, io = arm
    mock.control.place_part("p2", "cube", [0.35, 0.0, 0.03, 0.0, 0.0, 0.0])
    assert c.moveL([0.35, 0.01, 0.03, *TOOL_DOWN], 0.25, 1.2)  # 10 mm off: beyond grasp_tolerance_m
    _gripper(io, True)
    wait_for(lambda: mock.control.world()["gripper"]["state"] == "closed", 2, what="gripper closed")
    w = mock.control.world()
    assert w["gripper"]["held_part_id"] is None
    assert not r.getDigitalInState(G.held_input_bit)
    assert mock.control.part("p2")["location"] == "table"


def test_gripper_empty_fault_closes_on_nothing(arm):
    mock, r, c, io = arm
    mock.control.place_part("p3", "cube", [0.35, 0.0, 0.03, 0.0, 0.0, 0.0])
    mock.control.inject("gripper_empty", count=1)
    assert c.moveL([0.35, 0.0, 0.03, *TOOL_DOWN], 0.25, 1.2)
    _gripper(io, True)
    wait_for(lambda: mock.control.world()["gripper"]["state"] == "closed", 2, what="gripper closed")
    assert mock.control.world()["gripper"]["held_part_id"] is None
    assert not r.getDigitalInState(G.held_input_bit)
    _gripper(io, False)
    wait_for(lambda: mock.control.world()["gripper"]["state"] == "open", 2, what="gripper open")
    _gripper(io, True)  # the fault was for one close only
    wait_for(lambda: r.getDigitalInState(G.held_input_bit), 2, what="held on the second try")


def test_machine_tending_handshake_in_order(arm):
    mock, r, c, io = arm
    t0 = mock.control.world()["now_s"]
    vise = list(MILL.vise_pose)
    mock.control.place_part("p4", "blank", [0.35, 0.0, 0.03, 0.0, 0.0, 0.0], thickness_m=0.03)
    assert c.moveL([0.35, 0.0, 0.03, *TOOL_DOWN], 0.25, 1.2)
    _gripper(io, True)
    wait_for(lambda: r.getDigitalInState(G.held_input_bit), 2, what="held")
    assert c.moveL([0.35, 0.0, 0.15, *TOOL_DOWN], 0.5, 2.0)
    # open the door, wait for the mill's answer
    assert r.getDigitalInState(MILL.door_closed_input_bit)
    _out(io, MILL.door_open_output_bit, True)
    wait_for(lambda: r.getDigitalInState(MILL.door_open_input_bit), 3, what="door open")
    assert not r.getDigitalInState(MILL.door_closed_input_bit)
    assert c.moveJ_IK(vise, 2.0, 3.0)
    _gripper(io, False)
    wait_for(lambda: mock.control.part("p4")["location"] == "vise", 2, what="part in the vise")
    assert c.moveJ_IK([0.35, 0.0, 0.15, *TOOL_DOWN], 2.0, 3.0)
    _out(io, MILL.door_open_output_bit, False)
    wait_for(lambda: r.getDigitalInState(MILL.door_closed_input_bit), 3, what="door closed")
    _out(io, MILL.vise_clamp_output_bit, True)
    wait_for(lambda: r.getDigitalInState(MILL.vise_clamped_input_bit), 3, what="vise clamped")
    _out(io, MILL.cycle_start_output_bit, True)
    wait_for(lambda: r.getDigitalInState(MILL.busy_input_bit), 2, what="mill busy")
    _out(io, MILL.cycle_start_output_bit, False)
    wait_for(lambda: r.getDigitalInState(MILL.cycle_complete_input_bit), 5, what="cycle complete")
    assert not r.getDigitalInState(MILL.busy_input_bit)
    assert mock.control.part("p4")["machined"]
    states = [e["state"] for e in mock.control.events(since=t0, types=["mill"])]
    assert states == ["door_opening", "door_open", "door_closing", "door_closed", "vise_clamping",
                      "vise_clamped", "busy", "cycle_complete"]


def test_cycle_start_with_the_door_open_is_rejected(arm):
    mock, r, c, io = arm
    _out(io, MILL.door_open_output_bit, True)
    wait_for(lambda: r.getDigitalInState(MILL.door_open_input_bit), 3, what="door open")
    _out(io, MILL.cycle_start_output_bit, True)
    wait_for(lambda: mock.control.events(types=["mill"])[-1]["state"] == "cycle_start_rejected", 2,
             what="the mill to reject the start")
    assert not r.getDigitalInState(MILL.busy_input_bit)


def test_door_stuck_fault_keeps_the_door_shut(arm):
    mock, r, c, io = arm
    mock.control.inject("door_stuck")
    _out(io, MILL.door_open_output_bit, True)
    wait_for(lambda: any(e["state"] == "door_stuck" for e in mock.control.events(types=["mill"])), 2,
             what="door_stuck event")
    w = mock.control.world()
    assert w["mill"]["door"] == "closed"
    assert r.getDigitalInState(MILL.door_closed_input_bit) and not r.getDigitalInState(MILL.door_open_input_bit)
    mock.control.clear_faults()
    _out(io, MILL.door_open_output_bit, False)
    _out(io, MILL.door_open_output_bit, True)
    wait_for(lambda: r.getDigitalInState(MILL.door_open_input_bit), 3, what="door opens after clear_faults")


def test_place_remove_and_world_view(mock):
    mock.control.reset()
    mock.control.place_part("a", "cube", [0.1, 0.2, 0.02, 0, 0, 0])
    mock.control.place_part("b", "disc", [0.15, -0.55, 0.12, 0, 0, 0], location="vise")
    w = mock.control.world()
    assert {p["part_id"]: p["location"] for p in w["parts"]} == {"a": "table", "b": "vise"}
    assert w["mill"]["part_in_vise"] == "b"
    mock.control.remove_part("a")
    assert [p["part_id"] for p in mock.control.world()["parts"]] == ["b"]
    from schemas.errors import ArmError

    with pytest.raises(ArmError, match="no part"):
        mock.control.remove_part("a")
    with pytest.raises(ArmError, match="pose needs 6"):
        mock.control.place_part("c", "x", [0, 0, 0])


def test_part_handed_to_the_gripper_hangs_from_the_flange(arm):
    """A calibration target handed to the gripper (operator closes it) stays put on the flange
    when the TCP offset changes, and drops to the table when the gripper opens."""
    mock, r, c, io = arm
    # the arm at rest, as the mock has it (the receive client's latest sample may be from before
    # the fixture's move ended: a pose a few micrometres short, which the 1e-6 check below fails)
    w = mock.control.world()
    assert not w["moving"]
    tcp = w["tcp_pose"]
    mock.control.place_part("target", "puck", [*tcp[:3], 0.0, 0.0, 0.0], location="gripper")
    assert wait_for(lambda: r.getDigitalOutState(G.close_output_bit), 2, what="gripper output closed with it")
    part = mock.control.part("target")
    assert part["location"] == "gripper"
    np.testing.assert_allclose(part["pose"][:3], tcp[:3], atol=1e-9)
    assert c.setTcp([0.0, 0.0, 0.20, 0.0, 0.0, 0.0])  # a new TCP offset: the part does not move
    wait_for(lambda: abs(r.getActualTCPPose()[2] - (tcp[2] - 0.05)) < 1e-6, 2, what="the new TCP")
    np.testing.assert_allclose(mock.control.part("target")["pose"][:3], tcp[:3], atol=1e-9)
    assert wait_for(lambda: r.getDigitalInState(G.held_input_bit), 2, what="held input")
    mock.control.set_output(G.close_output_bit, False)  # the gripper opens: the part drops to the table
    wait_for(lambda: mock.control.part("target")["location"] == "table", 2, what="the part on the table")
    assert mock.control.part("target")["pose"][2] == pytest.approx(0.02)
    from schemas.errors import ArmError

    with pytest.raises(ArmError, match="bit must be 0..17"):
        mock.control.set_output(40, True)


def test_gripper_closing_along_a_bar_slips_and_across_it_holds(arm):
    """The mock's orientation check through the real clients: a wrong grasp fails in simulation."""
    from schemas import frames as F

    mock, r, c, io = arm
    mock.control.place_part("bar", "bar", [0.35, 0.0, 0.01, 0.0, 0.0, 0.0], width_m=0.06, depth_m=0.02,
                            thickness_m=0.01)
    assert c.moveL([0.35, 0.0, 0.01, *TOOL_DOWN], 0.25, 1.2)  # closing axis = base x = the bar's length
    _gripper(io, True)
    wait_for(lambda: mock.control.world()["gripper"]["state"] == "closed", 2, what="gripper closed")
    assert mock.control.world()["gripper"]["held_part_id"] is None
    assert any(e["name"] == "grasp_failed" for e in mock.control.events(types=["fault"]))
    _gripper(io, False)
    wait_for(lambda: mock.control.world()["gripper"]["state"] == "open", 2, what="gripper open")
    across = F.T_to_pose(F.make_T(F.rot_z(math.pi / 2) @ F.rot_x(math.pi), [0.35, 0.0, 0.01]))
    assert c.moveL(across, 0.25, 1.2)
    _gripper(io, True)
    wait_for(lambda: r.getDigitalInState(G.held_input_bit), 2, what="held across the bar")
    assert mock.control.part("bar")["location"] == "gripper"
    _gripper(io, False)
