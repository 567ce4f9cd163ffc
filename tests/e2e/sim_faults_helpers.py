"""Shared by the end-to-end fault tests of the simulated cell: every part real (router, mock UR via ur_rtde,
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
