"""The bridge on a real Mosquitto and a real zenoh router: what it refuses, what it counts, what it
says on the station topic (retained, last will). The robot agent is a stand-in over Zenoh here
(test_cell_e2e.py runs the real one)."""

from __future__ import annotations

import json

import pytest

from agent.vda5050.bridge import AmrBridge
from agent.vda5050.drops import DropKind
from agent.vda5050.mqtt import MqttSettings
from agent.vda5050.vehicle import make_state
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.config import parse_config
from tests.conftest import wait_for
from tests.vda5050.helpers import (
    STATION,
    ScriptedVehicle,
    StandInRobot,
    StationWatcher,
    action_state,
    drop,
    drop_order,
)

pytestmark = pytest.mark.integration
OBJ = [{"name": "red-puck", "width_m": 0.04, "height_m": 0.04, "hsv": [[0, 1, 1, 10, 255, 255]]}]


def cell_config(cell_id: str, url: str, **amr):
    return parse_config({"cell": {"id": cell_id}, "objects": OBJ,
                         "amr": {"mqtt_url": url, "station": STATION, "load_types": {"EPAL": "red-puck"}, **amr}})


@pytest.fixture
def bridge_bus(zenoh_router):
    bus = ZenohBus(zenoh_config_json(connect=[zenoh_router]))
    yield bus
    bus.close()


def test_garbage_failed_and_foreign_drops_deliver_nothing_and_are_counted(broker, zbus, bridge_bus):
    robot = StandInRobot(zbus, "cell-1")
    bridge = AmrBridge(cell_config("cell-1", broker.url), bridge_bus)
    bridge.start()
    v = ScriptedVehicle(MqttSettings.from_url(broker.url))
    try:
        assert bridge.link.wait_connected(10)
        wait_for(lambda: bridge.station.last is not None and bridge.station.last.ready, 10, what="station ready")
        good = json.loads(make_state(1, "Acme", "0001").to_json())
        # garbage on the topics
        v.raw("state", b"{not json")
        v.raw("state", b"[1, 2]")
        v.raw("order", b"null")
        v.raw("state", json.dumps({**good, "version": "3.0.0"}))
        v.raw("state", json.dumps({**good, "version": "1.1.0"}))
        v.raw("state", json.dumps({**good, "serialNumber": "9999"}))  # the header names another vehicle
        v.raw("state", json.dumps({k: x for k, x in good.items() if k != "headerId"}))
        v.raw("state", json.dumps({k: x for k, x in good.items() if k != "batteryState"}))
        v.raw("state", json.dumps({**good, "actionStates": [{"actionId": "x", "actionStatus": "DONE"}]}))
        v.raw("state", b"x" * (1024 * 1024 + 1))
        # drops that must not deliver
        v.send_order(drop_order("o-failed", drop("d-failed")))
        v.send_state("o-failed", action_state("d-failed", "RUNNING"))
        v.send_state("o-failed", action_state("d-failed", "FAILED", result="station occupied"))
        v.send_order(drop_order("o-else", drop("d-else", station_name="mill-2-drop"), node_id="mill-2-node"))
        v.send_state("o-else", action_state("d-else", "FINISHED"))
        v.send_order(drop_order("o-crate", drop("d-crate", load_type="CRATE")))
        v.send_state("o-crate", action_state("d-crate", "FINISHED"))
        v.send_state("o-never-sent", action_state("d-unknown", "FINISHED"))
        for _ in range(3):  # repeated, as a vehicle does: counted once each
            v.send_state("o-failed", action_state("d-failed", "FAILED"))
        # the control: a good drop after all of that is delivered (MQTT keeps one publisher's order)
        v.send_order(drop_order("o-good", drop("d-good")))
        v.send_state("o-good", action_state("d-good", "FINISHED"))
        wait_for(lambda: robot.delivery_ids(), 20, what="the control delivery")
        assert robot.delivery_ids() == {"Acme-0001-o-good-d-good"}
        assert bridge.deliveries == ["Acme-0001-o-good-d-good"]
        c = bridge.counts
        assert (c["rejected.malformed"], c["rejected.version"], c["rejected.header"], c["rejected.too_large"]) == (
            5, 2, 2, 1), dict(c)
        assert (c["drops.failed"], c["drops.elsewhere"], c["drops.unknown_load_type"], c["drops.unknown_order"],
                c["drops.deliver"]) == (1, 1, 1, 1, 1), dict(c)
        kinds = {o.action_id: o.kind for o in bridge.outcomes}
        assert kinds == {"d-failed": DropKind.FAILED, "d-else": DropKind.ELSEWHERE, "d-crate": DropKind.UNKNOWN_LOAD_TYPE,
                         "d-unknown": DropKind.UNKNOWN_ORDER, "d-good": DropKind.DELIVER}
        assert bridge.link.connected.is_set()  # and it kept serving
        wait_for(lambda: bridge.station.last.last_job_state == "loaded" and bridge.station.last.ready, 10,
                 what="station ready again after the job")
    finally:
        v.stop()
        bridge.stop()
        robot.close()


def test_station_topic_is_retained_and_the_last_will_says_gone(broker, zbus, bridge_bus):
    settings = MqttSettings.from_url(broker.url)
    robot = StandInRobot(zbus, "cell-2")
    bridge = AmrBridge(cell_config("cell-2", broker.url), bridge_bus)
    bridge.start()
    watcher = None
    try:
        wait_for(lambda: bridge.station.last is not None and bridge.station.last.ready, 10, what="station ready")
        # a fleet manager subscribing later gets the retained message at once
        watcher = StationWatcher(settings, bridge.station_topic)
        wait_for(lambda: watcher.last is not None, 10, what="the retained station message")
        assert watcher.last.ready and watcher.last.cell_id == "cell-2"
        assert bridge.station_topic == "uagv/v2/pickcell/cell-2/station"
        robot.paused = True
        wait_for(lambda: watcher.last.paused and not watcher.last.ready, 5, what="paused on the station topic")
        assert watcher.last.reason == "paused by the operator"
        robot.paused = False
        wait_for(lambda: watcher.last.ready, 5, what="ready again")
        robot.close()  # the robot agent goes quiet: the station is not ready
        wait_for(lambda: not watcher.last.ready, 5, what="not ready without the robot agent")
        assert "no RobotState" in watcher.last.reason
        bridge.link.drop()  # the bridge's link dies without a DISCONNECT: the broker sends its last will
        wait_for(lambda: "connection lost" in (watcher.last.reason or ""), 10, what="the last will")
        assert not watcher.last.ready
    finally:
        if watcher is not None:
            watcher.stop()
        bridge.stop()
        robot.close()
    late = StationWatcher(settings, "uagv/v2/pickcell/cell-2/station", "test-fleet-late")
    try:
        wait_for(lambda: late.last is not None, 10, what="the retained last will")
        assert not late.last.ready and "gone" in late.last.reason
    finally:
        late.stop()


def test_a_clean_stop_says_stopped(broker, bridge_bus):
    settings = MqttSettings.from_url(broker.url)
    bridge = AmrBridge(cell_config("cell-3", broker.url), bridge_bus)
    bridge.start()
    assert bridge.link.wait_connected(10)
    bridge.stop()
    late = StationWatcher(settings, "uagv/v2/pickcell/cell-3/station", "test-fleet-3")
    try:
        wait_for(lambda: late.last is not None, 10, what="the retained station message")
        assert not late.last.ready and late.last.reason == "the AMR bridge stopped"
    finally:
        late.stop()


def test_a_restarted_bridge_still_knows_the_orders_it_saved(broker, zbus, bridge_bus, tmp_path):
    """VDA orders are not retained: a bridge restarted between the order and the FINISHED drop knows the
    order only from its `orders_path` file (without one the drop is counted as an unknown order)."""
    robot = StandInRobot(zbus, "cell-4")
    v = ScriptedVehicle(MqttSettings.from_url(broker.url), serial="0004")
    path = tmp_path / "orders.json"
    try:
        first = AmrBridge(cell_config("cell-4", broker.url, orders_path=str(path)), bridge_bus)
        first.start()
        assert first.link.wait_connected(10)
        v.send_order(drop_order("o1", drop("d1"), serial="0004"))
        wait_for(lambda: first.counts["orders.new"] == 1 and path.exists(), 10, what="the order saved")
        first.stop()
        second = AmrBridge(cell_config("cell-4", broker.url, orders_path=str(path)), bridge_bus)
        second.start()
        try:
            assert second.link.wait_connected(10)
            v.send_state("o1", action_state("d1", "FINISHED"))
            wait_for(lambda: robot.delivery_ids() == {"Acme-0004-o1-d1"}, 15, what="the delivery after the restart")
            assert second.counts["drops.deliver"] == 1 and second.counts["orders.new"] == 0
        finally:
            second.stop()
        path.write_text("{garbage")
        third = AmrBridge(cell_config("cell-4", broker.url, orders_path=str(path)), bridge_bus)
        assert third.counts["orders.unreadable_file"] == 1 and third.book.current_orders() == {}
    finally:
        v.stop()
        robot.close()
