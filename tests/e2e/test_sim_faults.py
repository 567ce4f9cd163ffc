"""End-to-end fault tests of the simulated cell: every part real (router, mock UR via ur_rtde,
vision and robot agents as separate processes talking over Zenoh).

Each test drives `agent.cell.sim.Simulation` one delivery at a time and injects its fault mid-run.
The `time.sleep` calls below are the faults' durations (how long the router or the camera stays
away), never synchronisation: every wait for a result is `wait_for` on a condition.
"""

from __future__ import annotations

import time

import pytest

from agent.cell.sim import Child
from schemas.cell import JobState
from schemas.procs import cli_command
from tests.conftest import wait_for
from tests.e2e.sim_faults_helpers import Delivery, journal_rows, restart_router

pytestmark = pytest.mark.integration


def test_router_restart_neither_drops_nor_doubles_a_delivery(make_sim):
    sim = make_sim("127.0.0.21")
    # 1. The router is down when the delivery is published: the publication is lost, the tracker re-sends.
    sim.router.stop()
    d1 = Delivery(sim, 0)
    time.sleep(1.0)  # outage while the DeliveryEvent is being sent
    restart_router(sim, 0.0)
    r1 = d1.join()
    assert r1.status == "loaded", r1
    # 2. The router restarts while the arm is picking: motion goes on, the statuses come back.
    d2 = Delivery(sim, 1)
    d2.wait_state(JobState.PICKING)
    restart_router(sim, 1.5)
    r2 = d2.join()
    assert r2.status == "loaded", r2
    for d in (d1, d2):
        assert journal_rows(sim, d.delivery_id) == [(f"job-{d.delivery_id}", "loaded")]
        assert d.grasps() == 1


def test_robot_agent_killed_mid_job_does_not_pick_twice(make_sim):
    sim = make_sim("127.0.0.22")
    cell = sim.cells[0]
    d1 = Delivery(sim, 0)
    wait_for(lambda: d1.grasps() == 1, 90, interval_s=0.05, what="the part grasped")
    cell.robot.proc.kill()  # SIGKILL mid-job: no chance to clean up
    cell.robot.proc.wait(10)
    cell.robot.stop()
    cell.robot = Child(f"robot {cell.cell_id}", [*cli_command(), "robot", "--config", str(cell.config_path),
                                                 "--connect", sim.endpoints[0]], cell.config_path.parent / "robot2.log")
    r1 = d1.join()
    assert r1.status == "failed" and "interrupted" in (r1.reason or ""), r1
    assert d1.grasps() == 1  # not picked again after the restart
    assert journal_rows(sim, d1.delivery_id) == [(f"job-{d1.delivery_id}", "failed")]
    r2 = Delivery(sim, 1).join()
    assert r2.status == "loaded", r2
