"""The simulated VDA 5050 vehicle on a real broker: what master control hears from it."""

from __future__ import annotations

import threading
import time

import pytest

from agent.vda5050.mqtt import MqttLink, MqttSettings
from agent.vda5050.vehicle import SimVehicle
from schemas.vda5050 import Connection, ConnectionState, State
from tests.conftest import wait_for
from tests.vda5050.helpers import drop, order

pytestmark = pytest.mark.integration


class Recorder:
    def __init__(self, settings: MqttSettings, prefix: str) -> None:
        self.states: list[tuple[float, State]] = []
        self.connections: list[Connection] = []
        self._lock = threading.Lock()
        self.link = MqttLink(settings, f"recorder-{prefix.replace('/', '-')}",
                             subscriptions=[(f"{prefix}/state", 0), (f"{prefix}/connection", 1)], on_message=self._msg)
        self.link.start()
        assert self.link.wait_connected(10)

    def _msg(self, topic: str, payload: bytes) -> None:
        with self._lock:
            if topic.endswith("/state"):
                self.states.append((time.monotonic(), State.model_validate_json(payload)))
            else:
                self.connections.append(Connection.model_validate_json(payload))

    def status_of(self, action_id: str) -> list[str]:
        with self._lock:
            out = []
            for _, s in self.states:
                for a in s.action_states:
                    if a.action_id == action_id and (not out or out[-1] != a.action_status.value):
                        out.append(a.action_status.value)
            return out


def test_vehicle_reports_its_order_and_its_connection(broker):
    settings = MqttSettings.from_url(broker.url)
    rec = Recorder(settings, "uagv/v2/Sim/v-1")
    failures = {"d2": "the station is occupied"}
    v = SimVehicle(settings, "Sim", "v-1", start_node_id="dock", edge_s=0.1, action_s=0.1, state_period_s=0.3,
                   on_drop=lambda a, n: failures.get(a.action_id))
    v.start()
    try:
        wait_for(lambda: [c.connection_state for c in rec.connections] == [ConnectionState.ONLINE], 10,
                 what="ONLINE")
        wait_for(lambda: len(rec.states) >= 3, 10, what="idle states at the heartbeat rate")
        assert v.accept(order("o1", [("dock", 0, True, ()), ("st", 2, True, (drop("d1"),))], manufacturer="Sim",
                              serial="v-1"))
        # an update appends the nodes after the stitching node
        assert v.accept(order("o1", [("st", 2, True, ()), ("st2", 4, True, (drop("d2"),))], update=1,
                              manufacturer="Sim", serial="v-1"))
        assert not v.accept(order("o1", [("st", 2, True, ())], update=0, manufacturer="Sim", serial="v-1"))  # stale
        wait_for(lambda: rec.status_of("d2")[-1:] == ["FAILED"], 10, what="the second drop to end")
        assert rec.status_of("d1") == ["WAITING", "INITIALIZING", "RUNNING", "FINISHED"]
        assert rec.status_of("d2") == ["WAITING", "INITIALIZING", "RUNNING", "FAILED"]
        last = rec.states[-1][1]
        assert last.last_node_id == "st2" and last.order_update_id == 1
        assert next(a for a in last.action_states if a.action_id == "d2").result_description == failures["d2"]
        ids = [s.header_id for _, s in rec.states]
        assert ids == list(range(ids[0], ids[0] + len(ids)))  # one header id per message, none skipped
    finally:
        v.link.drop()  # the vehicle's link dies: its last will
    wait_for(lambda: rec.connections[-1].connection_state is ConnectionState.CONNECTIONBROKEN, 10, what="last will")
    v.stop()
    rec.link.stop()
