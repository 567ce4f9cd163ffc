"""`pickcell amr-bridge`: VDA 5050 vehicles (MQTT) -> acknowledged DeliveryEvents (Zenoh), and the
station's readiness back to the fleet.

Wiring, one job per part:
- `MqttLink` (agent.vda5050.mqtt) subscribes each configured vehicle's `order`, `state` and
  `connection` topics (or `+/+` for `vehicles = "*"`);
- every payload is checked (size, JSON, header, major version, the topic's vehicle) and decoded
  into the schemas.vda5050 model; a bad one is counted (`counts["rejected.<why>"]`) and logged;
- orders go into the `OrderBook`, states through the `DropWatcher`: each drop at the station that
  just FINISHED becomes one delivery, queued for the delivery worker;
- the worker announces it with `DeliveryTracker.deliver` until the robot agent acknowledges it
  (retrying for as long as it takes: a delivery is never dropped), then a follower asks again
  whenever the job's news stops (a JobStatus lost in a router restart);
- `StationReadiness` + `StationPublisher` keep the retained station topic up to date.

Nothing is lost or doubled: a drop's delivery id is deterministic, the watcher gives each drop one
outcome, and the robot agent deduplicates by delivery id (journaled), so a broker restart (the
vehicle re-reports FINISHED) or a bridge restart (the tracker re-sends) never starts a second job.
What the bridge cannot recover is an order sent while it was not running: VDA orders are not
retained, so a drop of such an order is logged and counted as `drops.unknown_order`.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import queue
import signal
import threading
import time
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from agent.cell.amr import DeliveryNotAcknowledged, DeliveryTracker
from agent.vda5050 import topics
from agent.vda5050.drops import DropKind, DropOutcome, DropWatcher, key_safe
from agent.vda5050.mqtt import MqttLink, MqttSettings, Will
from agent.vda5050.orders import OrderBook, OrderOutcome
from agent.vda5050.station import StationPublisher, StationReadiness, gone
from schemas import keys
from schemas.bus import Bus
from schemas.cell import JobStatus
from schemas.config import AmrConfig, CellConfig
from schemas.errors import ConfigError
from schemas.robot import RobotState
from schemas.vda5050 import Connection, Header, Order, State

log = logging.getLogger(__name__)

MAX_PAYLOAD_BYTES = 1024 * 1024  # an order of a few hundred nodes is ~100 KB
MODELS: dict[str, type[Header]] = {"order": Order, "state": State, "connection": Connection}
HEADER_FIELDS = frozenset(f.alias or n for n, f in Header.model_fields.items())
ATTEMPT_S = 2.0  # one `deliver` attempt; the worker loops (and can stop) between attempts
RESEND_S = 3.0  # a job silent this long is asked about again


def mqtt_settings(amr: AmrConfig, base_dir: Path | None) -> MqttSettings:
    return MqttSettings.from_url(amr.mqtt_url, base_dir=base_dir, ca_file=amr.ca_file, cert_file=amr.cert_file,
                                 key_file=amr.key_file, username=amr.username, password_file=amr.password_file,
                                 keepalive_s=amr.keepalive_s)


class AmrBridge:
    """One cell's VDA 5050 bridge. `start()`, then it serves until `stop()`."""

    def __init__(self, cfg: CellConfig, bus: Bus, *, base_dir: Path | None = None,
                 settings: MqttSettings | None = None) -> None:
        if cfg.amr is None:
            raise ConfigError("the config has no [amr] table: the AMR bridge needs at least [amr] station = ...")
        self.cfg, self.amr, self.bus = cfg, cfg.amr, bus
        self.cell_id = cfg.cell.id
        self.counts: collections.Counter[str] = collections.Counter()
        self.deliveries: list[str] = []  # delivery ids announced, in order
        self.outcomes: list[DropOutcome] = []
        self.vehicles_online: dict[str, str] = {}  # "manufacturer/serial" -> connectionState
        vehicles = None if self.amr.vehicles == "*" else tuple(
            topics.VehicleId(v.manufacturer, v.serial_number) for v in self.amr.vehicles)
        self._vehicles = vehicles
        self._orders_path = Path(self.amr.orders_path) if self.amr.orders_path else None
        self.book = self._load_orders()
        self.watcher = DropWatcher(self.book, self.amr.station, self.amr.load_types)
        self.readiness = StationReadiness(self.cell_id, self.amr.robot_state_timeout_s, self.amr.job_timeout_s)
        self._lock = threading.RLock()  # book, watcher, readiness, counts
        self._warned: set[str] = set()
        self._queue: queue.Queue[DropOutcome] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._followers: list[threading.Thread] = []
        iface, ver = self.amr.interface_name, self.amr.major_version
        self.station_topic = topics.station_topic(iface, ver, self.cell_id)
        self._filters = topics.vehicle_filters(iface, ver, vehicles)
        self.settings = settings or mqtt_settings(self.amr, base_dir)
        will = Will(self.station_topic, gone(self.cell_id, "the AMR bridge is gone (connection lost)")
                    .model_dump_json().encode())
        self.link = MqttLink(self.settings, f"pickcell-amr-bridge-{self.cell_id}",
                             subscriptions=[(f, 1) for f in self._filters], on_message=self.handle,
                             on_connect=self._on_connect, will=will)
        self.station = StationPublisher(self._publish_retained, self.station_topic)
        self.tracker: DeliveryTracker | None = None
        self._handles: list[Any] = []

    def _load_orders(self) -> OrderBook:
        p = self._orders_path
        if p is None or not p.exists():
            return OrderBook()
        try:
            book = OrderBook.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError, KeyError, TypeError) as e:
            self.counts["orders.unreadable_file"] += 1
            log.error("cannot read the saved orders %s (%s): starting with none; a drop of an order sent "
                      "before will be counted as drops.unknown_order", p, str(e)[:200])
            return OrderBook()
        log.info("orders read back from %s: %s", p, book.current_orders())
        return book

    def _save_orders(self) -> None:
        """Write the book atomically (a crash mid-write leaves the previous file)."""
        p = self._orders_path
        if p is None:
            return
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            tmp = p.with_name(p.name + ".tmp")
            with self._lock:
                text = self.book.dumps()
            tmp.write_text(text, encoding="utf-8")
            os.replace(tmp, p)
        except OSError as e:
            self.counts["orders.unsaved"] += 1
            log.error("cannot save the orders to %s: %s (a bridge restart would forget them)", p, e)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        lim = self.cfg.limits
        self.tracker = DeliveryTracker(self.bus, self.cell_id, on_status=self._job_status,
                                       max_status_bytes=lim.job_status_bytes)
        self._handles.append(self.bus.subscribe(keys.robot_state_key(self.cell_id), RobotState, self._robot_state,
                                                max_bytes=lim.robot_state_bytes))
        try:
            self._handles.append(self.bus.liveliness_token(keys.alive_key(self.cell_id, "amr", "vda5050")))
        except Exception as e:  # the router may not be up yet; the bridge works without the token
            log.warning("cannot declare the bridge's liveliness token: %s", e)
        for name, target in (("amr-deliveries", self._deliver_loop), ("amr-station", self._station_loop)):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        log.info("AMR bridge of %s: station %r, %s on %s, vehicles %s, load types %s", self.cell_id,
                 self.amr.station, self.amr.protocol, self.settings.url,
                 "*" if self._vehicles is None else [str(v) for v in self._vehicles], self.amr.load_types)
        self.link.start()

    def stop(self) -> None:
        """Say the bridge is gone (retained, since a clean disconnect sends no last will), then stop."""
        self._stop.set()
        if self.link.connected.is_set():
            self.link.publish(self.station_topic, gone(self.cell_id, "the AMR bridge stopped").model_dump_json(),
                              qos=1, retain=True, wait_s=2.0)
        self.link.stop()
        with self._lock:
            threads = self._threads + self._followers
        for t in threads:
            t.join(timeout=ATTEMPT_S + 5.0)
        for h in self._handles:
            h.undeclare()
        self._handles.clear()
        if self.tracker is not None:
            self.tracker.close()

    # ------------------------------------------------------------------ MQTT in

    def _reject(self, why: str, topic: str, detail: str) -> None:
        with self._lock:
            self.counts[f"rejected.{why}"] += 1
            n = self.counts[f"rejected.{why}"]
        key = f"{why}:{topic}"
        if len(self._warned) > 10_000:  # a sender inventing topics cannot grow this without bound
            self._warned.clear()
        level = logging.WARNING if key not in self._warned else logging.DEBUG
        self._warned.add(key)
        log.log(level, "rejected a message on %s (%s): %s (%d so far)", topic, why, detail, n)

    def handle(self, topic: str, payload: bytes) -> None:
        """One MQTT message (paho's thread; also called directly by tests)."""
        parsed = topics.parse_vehicle_topic(topic, self.amr.interface_name, self.amr.major_version)
        if parsed is None or parsed.subtopic not in MODELS:
            return  # another topic under a wildcard (visualization, instantActions, ...): not ours
        if self._vehicles is not None and parsed.vehicle not in self._vehicles:
            return
        if len(payload) > MAX_PAYLOAD_BYTES:
            self._reject("too_large", topic, f"{len(payload)} bytes (limit {MAX_PAYLOAD_BYTES})")
            return
        if not payload and parsed.subtopic == "connection":
            return  # a retained message being cleared
        try:
            data = json.loads(payload)
        except (UnicodeDecodeError, ValueError) as e:
            self._reject("malformed", topic, f"not JSON: {e}"[:200])
            return
        if not isinstance(data, dict):
            self._reject("malformed", topic, f"a JSON {type(data).__name__}, not an object")
            return
        version = data.get("version")
        major = self.amr.major_version.removeprefix("v")
        if isinstance(version, str) and version.split(".", 1)[0] != major:
            self._reject("version", topic, f"protocol version {version!r}; this bridge speaks {major}.x")
            return
        model = MODELS[parsed.subtopic]
        try:
            msg: BaseModel = model.model_validate(data)
        except ValidationError as e:
            first = e.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "payload"
            why = "header" if first["loc"] and first["loc"][0] in HEADER_FIELDS else "malformed"
            self._reject(why, topic, f"{where}: {first['msg']}")
            return
        if not isinstance(msg, Header):  # MODELS holds Header subclasses only
            return
        if (msg.manufacturer, msg.serial_number) != (parsed.vehicle.manufacturer, parsed.vehicle.serial_number):
            self._reject("header", topic, f"header names {msg.manufacturer}/{msg.serial_number}, the topic "
                                          f"{parsed.vehicle}")
            return
        with self._lock:
            self.counts[f"received.{parsed.subtopic}"] += 1
        if isinstance(msg, Order):
            self._order(parsed.vehicle, msg)
        elif isinstance(msg, State):
            self._state(parsed.vehicle, msg)
        elif isinstance(msg, Connection):
            with self._lock:
                prev = self.vehicles_online.get(str(parsed.vehicle))
                self.vehicles_online[str(parsed.vehicle)] = msg.connection_state.value
            if prev != msg.connection_state.value:
                log.info("vehicle %s: %s", parsed.vehicle, msg.connection_state.value)

    def _order(self, vehicle: topics.VehicleId, order: Order) -> None:
        with self._lock:
            res = self.book.apply(vehicle, order)
            self.counts[f"orders.{res.outcome.value}"] += 1
        if res.outcome is OrderOutcome.STALE:
            log.warning("vehicle %s: order %s ignored: %s", vehicle, order.order_id, res.warning)
        elif res.outcome is not OrderOutcome.RESENT:
            self._save_orders()
            drops = [a.action_id for n in order.nodes for a in n.actions if a.action_type == "drop"]
            log.info("vehicle %s: order %s update %d (%s), drops %s%s", vehicle, order.order_id,
                     order.order_update_id, res.outcome.value, drops or "none",
                     f"; {res.warning}" if res.warning else "")

    def _state(self, vehicle: topics.VehicleId, state: State) -> None:
        with self._lock:
            outcomes = self.watcher.observe(vehicle, state)
            for o in outcomes:
                self.outcomes.append(o)
                self.counts[f"drops.{o.kind.value}"] += 1
        for o in outcomes:
            if o.kind is DropKind.DELIVER:
                log.info("vehicle %s: drop %s of order %s FINISHED at station %s -> delivery %s (%s)", vehicle,
                         o.action_id, o.order_id, self.amr.station, o.delivery_id, o.reason)
                self._queue.put(o)
            else:
                log.warning("vehicle %s: drop %s of order %s delivers nothing: %s", vehicle, o.action_id,
                            o.order_id, o.reason)

    # ------------------------------------------------------------------ deliveries (Zenoh)

    def _deliver_loop(self) -> None:
        while not self._stop.is_set():
            try:
                o = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            self._deliver(o)

    def _deliver(self, o: DropOutcome) -> None:
        tracker = self.tracker
        if tracker is None:
            return
        with self._lock:
            self.readiness.delivery_sent(o.delivery_id, time.monotonic())
            self.deliveries.append(o.delivery_id)
        self._refresh()
        t0 = time.monotonic()
        warned = False
        while not self._stop.is_set():
            try:
                st = tracker.deliver(o.delivery_id, label=o.label, amr_id=key_safe(o.vehicle.serial_number),
                                     timeout_s=ATTEMPT_S)
            except DeliveryNotAcknowledged:
                if not warned and time.monotonic() - t0 > self.amr.ack_timeout_s:
                    warned = True
                    log.warning("delivery %s not acknowledged after %.0f s: is `pickcell robot` running for %s? "
                                "still trying", o.delivery_id, self.amr.ack_timeout_s, self.cell_id)
                continue
            except Exception as e:  # the bus failing under us: never drop the delivery, try again
                log.warning("delivery %s: %s: %s; trying again", o.delivery_id, type(e).__name__, e)
                self._stop.wait(ATTEMPT_S)
                continue
            with self._lock:
                self.counts["deliveries.acknowledged"] += 1
            log.info("delivery %s acknowledged: %s", o.delivery_id, st.state.value)
            t = threading.Thread(target=self._follow, args=(o.delivery_id,), name=f"amr-follow-{o.delivery_id}",
                                 daemon=True)
            t.start()
            with self._lock:
                self._followers = [f for f in self._followers if f.is_alive()] + [t]
            return

    def _follow(self, delivery_id: str) -> None:
        """Ask again whenever the job's news stops for `RESEND_S`, until it ends (a JobStatus lost in a
        router restart: the robot agent answers a repeated delivery with the job's current status)."""
        tracker = self.tracker
        if tracker is None:
            return
        t_end = time.monotonic() + self.amr.job_timeout_s
        heard, quiet_since = -1, time.monotonic()
        while not self._stop.wait(0.2) and time.monotonic() < t_end:
            st = tracker.latest.get(delivery_id)
            if st is not None and st.state.terminal:
                return
            n = len(tracker.history.get(delivery_id, []))
            if n != heard:
                heard, quiet_since = n, time.monotonic()
            elif time.monotonic() - quiet_since > RESEND_S:
                log.debug("delivery %s: no news for %.0f s, asking again", delivery_id, RESEND_S)
                quiet_since = time.monotonic()
                try:
                    tracker.resend(delivery_id)
                except Exception as e:  # the bus reconnecting: the next round asks again
                    log.debug("delivery %s: resend failed: %s", delivery_id, e)

    # ------------------------------------------------------------------ station

    def _job_status(self, st: JobStatus) -> None:
        with self._lock:
            self.readiness.job_status(st, time.monotonic())
        self._refresh()

    def _robot_state(self, st: RobotState) -> None:
        with self._lock:
            self.readiness.robot_state(st, time.monotonic())
        self._refresh()

    def _refresh(self, force: bool = False) -> None:
        with self._lock:
            status = self.readiness.status(time.monotonic())
        self.station.update(status, force=force)

    def _station_loop(self) -> None:
        while not self._stop.wait(0.5):
            self._refresh()  # the robot agent going quiet is a change too

    def _publish_retained(self, topic: str, payload: bytes) -> bool:
        if self._stop.is_set():
            return False
        return self.link.publish(topic, payload, qos=1, retain=True)

    def _on_connect(self) -> None:
        self._refresh(force=True)  # a restarted broker has forgotten the retained station message


def run_amr_bridge(config_path: Path | None, *, connect: list[str], tls_dir: Path | None = None,
                   identity: str | None = None) -> int:
    """Serve until SIGINT/SIGTERM; then print the counters as one JSON line on stdout."""
    from schemas.config import load_config
    from schemas.tls import open_bus

    if config_path is None:
        raise ConfigError("pickcell amr-bridge needs --config PATH (a cell config with an [amr] table)")
    cfg = load_config(config_path)
    if cfg.amr is None:
        raise ConfigError(f"config {config_path} has no [amr] table (see docs/vda5050.md)")
    settings = mqtt_settings(cfg.amr, Path(config_path).resolve().parent)
    stop = threading.Event()

    def on_signal(_signum: int, _frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with open_bus(cfg.zenoh, connect=connect, tls_dir=tls_dir, identity=identity) as bus:
            bridge = AmrBridge(cfg, bus, settings=settings)
            bridge.start()
            try:
                stop.wait()
            finally:
                bridge.stop()
            print(json.dumps({"cell_id": cfg.cell.id, "deliveries": bridge.deliveries,  # noqa: T201 - data output
                              "counts": dict(sorted(bridge.counts.items()))}), flush=True)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0
