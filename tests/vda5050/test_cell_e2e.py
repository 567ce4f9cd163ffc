"""End to end with every part real: Mosquitto, the zenoh router, the mock UR over ur_rtde, the vision and
robot agents (`agent.cell.sim.Simulation`, no deliveries of its own), the AMR bridge, and a scripted
VDA 5050 vehicle whose order and states the test writes. Checks: a drop's FINISHED repeated gives one
delivery and one loaded job; a broker restart mid-run loses and doubles nothing.

The `time.sleep(VEHICLE_PERIOD_S)` calls are the scripted vehicle's own state rate (a real one sends on
every change and at least every 30 s), never synchronisation: results are awaited with `wait_for`.
"""

from __future__ import annotations

import sqlite3
import threading
import time
import tomllib

import numpy as np
import pytest

from agent.cell.sim import Simulation
from agent.vda5050.bridge import AmrBridge
from agent.vda5050.mqtt import MqttSettings
from agent.vda5050.topics import VehicleId
from schemas import keys
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.cell import DeliveryEvent, JobState, JobStatus
from schemas.config import parse_config
from tests.conftest import wait_for
from tests.vda5050.helpers import (
    STATION,
    ScriptedVehicle,
    StationWatcher,
    action_state,
    drop,
    drop_order,
    relaxed_fast_config,
)

pytestmark = pytest.mark.integration
VEHICLE_PERIOD_S = 0.2
HOST = "127.0.13.1"


class Cell:
    def __init__(self, sim: Simulation, broker) -> None:
        self.sim, self.broker, self.cell = sim, broker, sim.cells[0]
        data = tomllib.loads(self.cell.config_path.read_text())
        data["amr"] = {"mqtt_url": broker.url, "station": STATION, "load_types": {"EPAL": sim.label},
                       "vehicles": [{"manufacturer": "Acme", "serial_number": "0001"}]}
        self.cfg = parse_config(data)
        self.bus = ZenohBus(zenoh_config_json(connect=sim.endpoints))
        self.bridge = AmrBridge(self.cfg, self.bus)
        self.events: list[DeliveryEvent] = []
        self.statuses: list[JobStatus] = []
        self._lock = threading.Lock()
        self._subs = [sim.bus.subscribe(keys.delivery_key(self.cell.cell_id), DeliveryEvent, self._event),
                      sim.bus.subscribe(keys.jobs_wildcard(self.cell.cell_id), JobStatus, self._status)]
        self.settings = MqttSettings.from_url(broker.url)
        self.bridge.start()
        self.vehicle = ScriptedVehicle(self.settings)
        self.station = StationWatcher(self.settings, self.bridge.station_topic)
        self.rng = np.random.default_rng(13)

    def _event(self, ev: DeliveryEvent) -> None:
        with self._lock:
            self.events.append(ev)

    def _status(self, st: JobStatus) -> None:
        with self._lock:
            self.statuses.append(st)

    def delivered_ids(self) -> set[str]:
        with self._lock:
            return {e.delivery_id for e in self.events}

    def job_ids(self, delivery_id: str) -> set[str]:
        with self._lock:
            return {s.job_id for s in self.statuses if s.delivery_id == delivery_id}

    def journal_rows(self, delivery_id: str) -> list[tuple]:
        with sqlite3.connect(self.cell.cfg.pick.journal_path) as db:
            return db.execute("SELECT job_id, state FROM jobs WHERE delivery_id = ?", (delivery_id,)).fetchall()

    def place_part(self, part_id: str) -> None:
        """What the vehicle's drop does to the world: the part lies in the delivery zone."""
        spec = self.sim.spec
        self.cell.mock.control.place_part(part_id, self.sim.label, self.sim.random_pose(self.rng), width_m=spec.width_m,
                                          depth_m=spec.height_m, thickness_m=spec.thickness_m)

    def grasps(self, part_id: str) -> int:
        evs = self.cell.mock.control.events(types=["gripper"])
        return sum(1 for e in evs if e.get("state") == "closed" and e.get("part_id") == part_id)

    def close(self) -> None:
        self.vehicle.stop()
        self.station.stop()
        self.bridge.stop()
        for s in self._subs:
            s.undeclare()
        self.bus.close()


@pytest.fixture(scope="module")
def cell(tmp_path_factory, broker):
    config = relaxed_fast_config(tmp_path_factory.mktemp("config"))
    sim = Simulation(config, deliveries=0, seed=13, cells=1, connect=[], workdir=tmp_path_factory.mktemp("sim"),
                     base_host=HOST, progress=False)
    c = None
    try:
        sim.start()
        c = Cell(sim, broker)
        yield c
    finally:
        if c is not None:
            c.close()
        sim.stop()


def finish_job(c: Cell, delivery_id: str, part_id: str) -> JobStatus:
    st = c.cell.tracker.wait_terminal(delivery_id, 120)
    assert st is not None and st.state is JobState.LOADED, (st, c.sim.cells[0].robot.tail())
    c.sim._clear_part(c.cell, part_id)  # the mill's operator takes the part out
    return st


def test_finished_drop_repeated_is_one_delivery_and_one_loaded_job(cell):
    c = cell
    wait_for(lambda: c.station.last is not None and c.station.last.ready, 30, what="station ready")
    did, part = "Acme-0001-o1-d1", "part-o1"
    c.vehicle.send_order(drop_order("o1", drop("d1", load_id=part)))
    for status in ("WAITING", "INITIALIZING", "RUNNING"):
        c.vehicle.send_state("o1", action_state("d1", status), last_node_id=STATION)
        time.sleep(VEHICLE_PERIOD_S)
    assert c.delivered_ids() == set()  # nothing before the drop is done
    c.place_part(part)
    for _ in range(6):  # FINISHED, then repeated 5 more times, as every later state repeats it
        c.vehicle.send_state("o1", action_state("d1", "FINISHED"), last_node_id=STATION)
        time.sleep(VEHICLE_PERIOD_S)
    wait_for(lambda: c.station.last.last_delivery_id == did and not c.station.last.ready, 20,
             what="the station busy with the delivery")
    finish_job(c, did, part)
    for _ in range(2):  # and after the job
        c.vehicle.send_state("o1", action_state("d1", "FINISHED"), last_node_id=STATION)
        time.sleep(VEHICLE_PERIOD_S)
    wait_for(lambda: c.station.last.ready and c.station.last.last_job_state == "loaded", 20,
             what="the station ready again, the job loaded")
    assert c.delivered_ids() == {did}  # one delivery (the tracker may re-send the same event)
    assert c.job_ids(did) == {f"job-{did}"} and c.journal_rows(did) == [(f"job-{did}", "loaded")]
    assert c.bridge.deliveries == [did] and c.bridge.counts["drops.deliver"] == 1
    assert c.grasps(part) == 1
    assert c.bridge.counts["received.state"] >= 11
    ev = next(e for e in c.events if e.delivery_id == did)
    assert (ev.label, ev.amr_id) == (c.sim.label, "0001")
    seen = [(s.ready, s.last_delivery_id, s.last_job_state) for s in c.station.seen]
    assert (False, did, "picking") in seen or (False, did, "loading") in seen, seen


def test_a_broker_restart_mid_run_loses_and_doubles_nothing(cell):
    c = cell
    wait_for(lambda: c.station.last is not None and c.station.last.ready, 30, what="station ready")
    before = set(c.delivered_ids())
    did, part = "Acme-0001-o2-d2", "part-o2"
    c.vehicle.send_order(drop_order("o2", drop("d2", load_id=part)))
    c.vehicle.send_state("o2", action_state("d2", "RUNNING"), last_node_id=STATION)
    wait_for(lambda: c.bridge.book.knows(VehicleId("Acme", "0001"), "o2"), 10, what="the bridge holding the order")
    connects = c.bridge.link.connects
    c.broker.restart(down_s=1.0)  # the outage: between the RUNNING and the FINISHED
    c.place_part(part)
    wait_for(lambda: c.bridge.link.connects > connects and c.vehicle.link.connected.is_set(), 20,
             what="bridge and vehicle back on the broker")
    for _ in range(6):
        c.vehicle.send_state("o2", action_state("d2", "FINISHED"), last_node_id=STATION)
        time.sleep(VEHICLE_PERIOD_S)
    wait_for(lambda: did in c.delivered_ids(), 20, what="the delivery after the restart")
    wait_for(lambda: c.cell.tracker.latest.get(did) is not None and c.cell.tracker.latest[did].state in
             (JobState.PICKING, JobState.LOADING, JobState.LOADED), 30, what="the job under way")
    connects = c.bridge.link.connects
    c.broker.restart(down_s=1.0)  # and again while the arm works: the vehicle keeps saying FINISHED
    wait_for(lambda: c.bridge.link.connects > connects and c.vehicle.link.connected.is_set(), 20,
             what="back on the broker again")
    for _ in range(3):
        c.vehicle.send_state("o2", action_state("d2", "FINISHED"), last_node_id=STATION)
        time.sleep(VEHICLE_PERIOD_S)
    finish_job(c, did, part)
    assert c.delivered_ids() - before == {did}
    assert c.job_ids(did) == {f"job-{did}"} and c.journal_rows(did) == [(f"job-{did}", "loaded")]
    assert c.bridge.deliveries.count(did) == 1 and c.grasps(part) == 1
    # the restarted broker forgot the retained station message; the bridge said it again
    late = StationWatcher(c.settings, c.bridge.station_topic, "test-fleet-after-restart")
    try:
        wait_for(lambda: late.last is not None and late.last.ready and late.last.last_delivery_id == did, 20,
                 what="the station message retained again")
    finally:
        late.stop()
