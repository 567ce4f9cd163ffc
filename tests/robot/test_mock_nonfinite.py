"""Non-finite targets, both layers against the mock controller.

1. The mock: a NaN or inf arriving in the control script's input registers (move targets, speeds,
   accelerations, servo/speed targets, the watchdog rate, a path waypoint) halts the program with
   a `script_error` before anything moves, as a real controller's runtime error does. Written by a
   raw RTDE client (`RawRtdeClient`), not ur_rtde, so nothing on the client side can refuse it first.
2. The agent's driver: `UrDriverArm` refuses the same values before they reach its child process,
   so the controller never sees them (the pure-logic side of this is test_arm_targets.py).
"""

from __future__ import annotations

import math
import socket
import struct

import pytest

from robot.arm import InvalidTarget
from robot.driver import UrDriverArm
from robot.mock_ur import rtde as R
from robot.mock_ur.rawclient import RawRtdeClient
from schemas.config import load_config
from tests.conftest import EXAMPLE_CONFIG, wait_for

pytestmark = pytest.mark.integration

HOST = "127.0.0.36"
NAN, INF = math.nan, math.inf

CONTROL_OUTPUTS = ["timestamp", "robot_status_bits", "safety_status_bits", "runtime_state",
                   "output_int_register_0", "output_int_register_1", "output_int_register_2",
                   *(f"output_double_register_{i}" for i in range(6))]
# one input recipe for every command: command id, its int argument (async), 18 double arguments
REGISTERS = ["input_int_register_0", "input_int_register_1", *(f"input_double_register_{i}" for i in range(18))]
PROGRAM_HEAD = "def rtde_control():\n  # float register offset\n  0\n  # int register offset\n  0\n"


class RawControl:
    """The register side of RTDEControlInterface by hand: the control script's command protocol
    (protocol doc section 9) on a connection that owns input_int_register_0."""

    def __init__(self, host: str) -> None:
        self.rtde = RawRtdeClient(host)
        self.rtde.handshake(CONTROL_OUTPUTS, start=False)
        self.recipe_id, types = self.rtde.setup_inputs(REGISTERS)
        assert "IN_USE" not in types and "NOT_FOUND" not in types, types

    def command(self, cmd: int, doubles=(), int1: int = 0) -> None:
        d = [float(x) for x in doubles] + [0.0] * (18 - len(doubles))
        self.rtde.send(R.DATA_PACKAGE, bytes([self.recipe_id]) + struct.pack(">ii18d", cmd, int1, *d))

    def close(self) -> None:
        self.rtde.close()


def _upload(mock, body: str = "") -> None:
    """Send a control program on the script port and wait until it plays."""
    t0 = mock.control.world()["now_s"]
    with socket.create_connection((mock.host, 30003), timeout=5.0) as s:
        s.sendall((PROGRAM_HEAD + body + "end\n").encode())
    wait_for(lambda: [e for e in mock.control.events(since=t0, types=["program"]) if e["state"] == "playing"],
             5, what="the uploaded program to play")


@pytest.fixture
def raw(fresh):
    _upload(fresh)
    c = RawControl(fresh.host)
    try:
        yield c
    finally:
        c.close()


def _stopped(mock, t0: float):
    return [e for e in mock.control.events(since=t0, types=["program"]) if e["state"] == "stopped"]


def _below(world, dz_m=0.05):
    p = list(world["tcp_pose"])
    p[2] -= dz_m
    return p


def test_a_finite_move_through_the_raw_registers_moves(fresh, raw):
    """The control for the refusals below: the same raw path does drive the arm."""
    w0 = fresh.control.world()
    raw.command(3, [*_below(w0), 0.25, 1.2])
    wait_for(lambda: fresh.control.events(since=w0["now_s"], types=["move_end"]), 5, what="the move to end")
    w1 = fresh.control.world()
    assert w1["tcp_pose"][2] == pytest.approx(w0["tcp_pose"][2] - 0.05, abs=1e-6)
    assert fresh.control.events(since=w0["now_s"], types=["move_start"])
    assert w1["runtime_state"] == "PLAYING"
    assert not fresh.control.events(since=w0["now_s"], types=["script_error"])


def _with(v, i, x):
    v = list(v)
    v[i] = x
    return v


# (id, command, doubles from the world at rest, int1, what the script error names)
CASES = [
    ("moveL pose nan", 3, lambda w: [*_with(_below(w), 2, NAN), 0.25, 1.2], 0, "moveL: argument 2"),
    ("moveL speed inf", 3, lambda w: [*_below(w), INF, 1.2], 0, "moveL: argument 6"),
    ("moveL acceleration nan", 3, lambda w: [*_below(w), 0.25, NAN], 0, "moveL: argument 7"),
    ("moveL async speed nan", 3, lambda w: [*_below(w), NAN, 1.2], 1, "moveL: argument 6"),
    ("moveJ q inf", 1, lambda w: [*_with(w["q"], 0, INF), 1.05, 1.4], 0, "moveJ: argument 0"),
    ("moveJ_IK acceleration -inf", 2, lambda w: [*_below(w), 1.05, -INF], 0, "moveJ_IK: argument 7"),
    ("servoJ q nan", 11, lambda w: [*_with(w["q"], 5, NAN), 0.5, 0.5, 0.008, 0.1, 300.0], 0, "servoJ: argument 5"),
    ("servoL pose inf", 24, lambda w: [*_with(_below(w), 0, INF), 0.5, 0.5, 0.008, 0.1, 300.0], 0,
     "servoL: argument 0"),
    ("speedL nan", 10, lambda w: [0.0, 0.0, NAN, 0.0, 0.0, 0.0, 0.5, 0.0], 0, "speedL: argument 2"),
    ("speedJ acceleration inf", 9, lambda w: [0.1, 0, 0, 0, 0, 0, INF, 0.0], 0, "speedJ: argument 6"),
    ("setTcp nan", 29, lambda w: [0.0, 0.0, NAN, 0.0, 0.0, 0.0], 0, "setTcp: argument 2"),
    # NaN > 0 is false: before this check a NaN rate silently switched the watchdog off
    ("setWatchdog nan", 35, lambda w: [NAN], 0, "setWatchdog: argument 0"),
]


@pytest.mark.parametrize(("cmd", "doubles", "int1", "names"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_a_non_finite_argument_halts_the_program_and_nothing_moves(fresh, raw, cmd, doubles, int1, names):
    w0 = fresh.control.world()
    t0 = w0["now_s"]
    raw.command(cmd, doubles(w0), int1)
    wait_for(lambda: _stopped(fresh, t0), 5, what="the program to halt")
    errors = fresh.control.events(since=t0, types=["script_error"])
    assert len(errors) == 1, errors
    assert errors[0]["reason"].startswith(names) and "is not finite" in errors[0]["reason"], errors[0]
    assert fresh.control.events(since=t0, types=["move_start", "move_end", "set_tcp", "watchdog_set"]) == []
    w1 = fresh.control.world()
    assert w1["runtime_state"] == "STOPPED"
    assert w1["tcp_pose"] == w0["tcp_pose"] and w1["q"] == w0["q"]  # not a hair
    assert w1["tcp_offset_pose"] == w0["tcp_offset_pose"]
    assert not w1["moving"]


def test_a_non_finite_path_waypoint_halts_the_program_and_nothing_moves(fresh):
    w0 = fresh.control.world()
    wp = _below(w0)
    bad = _with(wp, 1, NAN)
    body = ("  def run_path():\n  # inject move path\n"
            f"  movel(p[{', '.join(map(repr, wp))}], a=1.2, v=0.25, r=0)\n"
            f"  movel(p[{', '.join(map(repr, bad))}], a=1.2, v=0.25, r=0)\n"
            "  end\n")
    _upload(fresh, body)
    c = RawControl(fresh.host)
    try:
        t0 = fresh.control.world()["now_s"]
        c.command(45, int1=0)
        wait_for(lambda: _stopped(fresh, t0), 5, what="the program to halt")
    finally:
        c.close()
    (err,) = fresh.control.events(since=t0, types=["script_error"])
    assert err["reason"].startswith("movePath: waypoint 1") and "is not finite" in err["reason"], err
    assert fresh.control.events(since=t0, types=["move_start"]) == []
    assert fresh.control.world()["tcp_pose"] == w0["tcp_pose"]


def test_a_non_finite_path_speed_is_not_replaced_by_the_default(fresh):
    w0 = fresh.control.world()
    body = f"  # inject move path\n  movel(p[{', '.join(map(repr, _below(w0)))}], a=1.2, v=inf, r=0)\n"
    _upload(fresh, body)
    c = RawControl(fresh.host)
    try:
        t0 = fresh.control.world()["now_s"]
        c.command(45)
        wait_for(lambda: _stopped(fresh, t0), 5, what="the program to halt")
    finally:
        c.close()
    (err,) = fresh.control.events(since=t0, types=["script_error"])
    assert "waypoint 0" in err["reason"] and "inf" in err["reason"], err
    assert fresh.control.events(since=t0, types=["move_start"]) == []


# ----------------------------------------------------------------------------- the driver


def test_driver_refuses_a_nan_target_and_the_controller_never_sees_it(fresh):
    cfg = load_config(EXAMPLE_CONFIG)
    cfg = cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"host": HOST})})
    arm = UrDriverArm(cfg)
    try:
        assert arm.ensure_connected(), "driver did not connect to the mock"
        pose = list(arm.state().tcp_pose)
        t0 = fresh.control.world()["now_s"]
        target = _with(pose, 2, NAN)
        with pytest.raises(InvalidTarget, match=r"^move_linear: pose\[2\] = nan is not finite"):
            arm.move_linear(target, cfg.robot.speed_mps, cfg.robot.accel_mps2)
        with pytest.raises(InvalidTarget, match=r"^check_targets: poses\[0\]\[2\] = nan"):
            arm.check_targets([target])
        assert arm.connected  # a refused target is not a lost link: the child is left alone
        w = fresh.control.world()
        assert w["runtime_state"] == "PLAYING" and w["tcp_pose"] == pytest.approx(pose, abs=1e-9)
        assert fresh.control.events(since=t0, types=["move_start", "script_error"]) == []
        # the same driver still moves on a finite target
        arm.move_linear(_with(pose, 2, pose[2] - 0.01), cfg.robot.speed_mps, cfg.robot.accel_mps2)
        wait_for(lambda: fresh.control.events(since=t0, types=["move_start"]), 5, what="the finite move")
    finally:
        arm.close()
