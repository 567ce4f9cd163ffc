"""Fault injection and safety in the mock, seen through the real ur_rtde 1.6.5 clients."""

from __future__ import annotations

import importlib.metadata
import re
import subprocess
import sys
import textwrap
import time
import tomllib

import numpy as np
import pytest

from robot.mock_ur.launcher import MockUR
from tests.conftest import REPO, pickcell_cmd, wait_for

pytestmark = pytest.mark.integration

HOST = "127.0.0.33"







def _down(recv, dz_m=0.05):
    p = list(recv.getActualTCPPose())
    p[2] -= dz_m
    return p


def test_receive_link_drop_then_reconnect_restores_the_stream(fresh, recv, ctl):
    assert recv.isConnected()
    fresh.control.inject("drop_rtde", which="receive")
    wait_for(lambda: not recv.isConnected(), 3, what="the receive interface to report disconnected")
    assert ctl.isConnected() and ctl.isProgramRunning()  # only the receive link was dropped
    assert recv.reconnect()
    assert recv.isConnected()
    t0 = recv.getTimestamp()
    wait_for(lambda: recv.getTimestamp() > t0 + 0.05, 2, what="the stream after reconnect")
    assert ctl.moveL(_down(recv, 0.01), 0.25, 1.2)
    wait_for(lambda: abs(recv.getActualTCPPose()[2] - fresh.control.world()["tcp_pose"][2]) < 1e-9, 1,
             what="the reconnected stream to follow the arm")


def test_drop_by_connection_index(fresh, recv):
    import rtde_receive

    other = rtde_receive.RTDEReceiveInterface(HOST)
    try:
        conns = sorted(c["index"] for c in fresh.control.connections() if c["kind"] == "receive")
        assert len(conns) == 2
        fresh.control.inject("drop_rtde", which=conns[-1])  # the newest: `other`
        wait_for(lambda: not other.isConnected(), 3, what="the dropped client")
        assert recv.isConnected()
    finally:
        other.disconnect()


def _pinned_ur_rtde() -> str:
    """The ur-rtde version pyproject.toml pins (`ur-rtde==X`)."""
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    for dep in deps:
        m = re.fullmatch(r"\s*ur[-_]rtde\s*==\s*([^\s;,]+)\s*", dep)
        if m is not None:
            return m.group(1)
    pytest.fail(f"pyproject.toml no longer pins ur-rtde to one version (dependencies: {deps}); this canary "
                "records the crash of one pinned version: pin it again, or rewrite the canary", pytrace=False)


CANARY_TRIES = 3


def _drop_control_link_of_a_client(fresh, child: str) -> tuple[bool, int, str, float]:
    """Start the throwaway control client, drop its RTDE link; (hung, exit code, output, t0)."""
    p = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, cwd=REPO)
    hung = False
    try:
        first = p.stdout.readline().strip()
        assert first == "ready True", f"the control client did not start against the mock: {first!r}"
        t0 = fresh.control.world()["now_s"]
        fresh.control.inject("drop_rtde", which="control")
        try:
            out, _ = p.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            hung = True
            p.kill()
            out, _ = p.communicate()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return hung, p.returncode, out, t0


def test_canary_pinned_ur_rtde_crashes_when_its_control_link_drops(fresh):
    """Canary for the pinned ur_rtde: a drop of RTDEControlInterface's RTDE link, in a throwaway child.

    Observed with ur_rtde 1.6.5 against this mock (4 of 4 runs): the client prints "Could not
    receive data from robot... End of file", then loops "Reconnecting... / Successfully
    reconnected!" — each round reconnects dashboard, 30003 and 30004, kills the running
    script (stopScript) and re-uploads it, then drops its own new link ~10 ms later — and within
    about 0.5 s the process dies with SIGSEGV (exit -11). `isConnected()` stays True and
    `isProgramRunning()` turns False while it loops. The mock keeps serving everyone else.
    The robot agent therefore runs its control client in a process it can restart (robot/driver.py).

    This records a defect of the library, not of pickcell: if the client stops dying, or another
    version is installed, the test says so and what to revisit, rather than failing as if pickcell broke.
    """
    pinned = _pinned_ur_rtde()
    installed = importlib.metadata.version("ur-rtde")
    if installed != pinned:
        pytest.fail(f"ur_rtde {installed} is installed but pyproject.toml pins {pinned}: this canary records "
                    f"the crash of ur_rtde {pinned}; install the pinned version (pip install -e .), or, if the "
                    "pin is moving, re-run this canary against the new version and update it and the docs",
                    pytrace=False)
    child = textwrap.dedent(f"""
        import time, rtde_control
        c = rtde_control.RTDEControlInterface("{HOST}")
        print("ready", c.isProgramRunning(), flush=True)
        t_end = time.monotonic() + 6.0
        while time.monotonic() < t_end:
            print("state", c.isConnected(), c.isProgramRunning(), flush=True)
            time.sleep(0.1)
        print("survived", c.isConnected(), c.isProgramRunning(), flush=True)
        c.disconnect()
    """)
    # The crash is a race inside the library: on a loaded machine a client may ride out its 20 s.
    # Up to TRIES clients, each against its own dropped link; one death by a signal is the finding.
    for _trial in range(CANARY_TRIES):
        hung, code, out, t0 = _drop_control_link_of_a_client(fresh, child)
        if not hung and code < 0:
            break
    else:
        # SIGSEGV in every crash seen; any death by a signal is the finding that matters (the agent
        # must contain the driver in a process of its own), so the exact signal is not asserted.
        how = "hung for 20 s (killed)" if hung else f"exited with code {code}, not by a signal"
        pytest.fail(f"ur_rtde {installed} no longer crashes when its control link drops (in {CANARY_TRIES} tries; "
                    f"the last client {how}): the supervised driver process (robot/driver.py) may no longer be "
                    "needed; update this canary and the docs (docs/robot-agent.md and docs/mock-controller.md, "
                    "docs/notes/rtde-protocol.md, deployment constraints and signalling faults). Client output:\n"
                    f"{out[-2000:]}", pytrace=False)
    # It died by a signal: in its reconnect loop within the window (most runs), or, on a loaded
    # machine, after riding out the window, at disconnect() (seen in CI: "survived True False", then
    # SIGSEGV). Either is the defect the supervised driver process contains.
    # how it died, as recorded above: in the reconnect loop, after re-uploading the script
    uploads = [e for e in fresh.control.events(since=t0, types=["program"]) if e["state"] == "playing"]
    assert "Reconnecting" in out, out[-2000:]
    assert len(uploads) >= 1, "the client's reconnect loop re-uploads the script"
    # the mock is unharmed
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(HOST)
    try:
        assert r.isConnected()
    finally:
        r.disconnect()


def test_protective_stop_fails_moveL_then_unlock_and_move_again(fresh, recv, ctl, dash):
    fresh.control.inject("pstop_at")
    wait_for(recv.isProtectiveStopped, 2, what="protective stop in the receive stream")
    assert recv.getSafetyMode() == 3  # PROTECTIVE_STOP
    assert recv.getSafetyStatusBits() & (1 << 2)
    assert dash.safetystatus() == "Safetystatus: PROTECTIVE_STOP"
    t0 = time.monotonic()
    assert not ctl.moveL(_down(recv), 0.25, 1.2)
    assert time.monotonic() - t0 < 1.0
    dash.unlockProtectiveStop()  # raises unless the reply is "Protective stop releasing"
    wait_for(lambda: recv.getSafetyMode() == 1, 2, what="safety mode NORMAL")
    assert not recv.isProtectiveStopped()
    # the protective stop ended the program ([mock] pstop_stops_program): reupload, then it moves
    if not ctl.isProgramRunning():
        assert ctl.reuploadScript()
        wait_for(ctl.isProgramRunning, 5, what="program running again")
    target = _down(recv)
    assert ctl.moveL(target, 0.25, 1.2)
    wait_for(lambda: abs(recv.getActualTCPPose()[2] - target[2]) < 1e-4, 1, what="moved after unlock")


def test_protective_stop_during_the_next_move(fresh, recv, ctl):
    start = recv.getActualTCPPose()
    target = _down(recv, 0.10)
    fresh.control.inject("pstop_next_move", fraction=0.5)
    assert not ctl.moveL(target, 0.25, 1.2)
    wait_for(recv.isProtectiveStopped, 1, what="pstop in the stream")
    z = fresh.control.world()["tcp_pose"][2]
    assert target[2] + 0.01 < z < start[2] - 0.01  # stopped part-way
    ev = fresh.control.events(types=["move_end", "protective_stop"])
    assert ev[-2]["type"] == "move_end" and ev[-2]["result"] == "protective_stop"
    assert ev[-1]["reason"] == "injected fault pstop_next_move"


def test_leaving_the_safety_box_is_a_protective_stop(fresh, recv, ctl):
    p = list(recv.getActualTCPPose())
    p[2] = -0.3  # [mock] safety_min_m z = -0.10
    assert not ctl.moveL(p, 0.5, 2.0)
    wait_for(recv.isProtectiveStopped, 1, what="pstop")
    ev = fresh.control.events(types=["protective_stop"])[-1]
    assert ev["reason"].startswith("safety box")
    assert fresh.control.world()["tcp_pose"][2] >= -0.10 - 1e-3


def test_joint_limit_is_a_protective_stop(fresh, recv, ctl):
    q = list(recv.getActualQ())
    fresh.control.set_joints([*q[:2], 3.1, *q[3:]])  # elbow near its limit (pi)
    q[2] = 3.3  # the client does not check joint limits: the mock stops the arm at the limit
    assert not ctl.moveJ(q, 1.0, 2.0)
    wait_for(recv.isProtectiveStopped, 1, what="pstop")
    assert fresh.control.events(types=["protective_stop"])[-1]["reason"].startswith("joint limit")
    assert recv.getActualQ()[2] <= np.pi


def test_emergency_stop_and_recovery(fresh, recv, ctl, dash):
    fresh.control.inject("estop")
    wait_for(recv.isEmergencyStopped, 2, what="e-stop bit 7")
    assert recv.getSafetyMode() == 7
    assert recv.getRobotMode() == 3  # POWER_OFF
    assert not ctl.moveL(_down(recv), 0.25, 1.2)
    assert dash.robotmode() == "Robotmode: POWER_OFF"
    fresh.control.release_estop()
    dash.powerOn()
    dash.brakeRelease()
    wait_for(lambda: recv.getRobotMode() == 7 and not recv.isEmergencyStopped(), 2, what="running again")
    assert ctl.reuploadScript()
    wait_for(ctl.isProgramRunning, 5, what="program running")
    assert ctl.moveL(_down(recv, 0.01), 0.25, 1.2)


def test_slow_moves_take_longer(fresh, recv, ctl):
    t0 = time.monotonic()
    assert ctl.moveL(_down(recv, 0.03), 0.25, 1.2)
    normal = time.monotonic() - t0
    fresh.control.inject("slow_moves", factor=3)
    t0 = time.monotonic()
    assert ctl.moveL(_down(recv, 0.03), 0.25, 1.2)
    slow = time.monotonic() - t0
    assert slow > 2.5 * normal, (normal, slow)
    assert recv.getSpeedScaling() == pytest.approx(1 / 3)
    fresh.control.clear_faults()
    wait_for(lambda: recv.getSpeedScaling() == 1.0, 1, what="speed scaling back to 1")


def test_stall_of_the_receive_stream(fresh, recv, ctl):
    fresh.control.inject("stall", which="receive", duration_s=3.0)
    wait_for(lambda: not recv.isConnected(), 5, what="the receive interface to time out (2.5 s)")
    assert ctl.isProgramRunning()  # the control link was not stalled
    wait_for(lambda: fresh.control.world()["now_s"] > 0 and recv.reconnect(), 5, interval_s=0.5,
             what="reconnect after the stall")
    assert recv.isConnected()


def test_program_stop_fault(fresh, recv, ctl):
    fresh.control.inject("program_stop")
    wait_for(lambda: not ctl.isProgramRunning(), 2, what="program stopped")
    assert not ctl.moveL(_down(recv), 0.25, 1.2)


def test_timed_fault_fires_later(fresh, recv):
    fresh.control.inject("pstop_at", in_s=0.3)
    t0 = time.monotonic()
    assert not recv.isProtectiveStopped()
    wait_for(recv.isProtectiveStopped, 2, what="timed pstop")
    assert time.monotonic() - t0 > 0.25


def test_unlock_too_early_is_refused_when_configured(tmp_path):
    cfg = tmp_path / "cell.toml"
    cfg.write_text("[mock]\npstop_unlock_delay_s = 5.0\n")
    import dashboard_client

    with MockUR("127.0.0.34", config_path=cfg) as m:
        m.control.inject("pstop_at")
        d = dashboard_client.DashboardClient("127.0.0.34")
        d.connect()
        try:
            with pytest.raises(RuntimeError, match="Cannot unlock protective stop until 5s"):
                d.unlockProtectiveStop()
        finally:
            d.disconnect()


def test_faults_flag_at_startup():
    import rtde_control
    import rtde_receive

    with MockUR("127.0.0.34", faults="pstop_next_move:fraction=0.2;slow_moves:factor=1.5") as m:
        assert set(m.control.world()["faults"]) == {"pstop_next_move"}
        assert m.control.world()["slow_factor"] == 1.5
        r = rtde_receive.RTDEReceiveInterface("127.0.0.34")
        c = rtde_control.RTDEControlInterface("127.0.0.34")
        try:
            assert not c.moveL(_down(r), 0.25, 1.2)
            wait_for(r.isProtectiveStopped, 1, what="pstop from the --faults flag")
        finally:
            c.disconnect()
            r.disconnect()


def test_bad_faults_flag_is_one_line_exit_2():
    p = subprocess.run([*pickcell_cmd(), "mock-ur", "--host", "127.0.0.34", "--faults", "no_such_fault"],
                       cwd=REPO, capture_output=True, text=True, timeout=30)
    assert p.returncode == 2
    assert "unknown fault 'no_such_fault'" in p.stderr
    assert "Traceback" not in p.stderr
    p = subprocess.run([*pickcell_cmd(), "mock-ur", "--host", "10.0.0.1"], cwd=REPO, capture_output=True,
                       text=True, timeout=30)
    assert p.returncode == 2 and "loopback" in p.stderr and "Traceback" not in p.stderr


def test_second_mock_on_the_same_address_fails_clearly(mock):
    from schemas.errors import ArmError

    with pytest.raises(ArmError, match="another mock-ur"):
        MockUR(HOST).start()
