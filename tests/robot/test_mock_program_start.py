"""A new control program does not run the command its predecessor was stopped with.

ur_rtde's movePath (and reuploadScript) send stopScript (command 255 in the command register),
wait for the program to stop, clear the register on the RTDE socket and upload the new program on
port 30003; then wait, with no timeout, for the program to be running. The clear and the program
come on two sockets, so the mock can start the program before the clear lands: if it ran the 255
still in the register, the program stopped within a cycle and ur_rtde waited for ever (seen once
in about 300 movePath calls under load). Written with a raw RTDE client, so the clear can be held
back for as long as the test likes.
"""

from __future__ import annotations

import pytest

from tests.conftest import wait_for
from tests.robot.test_mock_nonfinite import RawControl, _upload

pytestmark = pytest.mark.integration

HOST = "127.0.0.37"
STOP_SCRIPT, NO_CMD = 255, 0


def _programs(mock, t0: float) -> list[str]:
    return [e["state"] for e in mock.control.events(since=t0, types=["program"])]


def test_a_new_program_waits_for_a_command_written_after_it_started(fresh):
    _upload(fresh)
    raw = RawControl(fresh.host)
    try:
        t0 = fresh.control.world()["now_s"]
        raw.command(STOP_SCRIPT)
        wait_for(lambda: "stopped" in _programs(fresh, t0), 5, what="stopScript to stop the program")
        t1 = fresh.control.world()["now_s"]
        _upload(fresh)  # the register still holds 255: no clear was sent
        # 50 control cycles (0.1 s at 500 Hz) with the stale 255 in the register
        wait_for(lambda: fresh.control.world()["now_s"] > t1 + 0.1 + 0.05, 5, what="50 control cycles")
        assert _programs(fresh, t1) == ["playing"]
        assert fresh.control.world()["runtime_state"] == "PLAYING"
        # a command written after the start runs: the clear, then stopScript again
        raw.command(NO_CMD)
        t2 = fresh.control.world()["now_s"]
        raw.command(STOP_SCRIPT)
        wait_for(lambda: "stopped" in _programs(fresh, t2), 5, what="a fresh stopScript to stop it")
    finally:
        raw.close()
