"""Shared by the VDA 5050 tests: spec-shaped messages, a scripted vehicle over real MQTT, certificates."""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import shutil
import threading
import time
from pathlib import Path

import pytest

from agent.vda5050.mqtt import MqttLink, MqttSettings
from agent.vda5050.vehicle import make_state
from schemas import keys
from schemas.bus import Bus
from schemas.cell import DeliveryEvent, JobState, JobStatus
from schemas.robot import RobotState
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

HAVE_MOSQUITTO = bool(shutil.which("mosquitto") or os.path.exists("/usr/sbin/mosquitto"))
needs_mosquitto = pytest.mark.skipif(not HAVE_MOSQUITTO, reason="needs Debian's mosquitto (apt-get install mosquitto)")
STATION = "mill-1-drop"
MANUFACTURER, SERIAL = "Acme", "0001"


def drop(action_id: str, *, station_name: str | None = None, load_type: str | None = "EPAL",
         load_id: str | None = None) -> Action:
    params = [ActionParameter(key="stationType", value="floor")]
    if station_name is not None:
        params.append(ActionParameter(key="stationName", value=station_name))
    if load_type is not None:
        params.append(ActionParameter(key="loadType", value=load_type))
    if load_id is not None:
        params.append(ActionParameter(key="loadId", value=load_id))
    return Action(action_type="drop", action_id=action_id, blocking_type=BlockingType.HARD,
                  action_parameters=tuple(params))


def order(order_id: str, nodes: list[tuple[str, int, bool, tuple[Action, ...]]], *, update: int = 0,
          manufacturer: str = MANUFACTURER, serial: str = SERIAL, header_id: int = 0) -> Order:
    """Nodes as (nodeId, sequenceId, released, actions); edges join consecutive nodes."""
    ns = tuple(Node(node_id=n, sequence_id=s, released=r, actions=a) for n, s, r, a in nodes)
    es = tuple(Edge(edge_id=f"{a.node_id}-{b.node_id}", sequence_id=a.sequence_id + 1, released=a.released and b.released,
                    start_node_id=a.node_id, end_node_id=b.node_id, actions=()) for a, b in zip(ns, ns[1:], strict=False))
    return Order(header_id=header_id, timestamp=utc_timestamp(), version="2.1.0", manufacturer=manufacturer,
                 serial_number=serial, order_id=order_id, order_update_id=update, nodes=ns, edges=es)


def drop_order(order_id: str, action: Action, *, node_id: str = STATION, **kw) -> Order:
    return order(order_id, [("dock", 0, True, ()), (node_id, 2, True, (action,))], **kw)


def action_state(action_id: str, status: str, *, result: str | None = None, action_type: str = "drop") -> ActionState:
    return ActionState(action_id=action_id, action_type=action_type, action_status=ActionStatus(status),
                       result_description=result)


def relaxed_fast_config(directory: Path) -> Path:
    """The fast test cell with the controller watchdog at 1 Hz, as `pickcell sim --cells K` sets it on an
    oversubscribed machine: these tests run a whole cell beside other test workers."""
    import tomlkit

    from tests.conftest import FAST_CONFIG

    doc = tomlkit.parse(FAST_CONFIG.read_text())
    doc["robot"]["watchdog_min_hz"] = 1.0
    path = directory / "cell.toml"
    path.write_text(tomlkit.dumps(doc))
    return path


class ScriptedVehicle:
    """Publishes the order (as master control) and the states a test scripts, on a real broker."""

    def __init__(self, settings: MqttSettings, manufacturer: str = MANUFACTURER, serial: str = SERIAL,
                 interface: str = "uagv") -> None:
        self.manufacturer, self.serial = manufacturer, serial
        self.prefix = f"{interface}/v2/{manufacturer}/{serial}"
        self.link = MqttLink(settings, f"test-vehicle-{manufacturer}-{serial}")
        self.headers = 0
        self.link.start()
        if not self.link.wait_connected(10):
            raise AssertionError("scripted vehicle cannot reach the broker")

    def raw(self, sub: str, payload: bytes | str) -> None:
        if not self.link.publish(f"{self.prefix}/{sub}", payload, qos=1, wait_s=5.0):
            raise AssertionError(f"publish on {sub} failed")

    def send_order(self, o: Order) -> None:
        self.raw("order", o.to_json())

    def send_state(self, order_id: str, *states: ActionState, last_node_id: str = "dock", **kw) -> None:
        self.headers += 1
        st = make_state(self.headers, self.manufacturer, self.serial, order_id=order_id, action_states=states,
                        last_node_id=last_node_id, **kw)
        self.raw("state", st.to_json())

    def stop(self) -> None:
        self.link.stop()


class StationWatcher:
    """A fleet manager's view: every StationStatus received on a station topic, in order."""

    def __init__(self, settings: MqttSettings, topic: str, name: str = "test-fleet") -> None:
        self.topic = topic
        self.seen: list[StationStatus] = []
        self._lock = threading.Lock()
        self.link = MqttLink(settings, name, subscriptions=[(topic, 1)], on_message=self._msg)
        self.link.start()

    def _msg(self, topic: str, payload: bytes) -> None:
        with self._lock:
            self.seen.append(StationStatus.model_validate_json(payload))

    @property
    def last(self) -> StationStatus | None:
        with self._lock:
            return self.seen[-1] if self.seen else None

    def stop(self) -> None:
        self.link.stop()


class StandInRobot:
    """Answers every DeliveryEvent with a JobStatus (queued, then loaded after `job_s`), deduplicating by
    delivery id as the robot agent does, and publishes an idle RobotState at 10 Hz (a simulated rate)."""

    def __init__(self, bus: Bus, cell_id: str, job_s: float = 0.3) -> None:
        self.bus, self.cell_id, self.job_s = bus, cell_id, job_s
        self.events: list[DeliveryEvent] = []
        self.jobs: dict[str, JobStatus] = {}
        self.paused = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._timers: list[threading.Timer] = []
        self._sub = bus.subscribe(keys.delivery_key(cell_id), DeliveryEvent, self._delivery)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _status(self, delivery_id: str, state: JobState) -> JobStatus:
        st = JobStatus(cell_id=self.cell_id, stamp_ns=time.time_ns(), job_id=f"job-{delivery_id}",
                       delivery_id=delivery_id, state=state)
        self.jobs[delivery_id] = st
        self.bus.publish(keys.job_key(self.cell_id, st.job_id), st, reliable=True)
        return st

    def _delivery(self, ev: DeliveryEvent) -> None:
        with self._lock:
            if self._stop.is_set():
                return
            self.events.append(ev)
            known = self.jobs.get(ev.delivery_id)
            if known is not None:
                self.bus.publish(keys.job_key(self.cell_id, known.job_id), known, reliable=True)  # the ack of a repeat
                return
            self._status(ev.delivery_id, JobState.QUEUED)
        t = threading.Timer(self.job_s, self._finish, args=(ev.delivery_id,))
        self._timers.append(t)
        t.start()

    def _finish(self, delivery_id: str) -> None:
        with self._lock:
            if self._stop.is_set():
                return
            self._status(delivery_id, JobState.LOADED)

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            self.bus.publish(keys.robot_state_key(self.cell_id),
                             RobotState(cell_id=self.cell_id, stamp_ns=time.time_ns(), connected=True,
                                        paused=self.paused))

    def delivery_ids(self) -> set[str]:
        with self._lock:
            return {e.delivery_id for e in self.events}

    def close(self) -> None:
        with self._lock:
            self._stop.set()
        for t in self._timers:
            t.cancel()
        self._thread.join(2)
        self._sub.undeclare()


# ----------------------------------------------------------------------------- certificates (cryptography)


def make_tls_files(out: Path, host: str = "127.0.0.1") -> dict[str, Path]:
    """A CA, a broker certificate for `host` (IP SAN) and a client certificate, as PEM files; and a
    second, unrelated CA's client certificate (a stranger the broker must refuse)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> Path:
        path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
        return path

    def write_cert(cert: x509.Certificate, path: Path) -> Path:
        path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        return path

    def ca(cn: str) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(name(cn)).issuer_name(name(cn)).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
                .not_valid_after(now + dt.timedelta(days=2))
                .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                             content_commitment=False, key_encipherment=False, data_encipherment=False,
                                             key_agreement=False, encipher_only=False, decipher_only=False),
                               critical=True)
                .sign(key, hashes.SHA256()))
        return key, cert

    def leaf(cn: str, ca_key, ca_cert, *, server: bool) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
        key = ec.generate_private_key(ec.SECP256R1())
        b = (x509.CertificateBuilder().subject_name(name(cn)).issuer_name(ca_cert.subject)
             .public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=2))
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH if server
                                                   else ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False))
        if server:
            b = b.add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address(host)),
                                                             x509.DNSName("localhost")]), critical=False)
        return key, b.sign(ca_key, hashes.SHA256())

    ca_key, ca_cert = ca("pickcell test CA")
    s_key, s_cert = leaf("broker", ca_key, ca_cert, server=True)
    c_key, c_cert = leaf("amr.cell-1", ca_key, ca_cert, server=False)
    r_key, r_cert = ca("rogue CA")
    x_key, x_cert = leaf("amr.cell-1", r_key, r_cert, server=False)
    return {
        "ca": write_cert(ca_cert, out / "ca.pem"),
        "server_cert": write_cert(s_cert, out / "broker.pem"), "server_key": write_key(s_key, out / "broker.key"),
        "client_cert": write_cert(c_cert, out / "amr.pem"), "client_key": write_key(c_key, out / "amr.key"),
        "rogue_cert": write_cert(x_cert, out / "rogue.pem"), "rogue_key": write_key(x_key, out / "rogue.key"),
    }
