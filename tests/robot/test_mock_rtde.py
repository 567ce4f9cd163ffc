"""The real ur_rtde 1.6.5 clients against `pickcell mock-ur` (a child process) on loopback."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from robot import kinematics as K
from robot.mock_ur.rawclient import RawRtdeClient
from schemas import frames as F
from schemas.config import RobotConfig
from tests.conftest import wait_for

pytestmark = pytest.mark.integration

HOST = "127.0.0.31"






def _pos_err_m(a, b):
    return float(np.linalg.norm(np.asarray(a[:3]) - np.asarray(b[:3])))


def test_receive_reads_pose_joints_modes_and_io(fresh, recv):
    assert recv.isConnected()
    q = recv.getActualQ()
    np.testing.assert_allclose(q, fresh.control.world()["q"], atol=1e-12)
    np.testing.assert_allclose(q, [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], atol=1e-9)
    pose = recv.getActualTCPPose()
    T = K.fk(q)  # no TCP offset yet: the TCP is the flange
    assert _pos_err_m(pose, T[:3, 3]) < 1e-9
    assert F.rotation_angle_rad(F.rotvec_to_R(pose[3:]), T[:3, :3]) < 1e-8
    assert recv.getRobotMode() == 7  # RUNNING
    assert recv.getSafetyMode() == 1  # NORMAL
    assert recv.getRuntimeState() == 1  # no program yet: STOPPED
    assert not recv.isProtectiveStopped() and not recv.isEmergencyStopped()
    # inputs driven by the world: the mill's door is closed at start ([mill] door_closed_input_bit = 1)
    assert recv.getDigitalInState(1) and not recv.getDigitalInState(0)
    fresh.control.set_input(5, True)
    wait_for(lambda: recv.getDigitalInState(5), 2, what="forced input 5 in the stream")
    fresh.control.set_analog_input(0, 3.25)
    wait_for(lambda: recv.getStandardAnalogInput0() == 3.25, 2, what="analog input 0")
    t0 = recv.getTimestamp()
    wait_for(lambda: recv.getTimestamp() > t0 + 0.05, 2, what="the stream to advance")


def test_stream_runs_at_the_requested_frequency(fresh):
    c = RawRtdeClient(HOST)
    try:
        c.handshake(frequency_hz=125.0)
        stamps = [c.next_package()[0] for _ in range(60)]
    finally:
        c.close()
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert 100 < rate < 150, rate


def test_unknown_output_variable_is_not_found(fresh):
    import rtde_receive

    with pytest.raises(RuntimeError, match="not found"):
        rtde_receive.RTDEReceiveInterface(HOST, -1.0, ["timestamp", "no_such_variable"])
    # the mock keeps serving others
    c = RawRtdeClient(HOST)
    try:
        types = c.handshake(["timestamp", "actual_q", "bogus_name"], start=False)
        assert types.split(",") == ["DOUBLE", "VECTOR6D", "NOT_FOUND"]
    finally:
        c.close()
    c = RawRtdeClient(HOST)
    try:
        c.handshake(["timestamp", "actual_q"])
        assert len(c.decode(c.next_package()[1])["actual_q"]) == 6
    finally:
        c.close()


def test_control_connects_and_moveL_5cm_lands_within_0_1_mm(fresh, recv, ctl):
    assert ctl.isProgramRunning()
    assert recv.getRuntimeState() == 2
    start = recv.getActualTCPPose()
    target = list(start)
    target[0] += 0.03
    target[2] -= 0.04  # 5 cm away
    t0 = time.monotonic()
    assert ctl.moveL(target, 0.25, 1.2)
    took_s = time.monotonic() - t0
    # trapezoid: 0.05/0.25 + 0.25/1.2 = 0.408 s; a real move takes real time
    assert 0.39 < took_s < 1.5, took_s
    wait_for(lambda: _pos_err_m(recv.getActualTCPPose(), target) < 1e-4, 1, what="received pose at target")
    pose = recv.getActualTCPPose()
    assert F.rotation_angle_rad(F.rotvec_to_R(pose[3:]), F.rotvec_to_R(target[3:])) < 1e-6
    ev = fresh.control.events(types=["move_start", "move_end"])
    assert [e["type"] for e in ev][-2:] == ["move_start", "move_end"] and ev[-1]["result"] == "arrived"


def test_moveL_is_straight_in_cartesian_space(fresh, recv, ctl):
    start = np.asarray(recv.getActualTCPPose())
    target = start.copy()
    target[1] += 0.10
    assert ctl.moveL(list(target), 0.5, 2.0, True)  # async: sample the path while it runs
    samples = []
    while ctl.getAsyncOperationProgress() >= 0:
        samples.append(recv.getActualTCPPose())
        time.sleep(0.01)
    assert len(samples) > 5
    d = (target - start)[:3] / np.linalg.norm((target - start)[:3])
    for p in samples:
        off = np.asarray(p[:3]) - start[:3]
        assert np.linalg.norm(off - d * (off @ d)) < 1e-4  # stays on the line


def test_moveJ_lands_within_0_001_rad(fresh, recv, ctl):
    q = recv.getActualQ()
    target = [q[0] + 0.4, q[1] - 0.1, q[2] + 0.2, q[3], q[4] + 0.3, q[5] - 0.5]
    t0 = time.monotonic()
    assert ctl.moveJ(target, 1.05, 1.4)
    took_s = time.monotonic() - t0
    assert took_s > 0.5 / 1.05, took_s  # the largest joint move (0.5 rad) sets the time
    wait_for(lambda: max(abs(a - b) for a, b in zip(recv.getActualQ(), target, strict=True)) < 1e-3, 1,
             what="joints at target")
    # at rest (the receive stream may lag the control stream by one 2 ms package, still decelerating)
    wait_for(lambda: max(abs(v) for v in recv.getActualQd()) < 1e-9, 1, what="joint speeds 0")


def test_async_moveL_reports_progress_and_stopL_stops_it(fresh, recv, ctl):
    start = recv.getActualTCPPose()
    target = list(start)
    target[2] -= 0.20
    assert ctl.moveL(target, 0.1, 0.5, True)
    assert ctl.getAsyncOperationProgress() >= 0  # running: the waypoint index
    assert ctl.getAsyncOperationProgressEx().isAsyncOperationRunning()
    wait_for(lambda: abs(recv.getActualTCPPose()[2] - start[2]) > 0.02, 3, what="the arm to move")
    ctl.stopL(2.0)
    assert ctl.getAsyncOperationProgress() < 0  # finished
    assert not ctl.getAsyncOperationProgressEx().isAsyncOperationRunning()
    wait_for(lambda: max(abs(v) for v in recv.getActualQd()) < 1e-9, 1, what="joint speeds 0")
    stopped_z = recv.getActualTCPPose()[2]
    assert abs(stopped_z - target[2]) > 0.05
    time.sleep(0.2)  # the arm must stay where it stopped (a real wait: nothing to poll for)
    assert abs(recv.getActualTCPPose()[2] - stopped_z) < 1e-9
    ev = fresh.control.events(types=["move_end"])
    assert [e["result"] for e in ev][-2:] == ["stopping", "stopped"]


def test_stopJ_decelerates_an_async_moveJ(fresh, recv, ctl):
    q = recv.getActualQ()
    assert ctl.moveJ([q[0] + 1.5, *q[1:]], 0.5, 1.0, True)
    wait_for(lambda: abs(recv.getActualQd()[0]) > 0.3, 3, what="joint 0 to reach speed")
    ctl.stopJ(2.0)
    wait_for(lambda: max(abs(v) for v in recv.getActualQd()) < 1e-9, 1, what="joint speeds 0")
    assert abs(recv.getActualQ()[0] - q[0]) < 1.4


def test_io_interface_sets_outputs_the_receive_interface_reads(fresh, recv):
    import rtde_io

    io = rtde_io.RTDEIOInterface(HOST)
    try:
        assert io.setStandardDigitalOut(3, True)
        assert io.setConfigurableDigitalOut(2, True)
        assert io.setToolDigitalOut(1, True)
        wait_for(lambda: recv.getDigitalOutState(3) and recv.getDigitalOutState(10) and recv.getDigitalOutState(17),
                 2, what="outputs 3, 10, 17")
        bits = recv.getActualDigitalOutputBits()
        assert bits == (1 << 3) | (1 << 10) | (1 << 17)
        assert io.setStandardDigitalOut(3, False)
        wait_for(lambda: not recv.getDigitalOutState(3), 2, what="output 3 off")
        assert io.setAnalogOutputVoltage(1, 0.4)
        wait_for(lambda: abs(recv.getStandardAnalogOutput1() - 0.4) < 1e-12, 2, what="analog out 1")
        assert io.setSpeedSlider(0.5)
        wait_for(lambda: recv.getTargetSpeedFraction() == 0.5, 2, what="speed slider")
    finally:
        io.disconnect()
    assert fresh.control.world()["digital_out_bits"] == (1 << 10) | (1 << 17)


def test_two_io_interfaces_conflict_in_use(fresh):
    import rtde_io

    io = rtde_io.RTDEIOInterface(HOST)
    try:
        with pytest.raises(RuntimeError, match="already in use"):
            rtde_io.RTDEIOInterface(HOST)
    finally:
        io.disconnect()


def test_dashboard_answers(fresh, ctl):
    import dashboard_client

    d = dashboard_client.DashboardClient(HOST)
    d.connect()
    try:
        assert d.isConnected()
        assert d.robotmode() == "Robotmode: RUNNING"
        assert d.programState().startswith("PLAYING")
        assert d.running()
        assert d.safetystatus() == "Safetystatus: NORMAL"
        assert "5.11.1" in d.polyscopeVersion()
        assert d.getSerialNumber().isdigit()
        assert d.isInRemoteControl()
        d.stop()
        assert d.programState().startswith("STOPPED")
        wait_for(lambda: not ctl.isProgramRunning(), 2, what="the control client to see STOPPED")
        d.powerOff()
        assert d.robotmode() == "Robotmode: POWER_OFF"
        d.powerOn()
        assert d.robotmode() == "Robotmode: IDLE"
        d.brakeRelease()
        assert d.robotmode() == "Robotmode: RUNNING"
        d.loadURP("/programs/tend.urp")
        assert d.getLoadedProgram() == "Loaded program: /programs/tend.urp"
    finally:
        d.disconnect()


def test_tcp_offset_and_payload_apply(fresh, recv, ctl):
    flange = recv.getActualTCPPose()
    assert ctl.setTcp([0.0, 0.0, 0.15, 0.0, 0.0, 0.0])
    wait_for(lambda: _pos_err_m(recv.getActualTCPPose(), flange) > 0.14, 2, what="TCP offset in the stream")
    pose = recv.getActualTCPPose()
    # the tool points down at home: the TCP is 0.15 m below the flange
    # (1e-6: the home joints are rounded to 1.5708, so the tool is tilted by 4e-6 rad)
    np.testing.assert_allclose(pose[:3], [flange[0], flange[1], flange[2] - 0.15], atol=1e-6)
    assert ctl.getTCPOffset() == pytest.approx([0.0, 0.0, 0.15, 0.0, 0.0, 0.0])
    assert ctl.setPayload(1.5, [0.0, 0.0, 0.05])
    wait_for(lambda: recv.getPayload() == 1.5, 2, what="payload")
    assert recv.getPayloadCog() == pytest.approx([0.0, 0.0, 0.05])
    # moveL targets are TCP poses
    target = list(pose)
    target[2] -= 0.03
    assert ctl.moveL(target, 0.25, 1.2)
    wait_for(lambda: _pos_err_m(recv.getActualTCPPose(), target) < 1e-4, 1, what="TCP at target")
    assert fresh.control.world()["tcp_pose"][2] == pytest.approx(target[2], abs=1e-6)


def test_kinematics_queries_and_safety_limit_queries(fresh, recv, ctl):
    q = recv.getActualQ()
    pose = ctl.getForwardKinematics()
    assert _pos_err_m(pose, recv.getActualTCPPose()) < 1e-9
    q2 = [q[0] + 0.2, q[1] + 0.1, q[2] - 0.1, q[3], q[4], q[5] + 0.3]
    p2 = ctl.getForwardKinematics(q2, [0.0] * 6)
    assert _pos_err_m(p2, K.fk(q2)[:3, 3]) < 1e-9
    sol = ctl.getInverseKinematics(p2, q2)
    # 1e-4: p2's rotation vector comes through schemas.frames.R_to_rotvec, ~1e-5 rad off near pi
    np.testing.assert_allclose(sol, q2, atol=1e-4)
    assert ctl.getInverseKinematicsHasSolution(p2, q2)
    assert not ctl.getInverseKinematicsHasSolution([1.5, 0.0, 0.3, 0.0, 3.14, 0.0], q)
    assert ctl.isPoseWithinSafetyLimits(p2)
    assert not ctl.isPoseWithinSafetyLimits([0.3, 0.3, -0.3, 0.0, 3.14, 0.0])  # below the safety box floor
    assert ctl.isJointsWithinSafetyLimits(q2)
    assert not ctl.isJointsWithinSafetyLimits([0.0, -1.57, 3.3, 0.0, 0.0, 0.0])  # elbow past pi
    assert ctl.isSteady()


def test_moveJ_IK_and_moveL_FK(fresh, recv, ctl):
    q = recv.getActualQ()
    q2 = [q[0] - 0.3, q[1], q[2] + 0.2, q[3], q[4], q[5]]
    target_pose = F.T_to_pose(K.fk(q2))
    assert ctl.moveJ_IK(target_pose, 1.0, 1.4)
    np.testing.assert_allclose(recv.getActualQ(), q2, atol=1e-3)
    assert ctl.moveL_FK(q, 0.25, 1.2), fresh.control.events()[-6:]
    wait_for(lambda: _pos_err_m(recv.getActualTCPPose(), K.fk(q)[:3, 3]) < 1e-4, 1, what="back at start")


def test_speedJ_moves_and_speedStop_stops(fresh, recv, ctl):
    q0 = recv.getActualQ()
    assert ctl.speedJ([0.2, 0, 0, 0, 0, 0], 1.0, 0.002)
    wait_for(lambda: recv.getActualQ()[0] > q0[0] + 0.02, 3, what="speedJ motion")
    ctl.speedStop(2.0)  # decelerates at 2 rad/s^2: about 0.1 s to a stand-still
    last = [recv.getActualQ()[0]]

    def standing() -> bool:  # two readings 20 ms apart (10 control cycles) agree
        time.sleep(0.02)
        q, last[0] = last[0], recv.getActualQ()[0]
        return q == last[0]

    wait_for(standing, 2, what="a stand-still after speedStop")
    q1 = recv.getActualQ()
    time.sleep(0.1)  # must not drift after the stop (a real wait: nothing to poll for)
    assert recv.getActualQ()[0] == pytest.approx(q1[0], abs=1e-9)


def test_servoJ_tracks_its_target(fresh, recv, ctl):
    q = recv.getActualQ()
    target = [q[0] + 0.05, *q[1:]]
    for _ in range(50):
        ctl.servoJ(target, 0.5, 0.5, 0.008, 0.1, 300)
        time.sleep(0.004)
    wait_for(lambda: abs(recv.getActualQ()[0] - target[0]) < 1e-6, 2, what="servoJ target")
    ctl.servoStop(2.0)


def test_stop_script_ends_the_program(fresh, recv, ctl):
    assert ctl.isProgramRunning()
    ctl.stopScript()
    # both clients read the controller's state from their RTDE streams, which arrive on their own
    # schedule: wait for the stopped state to reach them
    wait_for(lambda: not ctl.isProgramRunning(), 2, what="the program stopped (control client)")
    wait_for(lambda: recv.getRuntimeState() == 1, 2, what="runtime state 1, stopped (receive client)")
    assert not ctl.moveL(recv.getActualTCPPose(), 0.25, 1.2)
    assert ctl.reuploadScript()
    wait_for(ctl.isProgramRunning, 5, what="the re-uploaded program to run")
    assert ctl.moveL(recv.getActualTCPPose(), 0.25, 1.2)


def test_watchdog_stops_the_program_when_not_kicked(fresh, ctl):
    """The cell's margins: the agent's default minimum rate (4 Hz = 250 ms), kicked at 3x that
    rate as the agent and WatchdogKicker do, so one scheduling stall of a loaded machine (up to
    ~170 ms) is tolerated. The kick pacing is the behaviour under test, not a wait."""
    min_hz = RobotConfig.model_fields["watchdog_min_hz"].default
    period_s = 1.0 / min_hz
    assert ctl.setWatchdog(min_hz)
    t0 = fresh.control.world()["now_s"]
    t_end = time.monotonic() + 4 * period_s
    while True:
        t_kick = time.monotonic()
        assert ctl.kickWatchdog()
        if t_kick > t_end:
            break
        time.sleep(period_s / 3.0)
    # kicked for four periods: it never fired
    assert ctl.isProgramRunning()
    assert fresh.control.events(since=t0, types=["watchdog"]) == []
    # no more kicks: it fires, and not before a full period after the last kick
    wait_for(lambda: not ctl.isProgramRunning(), 4 * period_s + 2.0, what="the watchdog to stop the program")
    ev = fresh.control.events(since=t0, types=["watchdog"])
    assert len(ev) == 1, ev
    assert ev[0]["missed_s"] > period_s
    assert ev[0]["t_s"] - t_kick > period_s  # same clock: the mock's time.monotonic()
    stopped = [e for e in fresh.control.events(since=t0, types=["program"]) if e["state"] == "stopped"]
    assert stopped and stopped[-1]["reason"] == "watchdog expired"


def test_path_move(fresh, recv, ctl):
    import rtde_control

    p0 = recv.getActualTCPPose()
    wp1 = list(p0)
    wp1[2] -= 0.05
    wp2 = list(wp1)
    wp2[1] += 0.05
    path = rtde_control.Path()
    for wp in (wp1, wp2):
        path.addEntry(rtde_control.PathEntry(rtde_control.PathEntry.MoveL, rtde_control.PathEntry.PositionTcpPose,
                                             [*wp, 0.25, 1.2, 0.0]))
    assert ctl.movePath(path, False)
    wait_for(lambda: _pos_err_m(recv.getActualTCPPose(), wp2) < 1e-4, 2, what="end of the path")


def test_unknown_command_id_is_reported_not_hung_on(fresh, ctl):
    # drive the register protocol by hand: a command id the script does not know
    c = RawRtdeClient(HOST)
    try:
        ctl.disconnect()  # free the control recipes
        c.handshake(["output_int_register_0", "runtime_state"])
        rid, types = c.setup_inputs(["input_int_register_0"])
        assert rid == 1 and types == "INT32"
        c.send(ord("U"), bytes([1]) + (0).to_bytes(4, "big"))
        wait = time.monotonic() + 2

        def reg0():
            return c.decode(c.next_package()[1])["output_int_register_0"]

        while reg0() != 1 and time.monotonic() < wait:
            pass
        c.send(ord("U"), bytes([1]) + (123).to_bytes(4, "big"))
        deadline = time.monotonic() + 2
        while reg0() != 2:
            assert time.monotonic() < deadline, "unknown command never reported done"
        c.send(ord("U"), bytes([1]) + (0).to_bytes(4, "big"))
    finally:
        c.close()
    ev = fresh.control.events(types=["unknown_command"])
    assert ev and ev[-1]["cmd"] == 123


def test_three_receive_clients_at_once(fresh):
    import rtde_receive

    rs = [rtde_receive.RTDEReceiveInterface(HOST) for _ in range(3)]
    try:
        assert all(r.isConnected() for r in rs)
        kinds = [c["kind"] for c in fresh.control.connections()]
        assert kinds.count("receive") >= 3
        t = [r.getTimestamp() for r in rs]
        wait_for(lambda: all(r.getTimestamp() > t0 + 0.1 for r, t0 in zip(rs, t, strict=True)), 2,
                 what="all three streams to advance")
    finally:
        for r in rs:
            r.disconnect()


def test_move_time_follows_the_trapezoid(fresh, recv, ctl):
    from robot.mock_ur.motion import trapezoid_duration_s

    start = recv.getActualTCPPose()
    target = list(start)
    target[0] += 0.15
    t0 = time.monotonic()
    assert ctl.moveL(target, 0.1, 0.5)
    took = time.monotonic() - t0
    expect = trapezoid_duration_s(0.15, 0.1, 0.5)
    assert expect == pytest.approx(1.7)
    assert expect <= took < expect + 0.4, took
    assert math.isclose(recv.getActualTCPPose()[0], target[0], abs_tol=1e-4)


def test_primary_and_secondary_ports_accept_script_lines(fresh, recv):
    import socket

    with socket.create_connection((HOST, 30002), timeout=2) as s:
        s.sendall(b"set_standard_digital_out(2, True)\n")
    wait_for(lambda: recv.getDigitalOutState(2), 2, what="DO 2 set from a script line on 30002")
    with socket.create_connection((HOST, 30001), timeout=2) as s:
        s.sendall(b"def prog():\n  set_standard_digital_out(2, False)\nend\n")
    wait_for(lambda: not recv.getDigitalOutState(2), 2, what="DO 2 cleared by a program on 30001")
