"""`pickcell sim --amr vda5050`: the simulated cell, its parts delivered by a simulated VDA 5050 vehicle.

Per cell, besides what `pickcell sim` starts (router, mock UR, vision and robot agents): an AMR
bridge (`pickcell amr-bridge`, its own process, with the cell's config plus an `[amr]` table) and
a simulated vehicle (`SimVehicle`, manufacturer `pickcell-sim`, serial `amr-{cell_id}`), all on one
Mosquitto broker (started on a free loopback port, or `--mqtt mqtt://HOST:PORT`). This process
plays master control: before each delivery it waits for the station topic to say `ready`, then
sends the vehicle an order — dock -> the cell's station node (a `drop` with `stationName`,
`loadType`, `loadId`) -> dock. When the drop finishes the part appears in the mock's world; the
bridge sees the FINISHED drop in the vehicle's state and delivers it; the robot agent loads it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import tomlkit

from agent.cell.sim import Cell, Child, JobResult, Simulation
from agent.vda5050 import topics
from agent.vda5050.broker import Mosquitto
from agent.vda5050.drops import delivery_id_for
from agent.vda5050.mqtt import MqttLink, MqttSettings
from agent.vda5050.vehicle import SimVehicle
from schemas.errors import ConfigError, PickcellError
from schemas.procs import cli_command
from schemas.vda5050 import (
    Action,
    ActionParameter,
    ActionState,
    ActionStatus,
    BlockingType,
    Edge,
    Node,
    Order,
    StationStatus,
    utc_timestamp,
)

log = logging.getLogger(__name__)

MANUFACTURER = "pickcell-sim"
DOCK = "dock"
LOAD_TYPE_PREFIX = "pickcell-"  # the VDA loadType of object NAME is pickcell-NAME


def station_of(cell_id: str) -> str:
    return f"{cell_id}-station"


def order_id_of(seed: int, k: int) -> str:
    return f"s{seed}-o{k + 1}"


class BridgeChild(Child):
    """`pickcell amr-bridge` as a child: like `Child`, with its stdout (the counters at exit) kept."""

    def __init__(self, name: str, cmd: list[str], log_path: Path, out_path: Path) -> None:
        self.name, self.cmd, self.log_path, self.out_path = name, cmd, log_path, out_path
        self._log = open(log_path, "ab")  # noqa: SIM115 - closed in stop()
        self._out = open(out_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._out, stderr=self._log,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def stop(self, timeout_s: float = 8.0) -> None:
        super().stop(timeout_s)
        self._out.close()

    def counters(self) -> dict[str, Any] | None:
        lines = self.out_path.read_text(errors="replace").strip().splitlines() if self.out_path.exists() else []
        try:
            return json.loads(lines[-1]) if lines else None
        except ValueError:
            return None


class VdaSimulation(Simulation):
    def __init__(self, *args: Any, mqtt_url: str | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if mqtt_url is not None and not mqtt_url.startswith("mqtt://"):
            raise ConfigError(f"--mqtt {mqtt_url!r}: the simulation connects to mqtt://HOST:PORT (no TLS)")
        if mqtt_url is not None:
            MqttSettings.from_url(mqtt_url)  # a clear error for a bad URL, before anything starts
        self.mqtt_url = mqtt_url
        self.broker: Mosquitto | None = None
        self.bridges: dict[str, BridgeChild] = {}
        self.vehicles: dict[str, SimVehicle] = {}
        self.master: MqttLink | None = None
        self.stations: dict[str, StationStatus] = {}
        self._stations_cond = threading.Condition()
        self._drops: dict[tuple[str, str], tuple[Cell, str, list[float]]] = {}  # (node, actionId) -> (cell, part, pose)
        self.bridge_counters: dict[str, Any] = {}

    # ------------------------------------------------------------------ processes

    def start(self) -> None:
        if self.mqtt_url is None:
            self.broker = Mosquitto(self.workdir / "mosquitto")
            self.broker.start()
            self.mqtt_url = self.broker.url
        settings = MqttSettings.from_url(self.mqtt_url)
        super().start()
        self.master = MqttLink(settings, f"pickcell-sim-master-{self.cfg0.cell.id}",
                               subscriptions=[(topics.station_filter("uagv", "v2"), 1)],
                               on_message=self._station_message)
        self.master.start()
        for cell in self.cells:
            cdir = cell.config_path.parent
            bridge_cfg = cdir / "bridge.toml"
            bridge_cfg.write_text(self._bridge_config(cell), encoding="utf-8")
            self.bridges[cell.cell_id] = BridgeChild(
                f"amr-bridge {cell.cell_id}", [*cli_command(), "amr-bridge", "--config", str(bridge_cfg), "--connect",
                                               self.endpoints[0]], cdir / "amr-bridge.log", cdir / "amr-bridge.out")
            v = SimVehicle(settings, MANUFACTURER, f"amr-{cell.cell_id}", start_node_id=DOCK, edge_s=0.3,
                           action_s=0.3, on_drop=self._on_drop)
            v.start()
            self.vehicles[cell.cell_id] = v
        if not self.master.wait_connected(10.0):
            raise PickcellError(f"the simulation cannot reach the MQTT broker at {self.mqtt_url}")

    def _bridge_config(self, cell: Cell) -> str:
        data = tomllib.loads(cell.config_path.read_text(encoding="utf-8"))
        data["amr"] = {
            "protocol": "vda5050",
            "mqtt_url": self.mqtt_url,
            "station": station_of(cell.cell_id),
            "vehicles": [{"manufacturer": MANUFACTURER, "serial_number": f"amr-{cell.cell_id}"}],
            "load_types": {f"{LOAD_TYPE_PREFIX}{o.name}": o.name for o in cell.cfg.objects},
            "orders_path": str(cell.config_path.parent / "amr-orders.json"),
        }
        return tomlkit.dumps(data)

    def stop(self) -> None:
        for v in self.vehicles.values():
            v.stop()
        if self.master is not None:
            self.master.stop()
        for cell_id, b in self.bridges.items():
            b.stop()
            counters = b.counters()
            if counters is not None:
                self.bridge_counters[cell_id] = counters
                print(f"{cell_id}: amr-bridge: {json.dumps(counters.get('counts', {}))}", file=sys.stderr, flush=True)
        super().stop()
        if self.broker is not None:
            self.broker.stop()

    def kill_children(self) -> None:
        """The StopWatchdog's last resort: SIGKILL the bridges and the broker too (signals only)."""
        super().kill_children()
        procs = [b.proc for b in self.bridges.values()] + ([self.broker.proc] if self.broker is not None else [])
        for p in procs:
            if p is not None and p.poll() is None:
                with contextlib.suppress(OSError):
                    p.send_signal(signal.SIGKILL)

    def _check_alive(self, cell: Cell) -> None:
        super()._check_alive(cell)
        b = self.bridges.get(cell.cell_id)
        if b is not None and not b.alive():
            raise PickcellError(f"{b.name} exited with code {b.proc.returncode}: {b.tail()}")

    # ------------------------------------------------------------------ master control

    def _station_message(self, topic: str, payload: bytes) -> None:
        try:
            st = StationStatus.model_validate_json(payload)
        except ValueError:
            return
        cell_id = topic.split("/")[3]
        with self._stations_cond:
            self.stations[cell_id] = st
            self._stations_cond.notify_all()

    def wait_station_ready(self, cell_id: str, timeout_s: float) -> StationStatus:
        """Block until the cell's station topic says ready (a fleet manager's check before sending a vehicle)."""
        deadline = time.monotonic() + timeout_s
        with self._stations_cond:
            while True:
                st = self.stations.get(cell_id)
                if st is not None and st.ready:
                    return st
                left = deadline - time.monotonic()
                if left <= 0:
                    why = st.reason if st is not None else "no station message"
                    raise PickcellError(f"station of {cell_id} not ready after {timeout_s:.0f} s: {why}")
                self._stations_cond.wait(min(left, 0.5))

    def order_for(self, cell: Cell, k: int, action_id: str, part_id: str) -> Order:
        station = station_of(cell.cell_id)
        drop = Action(action_type="drop", action_id=action_id, blocking_type=BlockingType.HARD, action_parameters=(
            ActionParameter(key="stationType", value="floor"), ActionParameter(key="stationName", value=station),
            ActionParameter(key="loadType", value=f"{LOAD_TYPE_PREFIX}{self.label}"),
            ActionParameter(key="loadId", value=part_id)))
        return Order(header_id=k, timestamp=utc_timestamp(), version="2.1.0", manufacturer=MANUFACTURER,
                     serial_number=f"amr-{cell.cell_id}", order_id=order_id_of(self.seed, k),
                     order_update_id=0,
                     nodes=(Node(node_id=DOCK, sequence_id=0, released=True, actions=()),
                            Node(node_id=station, sequence_id=2, released=True, actions=(drop,)),
                            Node(node_id=DOCK, sequence_id=4, released=True, actions=())),
                     edges=(Edge(edge_id=f"{DOCK}-{station}", sequence_id=1, released=True, start_node_id=DOCK,
                                 end_node_id=station, actions=()),
                            Edge(edge_id=f"{station}-{DOCK}", sequence_id=3, released=True, start_node_id=station,
                                 end_node_id=DOCK, actions=())))

    def _send_order(self, cell: Cell, order: Order, timeout_s: float) -> None:
        """Publish the order (QoS 0, as VDA 5050 says) until the vehicle's state shows it."""
        vehicle = self.vehicles[cell.cell_id]
        topic = topics.vehicle_topic("uagv", "v2", vehicle.vehicle, "order")
        deadline = time.monotonic() + timeout_s
        while vehicle.state().order_id != order.order_id:
            if time.monotonic() > deadline:
                raise PickcellError(f"vehicle {vehicle.vehicle} did not take order {order.order_id}")
            if self.master is not None:
                self.master.publish(topic, order.to_json(), qos=0)
            deadline_try = time.monotonic() + 2.0
            while vehicle.state().order_id != order.order_id and time.monotonic() < deadline_try:
                time.sleep(0.02)

    def _wait_drop(self, vehicle: SimVehicle, action_id: str, timeout_s: float) -> ActionState:
        """The drop's final action state, as the vehicle reports it."""
        deadline = time.monotonic() + timeout_s
        while True:
            ast = next((a for a in vehicle.state().action_states if a.action_id == action_id), None)
            if ast is not None and ast.action_status.final:
                return ast
            if time.monotonic() > deadline:
                raise PickcellError(f"vehicle {vehicle.vehicle}: drop {action_id} not done within {timeout_s:.0f} s")
            time.sleep(0.05)

    def _on_drop(self, action: Action, node: Node) -> str | None:
        """The vehicle puts the part down: it appears in the cell's world (the mock's control API)."""
        entry = self._drops.get((node.node_id, action.action_id))
        if entry is None:
            return f"no part for drop {action.action_id}"
        cell, part_id, pose = entry
        cell.mock.control.place_part(part_id, self.label, pose, width_m=self.spec.width_m, depth_m=self.spec.height_m,
                                     thickness_m=self.spec.thickness_m)
        return None

    # ------------------------------------------------------------------ deliveries

    def deliver_one(self, cell: Cell, k: int, rng: np.random.Generator) -> JobResult:
        s = self.cfg0.sim
        vehicle = self.vehicles[cell.cell_id]
        action_id = f"drop-{k + 1}"
        order_id = order_id_of(self.seed, k)
        delivery_id = delivery_id_for(vehicle.vehicle, order_id, action_id)
        part_id = f"part-{delivery_id}"
        pose = self.random_pose(rng)
        res = JobResult(cell.cell_id, delivery_id, "failed", part_pose=pose)
        cell.results.append(res)
        try:
            self._check_alive(cell)
            self.wait_station_ready(cell.cell_id, s.ack_timeout_s)
            self._drops[(station_of(cell.cell_id), action_id)] = (cell, part_id, pose)
            t_order = time.monotonic()
            self._send_order(cell, self.order_for(cell, k, action_id, part_id), 30.0)
            drop = self._wait_drop(vehicle, action_id, 60.0)
            if drop.action_status is not ActionStatus.FINISHED:
                raise PickcellError(f"the vehicle's drop {action_id} failed: {drop.result_description}")
            self.conclude(cell, res, part_id, pose, t_order)
        except PickcellError as e:
            res.reason = str(e)
            log.error("%s %s: %s", cell.cell_id, delivery_id, e)
        finally:
            self._clear_part(cell, part_id)
        return res


def vda5050_simulation(amr: str, mqtt_url: str | None) -> Any:
    """The Simulation class for `--amr` (a factory taking Simulation's arguments)."""
    if amr != "vda5050":
        raise ConfigError(f"--amr {amr!r}: the one AMR protocol is vda5050")

    def make(*args: Any, **kwargs: Any) -> VdaSimulation:
        return VdaSimulation(*args, mqtt_url=mqtt_url, **kwargs)

    return make
