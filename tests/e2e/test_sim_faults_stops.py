"""End-to-end fault tests of the simulated cell: every part real (router, mock UR via ur_rtde,
vision and robot agents as separate processes talking over Zenoh).

Each test drives `agent.cell.sim.Simulation` one delivery at a time and injects its fault mid-run.
The `time.sleep` calls below are the faults' durations (how long the router or the camera stays
away), never synchronisation: every wait for a result is `wait_for` on a condition.
"""

from __future__ import annotations

import socket
import time

import pytest

from schemas.cell import JobState
from tests.e2e.sim_faults_helpers import Delivery

pytestmark = pytest.mark.integration


def test_protective_stop_fails_that_job_and_the_next_loads_after_reset(make_sim):
    sim = make_sim("127.0.0.23")
    cell = sim.cells[0]
    d1 = Delivery(sim, 0)
    d1.wait_state(JobState.PICKING)
    cell.mock.control.inject("pstop_next_move", fraction=0.4)
    r1 = d1.join()
    assert r1.status == "failed" and "protective stop" in (r1.reason or ""), r1
    # The operator resets it on the teach pendant / dashboard.
    with socket.create_connection((cell.host, 29999), timeout=5) as s:
        f = s.makefile("rw")
        f.readline()
        f.write("unlock protective stop\n")
        f.flush()
        assert "releasing" in f.readline().lower()
    r2 = Delivery(sim, 1).join()
    assert r2.status == "loaded", r2


def test_camera_unplugged_for_a_while_the_job_waits_then_goes_on(make_sim):
    sim = make_sim("127.0.0.24")
    cell = sim.cells[0]
    cell.mock.control.set_camera(False)
    t_off = cell.mock.control.world()["now_s"]
    d1 = Delivery(sim, 0)
    d1.wait_state(JobState.QUEUED, JobState.PICKING)  # acknowledged, waiting for a detection
    time.sleep(3.0)  # the camera stays unplugged this long
    cell.mock.control.set_camera(True)
    t_on = cell.mock.control.world()["now_s"]
    r1 = d1.join()
    assert r1.status == "loaded", r1
    moves = [e for e in cell.mock.control.events(since=t_off, types=["move_start"])]
    assert moves and all(e["t_s"] > t_on for e in moves), "the arm moved while the camera was away"
    vision_log = (cell.config_path.parent / "vision.log").read_text()
    assert "unplugged" in vision_log  # the camera failure was reported, and the agent lived on
