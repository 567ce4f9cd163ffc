"""End-to-end fault tests of the simulated cell: every part real (router, mock UR via ur_rtde,
vision and robot agents as separate processes talking over Zenoh).

Each test drives `agent.cell.sim.Simulation` one delivery at a time and injects its fault mid-run.
The `time.sleep` calls below are the faults' durations (how long the router or the camera stays
away), never synchronisation: every wait for a result is `wait_for` on a condition.
"""

from __future__ import annotations

import socket
import sqlite3
import threading
import time

import numpy as np
import pytest

from agent.cell.sim import Child, Simulation
from schemas.cell import JobState
from schemas.procs import cli_command
from tests.conftest import FAST_CONFIG, wait_for

pytestmark = pytest.mark.integration


@pytest.fixture
def make_sim(tmp_path):
    sims: list[Simulation] = []

    def make(host: str) -> Simulation:
        s = Simulation(FAST_CONFIG, deliveries=0, seed=11, cells=1, connect=[], workdir=tmp_path, base_host=host,
                       progress=False)
        sims.append(s)
        s.start()
        return s

    yield make
    for s in sims:
        s.stop()


class Delivery:
    """One delivery run in a background thread, so the test can inject a fault mid-job."""

    def __init__(self, sim: Simulation, k: int) -> None:
        self.sim, self.cell = sim, sim.cells[0]
        self.delivery_id = f"{self.cell.cell_id}-s{sim.seed}-d{k + 1}"
        self.part_id = f"part-{self.delivery_id}"
        self.result = None
        rng = np.random.default_rng([sim.seed, 100 + k])
        self.thread = threading.Thread(target=lambda: setattr(self, "result", sim.deliver_one(self.cell, k, rng)))
        self.thread.start()

    def state(self):
        st = self.cell.tracker.latest.get(self.delivery_id)
        return None if st is None else st.state

    def wait_state(self, *states: JobState, timeout_s: float = 60.0) -> None:
        wait_for(lambda: self.state() in states, timeout_s, interval_s=0.02, what=f"{self.delivery_id} in {states}")

    def join(self, timeout_s: float = 200.0):
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), f"{self.delivery_id} did not end"
        return self.result

    def grasps(self) -> int:
        evs = self.cell.mock.control.events(types=["gripper"])
        return sum(1 for e in evs if e.get("state") == "closed" and e.get("part_id") == self.part_id)


def journal_rows(sim: Simulation, delivery_id: str) -> list[tuple]:
    path = sim.cells[0].cfg.pick.journal_path
    with sqlite3.connect(path) as db:
        return db.execute("SELECT job_id, state FROM jobs WHERE delivery_id = ?", (delivery_id,)).fetchall()


def restart_router(sim: Simulation, outage_s: float) -> None:
    sim.router.stop()
    time.sleep(outage_s)  # the outage itself
    sim.router = Child("router", [*cli_command(), "router", "--listen", sim.endpoints[0]], sim.workdir / "router.log")
    port = int(sim.endpoints[0].rsplit(":", 1)[1])

    def up() -> bool:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            return False

    wait_for(up, 15, what="router back")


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
