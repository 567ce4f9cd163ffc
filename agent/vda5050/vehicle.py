"""A simulated VDA 5050 vehicle (for the simulation and the tests): it takes orders over MQTT,
drives from node to node, runs the nodes' actions, and reports `state` at 1 Hz and on every change.

- `connection`: ONLINE (retained, QoS 1) after every connect; the MQTT last will is CONNECTIONBROKEN;
  OFFLINE at a clean stop;
- an order: a new `orderId` replaces the finished one (its action states start WAITING); an update
  (same `orderId`, higher `orderUpdateId`) appends the nodes after the stitching node; a lower one
  is ignored, as the specification says;
- an edge takes `edge_s` (the simulated drive), an action INITIALIZING -> RUNNING for `action_s`
  -> FINISHED; a `drop` calls `on_drop(action, node)` just before it finishes (the simulation puts
  the part into the cell's world there): a returned string is a failure, reported FAILED with it
  as `resultDescription`.

The waits here are the simulated vehicle's own durations, not synchronisation.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from collections.abc import Callable

from pydantic import ValidationError

from agent.vda5050 import topics
from agent.vda5050.mqtt import MqttLink, MqttSettings, Will
from schemas.vda5050 import (
    Action,
    ActionState,
    ActionStatus,
    BatteryState,
    Connection,
    ConnectionState,
    EdgeState,
    Node,
    NodeState,
    Order,
    SafetyState,
    State,
    utc_timestamp,
)

log = logging.getLogger(__name__)

OnDrop = Callable[[Action, Node], "str | None"]


def make_state(header_id: int, manufacturer: str, serial_number: str, *, order_id: str = "", order_update_id: int = 0,
               last_node_id: str = "", last_node_sequence_id: int = 0, action_states: tuple[ActionState, ...] = (),
               node_states: tuple[NodeState, ...] = (), edge_states: tuple[EdgeState, ...] = (),
               driving: bool = False, version: str = "2.1.0") -> State:
    """A complete `state` message (the fields the specification requires, with idle defaults)."""
    return State(header_id=header_id, timestamp=utc_timestamp(), version=version, manufacturer=manufacturer,
                 serial_number=serial_number, order_id=order_id, order_update_id=order_update_id,
                 last_node_id=last_node_id, last_node_sequence_id=last_node_sequence_id, node_states=node_states,
                 edge_states=edge_states, driving=driving, action_states=action_states,
                 battery_state=BatteryState(battery_charge=80.0, charging=False), operating_mode="AUTOMATIC",
                 errors=(), safety_state=SafetyState(e_stop="NONE", field_violation=False), paused=False)


class SimVehicle:
    def __init__(self, settings: MqttSettings, manufacturer: str, serial_number: str, *, interface: str = "uagv",
                 major_version: str = "v2", version: str = "2.1.0", start_node_id: str = "",
                 edge_s: float = 0.3, action_s: float = 0.3, state_period_s: float = 1.0,
                 on_drop: OnDrop | None = None) -> None:
        self.vehicle = topics.VehicleId(manufacturer, serial_number)
        self.interface, self.major_version, self.version = interface, major_version, version
        self.edge_s, self.action_s, self.state_period_s = edge_s, action_s, state_period_s
        self.on_drop = on_drop
        self._lock = threading.RLock()
        self._header_ids: dict[str, int] = {}
        self._order: Order | None = None
        self._nodes: list[Node] = []  # the current order's nodes still to reach, in sequence
        self._action_states: dict[str, ActionState] = {}
        self._action_types: dict[str, str] = {}
        self._edge_states: list[EdgeState] = []
        self._last_node = (start_node_id, 0)
        self._driving = False
        self._work: queue.Queue[None] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.orders_rejected = 0
        self.states_sent = 0
        will = Connection(header_id=0, timestamp=utc_timestamp(), version=version, manufacturer=manufacturer,
                          serial_number=serial_number, connection_state=ConnectionState.CONNECTIONBROKEN)
        self.link = MqttLink(settings, f"pickcell-sim-vehicle-{manufacturer}-{serial_number}",
                             subscriptions=[(self._topic("order"), 1)], on_message=self._message,
                             on_connect=self._online, will=Will(self._topic("connection"), will.to_json().encode()))

    def _topic(self, sub: str) -> str:
        return topics.vehicle_topic(self.interface, self.major_version, self.vehicle, sub)

    def _next_header(self, sub: str) -> int:
        with self._lock:
            self._header_ids[sub] = self._header_ids.get(sub, -1) + 1
            return self._header_ids[sub]

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        for name, target in (("vehicle-run", self._run), ("vehicle-state", self._heartbeat)):
            t = threading.Thread(target=target, name=f"{name}-{self.vehicle.serial_number}", daemon=True)
            t.start()
            self._threads.append(t)
        self.link.start()

    def stop(self) -> None:
        self._stop.set()
        self._work.put(None)
        if self.link.connected.is_set():
            self.link.publish(self._topic("connection"), self._connection(ConnectionState.OFFLINE), qos=1,
                              retain=True, wait_s=2.0)
        self.link.stop()
        for t in self._threads:
            t.join(timeout=5.0)

    # ------------------------------------------------------------------ MQTT

    def _connection(self, cs: ConnectionState) -> str:
        return Connection(header_id=self._next_header("connection"), timestamp=utc_timestamp(), version=self.version,
                          manufacturer=self.vehicle.manufacturer, serial_number=self.vehicle.serial_number,
                          connection_state=cs).to_json()

    def _online(self) -> None:
        self.link.publish(self._topic("connection"), self._connection(ConnectionState.ONLINE), qos=1, retain=True)
        self.publish_state()

    def _message(self, topic: str, payload: bytes) -> None:
        try:
            order = Order.model_validate_json(payload)
        except ValidationError as e:
            self.orders_rejected += 1
            log.warning("vehicle %s: order rejected (validationError): %s", self.vehicle, e.errors()[0]["msg"])
            return
        self.accept(order)

    def accept(self, order: Order) -> bool:
        """Take an order or order update (False when it is refused)."""
        with self._lock:
            cur = self._order
            if cur is not None and cur.order_id == order.order_id:
                if order.order_update_id <= cur.order_update_id:
                    if order.order_update_id < cur.order_update_id:
                        self.orders_rejected += 1
                        log.warning("vehicle %s: order %s update %d is stale (orderUpdateError)", self.vehicle,
                                    order.order_id, order.order_update_id)
                    return False
                known = {n.sequence_id for n in self._nodes} | {self._last_node[1]}
                new_nodes = [n for n in order.nodes if n.sequence_id not in known and n.released]
                self._nodes += sorted(new_nodes, key=lambda n: n.sequence_id)
                self._order = order
            else:
                if self._busy():
                    self.orders_rejected += 1
                    log.warning("vehicle %s: new order %s while order %s runs (orderError)", self.vehicle,
                                order.order_id, cur.order_id if cur else "?")
                    return False
                self._order = order
                self._nodes = sorted((n for n in order.nodes if n.released), key=lambda n: n.sequence_id)
                self._action_states, self._action_types = {}, {}
                self._edge_states = [EdgeState(edge_id=e.edge_id, sequence_id=e.sequence_id, released=e.released)
                                     for e in order.edges]
            for n in order.nodes:
                for a in n.actions:
                    if a.action_id not in self._action_states:
                        self._action_states[a.action_id] = ActionState(action_id=a.action_id, action_type=a.action_type,
                                                                       action_status=ActionStatus.WAITING)
                        self._action_types[a.action_id] = a.action_type
        log.info("vehicle %s: order %s update %d accepted", self.vehicle, order.order_id, order.order_update_id)
        self.publish_state()
        self._work.put(None)
        return True

    def _busy(self) -> bool:
        return bool(self._nodes) or any(not s.action_status.final for s in self._action_states.values())

    # ------------------------------------------------------------------ state

    def state(self, header_id: int | None = None) -> State:
        """The vehicle's state now (with `header_id`, or the last one sent: looking sends nothing)."""
        with self._lock:
            order = self._order
            return make_state(
                self._header_ids.get("state", 0) if header_id is None else header_id,
                self.vehicle.manufacturer, self.vehicle.serial_number,
                order_id=order.order_id if order else "", order_update_id=order.order_update_id if order else 0,
                last_node_id=self._last_node[0], last_node_sequence_id=self._last_node[1],
                action_states=tuple(self._action_states.values()),
                node_states=tuple(NodeState(node_id=n.node_id, sequence_id=n.sequence_id, released=n.released)
                                  for n in self._nodes),
                edge_states=tuple(self._edge_states), driving=self._driving, version=self.version)

    def publish_state(self) -> bool:
        with self._lock:  # one header id per message sent, in order
            text = self.state(self._next_header("state")).to_json()
            ok = self.link.publish(self._topic("state"), text, qos=0)
        if ok:
            self.states_sent += 1
        return ok

    def _set_action(self, action_id: str, status: ActionStatus, result: str | None = None) -> None:
        with self._lock:
            self._action_states[action_id] = ActionState(action_id=action_id, action_type=self._action_types[action_id],
                                                         action_status=status, result_description=result)
        self.publish_state()

    # ------------------------------------------------------------------ driving

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.state_period_s):
            if self.link.connected.is_set():
                self.publish_state()

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                node = self._nodes[0] if self._nodes else None
            if node is None:
                with contextlib.suppress(queue.Empty):
                    self._work.get(timeout=0.5)
                continue
            if node.node_id != self._last_node[0] or node.sequence_id != self._last_node[1]:
                with self._lock:
                    self._driving = True
                self.publish_state()
                if self._stop.wait(self.edge_s):  # the simulated drive along the edge
                    return
            with self._lock:
                self._driving = False
                self._last_node = (node.node_id, node.sequence_id)
                self._nodes.pop(0)
                self._edge_states = [e for e in self._edge_states if e.sequence_id > node.sequence_id]
            self.publish_state()
            for a in node.actions:
                self._run_action(a, node)

    def _run_action(self, action: Action, node: Node) -> None:
        self._set_action(action.action_id, ActionStatus.INITIALIZING)
        self._set_action(action.action_id, ActionStatus.RUNNING)
        if self._stop.wait(self.action_s):  # the simulated action's duration
            return
        failure = None
        if action.action_type == "drop" and self.on_drop is not None:
            try:
                failure = self.on_drop(action, node)
            except Exception as e:  # the world refused the part: the drop failed
                failure = f"{type(e).__name__}: {e}"
        if failure is None:
            self._set_action(action.action_id, ActionStatus.FINISHED)
        else:
            log.warning("vehicle %s: %s %s failed: %s", self.vehicle, action.action_type, action.action_id, failure)
            self._set_action(action.action_id, ActionStatus.FAILED, failure)
