"""Security of the deploy configs on loopback: a real `pickcell router --zenoh-config` with the
rendered cell config (mutual TLS + access control), real zenoh clients with the certificates of
deploy/make-certs.sh."""

from __future__ import annotations

import json
import re
import subprocess
import threading
from pathlib import Path

import pytest
import zenoh

from schemas import keys
from schemas.base import now_ns
from schemas.bus import ZenohBus
from schemas.cell import DeliveryEvent, JobState, JobStatus
from schemas.config import TlsConfig, ZenohConfig, load_config
from schemas.errors import BusError
from schemas.operator import CLEAR_ATTENTION, OperatorReply, OperatorRequest
from schemas.tls import open_bus
from schemas.vision import DetectionFrame
from tests.conftest import EXAMPLE_CONFIG, REPO, pickcell_cmd, wait_for
from tests.deploy.conftest import CELL

pytestmark = pytest.mark.integration


class Inbox:
    """Messages received by one subscriber callback, thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list = []

    def __call__(self, msg) -> None:
        with self._lock:
            self.items.append(msg)

    def ids(self, attr: str) -> list:
        with self._lock:
            return [getattr(m, attr) for m in self.items]


def client(endpoint: str, certs: Path, identity: str) -> ZenohBus:
    return open_bus(ZenohConfig(connect=(endpoint,)), tls_dir=certs, identity=identity, open_timeout_ms=5000)


def delivery(delivery_id: str) -> DeliveryEvent:
    return DeliveryEvent(cell_id=CELL, stamp_ns=1, delivery_id=delivery_id)


def frame(seq: int) -> DetectionFrame:
    return DetectionFrame(cell_id=CELL, stamp_ns=1, camera_id="cam-1", seq=seq, frame_id="camera", source="test")


def job(job_id: str) -> JobStatus:
    return JobStatus(cell_id=CELL, stamp_ns=1, job_id=job_id, delivery_id="d", state=JobState.QUEUED)


def publish_until_received(bus: ZenohBus, key: str, make, inbox: Inbox, attr: str, what: str) -> None:
    """Publish allowed messages until the subscriber gets one (its declaration has reached the
    router): n = 0, 1, 2, ... as ids; returns once any arrived."""
    n = iter(range(1_000_000))

    def sent():
        bus.publish(key, make(next(n)), reliable=True)
        return inbox.items

    wait_for(sent, 15, interval_s=0.05, what=what)


# ----------------------------------------------------------------------------- refused clients


@pytest.mark.parametrize("case", ["no certificate", "rogue CA certificate", "certificate without enable_mtls",
                                  "plain tcp to the tls port"])
def test_client_without_a_valid_certificate_is_refused(cell_router, certs, case):
    ca = str(certs["cell1"] / "ca.pem")
    endpoint = cell_router
    if case == "no certificate":
        tls = TlsConfig(root_ca_certificate=ca)
    elif case == "rogue CA certificate":  # same CN vision.cell-1, signed by another CA
        rogue = certs["rogue"]
        tls = TlsConfig(root_ca_certificate=ca, connect_certificate=str(rogue / "vision.pem"),
                        connect_private_key=str(rogue / "vision.key"))
    elif case == "certificate without enable_mtls":  # a valid cert that is never sent
        tls = TlsConfig(root_ca_certificate=ca, connect_certificate=str(certs["cell1"] / "vision.pem"),
                        connect_private_key=str(certs["cell1"] / "vision.key"), enable_mtls=False)
    else:
        tls, endpoint = None, cell_router.replace("tls/", "tcp/")
    with pytest.raises(BusError, match="cannot open zenoh session"):
        ZenohBus.from_config(ZenohConfig(connect=(endpoint,), tls=tls), open_timeout_ms=300)


def test_valid_identity_connects_and_sees_the_router_cn(cell_router, certs):
    with client(cell_router, certs["cell1"], "monitor") as bus:
        assert [link.auth_identifier for link in bus.session.info.links()] == [f"router.{CELL}"]


# ----------------------------------------------------------------------------- access control


@pytest.mark.parametrize("publisher,anchor_key,make_anchor", [
    ("vision", keys.detections_key(CELL), frame),
    ("robot", keys.job_key(CELL, "anchor"), lambda n: job(f"j{n}")),
])
def test_identity_cannot_publish_a_delivery(cell_router, certs, publisher, anchor_key, make_anchor):
    """The forbidden DeliveryEvent is published first, then an allowed message on the same link,
    priority and congestion control (reliable=True), so the router handles them in that order:
    once the allowed one arrived, the forbidden one would have arrived before it."""
    d = certs["cell1"]
    with client(cell_router, d, "monitor") as mon, client(cell_router, d, publisher) as pub:
        deliveries, anchors = Inbox(), Inbox()
        mon.subscribe(keys.delivery_key(CELL), DeliveryEvent, deliveries)
        attr = "seq" if publisher == "vision" else "job_id"
        mon.subscribe(anchor_key, type(make_anchor(0)), anchors)
        publish_until_received(pub, anchor_key, make_anchor, anchors, attr, "allowed message at the monitor")

        # session.put, not a declared Publisher: the router, not the client's write-side filter,
        # must be what drops it. Same priority and congestion control as publish(reliable=True).
        pub.session.put(keys.delivery_key(CELL), delivery(f"forged-by-{publisher}").model_dump_json(),
                        encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.BLOCK,
                        priority=zenoh.Priority.INTERACTIVE_HIGH)
        after = make_anchor(999_999)
        pub.publish(anchor_key, after, reliable=True)
        wait_for(lambda: getattr(after, attr) in anchors.ids(attr), 10, what="the allowed message after the forged one")
        assert deliveries.ids("delivery_id") == []


def test_amr_bridge_can_publish_a_delivery_to_the_robot(cell_router, certs):
    d = certs["cell1"]
    with client(cell_router, d, "robot") as robot, client(cell_router, d, "amr") as amr:
        got = Inbox()
        robot.subscribe(keys.delivery_key(CELL), DeliveryEvent, got)
        publish_until_received(amr, keys.delivery_key(CELL), lambda n: delivery(f"d{n}"), got, "delivery_id",
                               "delivery at the robot agent")
        assert got.ids("delivery_id")[0].startswith("d")
        assert all(e.cell_id == CELL for e in got.items)


def test_vision_detections_query_and_liveliness_reach_the_robot(cell_router, certs):
    d = certs["cell1"]
    with client(cell_router, d, "robot") as robot, client(cell_router, d, "vision") as vision:
        frames = Inbox()
        robot.subscribe(keys.detections_key(CELL), DetectionFrame, frames)
        publish_until_received(vision, keys.detections_key(CELL), frame, frames, "seq", "detections at the robot")

        vision.queryable(keys.latest_key(CELL), lambda params, payload: frame(42))
        # the queryable's declaration reaches the router asynchronously: ask until it answers
        answers: list[list[int]] = []
        wait_for(lambda: answers.append([f.seq for f in robot.query(keys.latest_key(CELL), DetectionFrame,
                                                                    timeout_s=1.0)]) or answers[-1], 10,
                 what="the vision agent's latest-detections queryable")
        assert answers[-1] == [42]

        token_key = keys.alive_key(CELL, "vision", "cam-1")
        token = vision.liveliness_token(token_key)  # keep the handle: a dropped token is undeclared

        def alive():
            replies = robot.session.liveliness().get(f"pickcell/{CELL}/alive/**", timeout=2.0)
            return [str(r.ok.key_expr) for r in replies if r.ok is not None]

        assert wait_for(alive, 10, interval_s=0.05, what="vision liveliness token at the robot") == [token_key]
        token.undeclare()


def test_a_stream_from_a_declared_publisher_passes_entirely(cell_router, certs):
    """Regression: without egress declare_subscriber for the publisher, zenoh 1.10.2 delivers the
    first sample of a declared Publisher only (its write-side filter never learns the subscriber)."""
    d = certs["cell1"]
    with client(cell_router, d, "robot") as robot, client(cell_router, d, "vision") as vision:
        frames = Inbox()
        robot.subscribe(keys.detections_key(CELL), DetectionFrame, frames)
        publish_until_received(vision, keys.detections_key(CELL), frame, frames, "seq", "detections at the robot")
        stream = list(range(1000, 1030))
        for seq in stream:
            vision.publish(keys.detections_key(CELL), frame(seq), reliable=True)
        wait_for(lambda: set(stream) <= set(frames.ids("seq")), 10, what="all 30 frames of the stream")


def test_robot_job_status_reaches_the_amr_bridge(cell_router, certs):
    d = certs["cell1"]
    with client(cell_router, d, "amr") as amr, client(cell_router, d, "robot") as robot:
        got = Inbox()
        amr.subscribe(keys.jobs_wildcard(CELL), JobStatus, got)
        publish_until_received(robot, keys.job_key(CELL, "j1"), lambda n: job("j1"), got, "job_id", "job at the amr")
        assert got.ids("job_id")[0] == "j1"


def test_zenoh_tls_table_of_the_cell_config_works_end_to_end(cell_router, certs, tmp_path):
    """`[zenoh]` connect = tls/… and `[zenoh.tls]` in the TOML (no CLI flags) are enough."""
    d = certs["cell1"]
    text = EXAMPLE_CONFIG.read_text()
    head = text[: text.index("[zenoh]")]
    toml = head + (f'[zenoh]\nmode = "client"\nconnect = ["{cell_router}"]\n\n[zenoh.tls]\n'
                   f'root_ca_certificate = "{d / "ca.pem"}"\nconnect_certificate = "{d / "vision.pem"}"\n'
                   f'connect_private_key = "{d / "vision.key"}"\n')
    (tmp_path / "cell.toml").write_text(toml)
    cfg = load_config(tmp_path / "cell.toml")
    assert cfg.zenoh.tls is not None and cfg.zenoh.tls.enable_mtls
    with ZenohBus.from_config(cfg.zenoh, open_timeout_ms=5000) as vision, client(cell_router, d, "robot") as robot:
        frames = Inbox()
        robot.subscribe(keys.detections_key(CELL), DetectionFrame, frames)
        publish_until_received(vision, keys.detections_key(CELL), frame, frames, "seq", "detections via [zenoh.tls]")


def test_an_identity_of_another_cell_gets_no_rights(cell_router, certs):
    """robot.cell-2 (same CA, so the TLS handshake succeeds) has no policy on cell-1's router.
    Weaker ordering than the tests above: the forged job and the allowed one come on different
    links, so this can only pass wrongly in a rare race, never fail wrongly."""
    d = certs["cell1"]
    with client(cell_router, certs["cell2"], "robot") as stranger, client(cell_router, d, "amr") as amr, \
            client(cell_router, d, "robot") as robot:
        assert [link.auth_identifier for link in stranger.session.info.links()] == [f"router.{CELL}"]
        jobs = Inbox()
        amr.subscribe(keys.jobs_wildcard(CELL), JobStatus, jobs)
        publish_until_received(robot, keys.job_key(CELL, "sync"), lambda n: job("sync"), jobs, "job_id", "job sync")
        stranger.session.put(keys.job_key(CELL, "forged"), job("forged").model_dump_json(),
                             congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.INTERACTIVE_HIGH)
        robot.publish(keys.job_key(CELL, "after"), job("after"), reliable=True)
        wait_for(lambda: "after" in jobs.ids("job_id"), 10, what="the allowed job after the forged one")
        assert "forged" not in jobs.ids("job_id")


# ----------------------------------------------------------------------------- operator actions


class OperatorAction:
    """A stand-in for the robot agent's operator queryable: records who asked (the request's
    `identity`, which each test client sets to its certificate's role) and replies ok."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.asked: list[OperatorRequest] = []

    def __call__(self, params: str, payload: bytes | None) -> OperatorReply:
        req = OperatorRequest.model_validate_json(payload or b"")
        with self._lock:
            self.asked.append(req)
        return OperatorReply(cell_id=CELL, stamp_ns=now_ns(), action=CLEAR_ATTENTION, ok=True,
                             detail=f"cleared for {req.identity}: {req.note}")

    def who(self) -> list[str]:
        with self._lock:
            return [r.identity for r in self.asked]


def operator_request(identity: str) -> OperatorRequest:
    return OperatorRequest(cell_id=CELL, stamp_ns=now_ns(), identity=identity)


def ask_until_answered(bus: ZenohBus, key: str, identity: str) -> list[OperatorReply]:
    """Query until the robot's queryable declaration has reached the router and it answers."""
    return wait_for(lambda: bus.query(key, OperatorReply, payload=operator_request(identity), timeout_s=1.0), 15,
                    interval_s=0.05, what=f"the operator action answering {identity}")


def router_refusal(log: Path, cn: str, zid: str, key: str) -> list[str]:
    """The router's access-control trace lines that refuse a query of `cn` (session `zid`) on `key`
    at ingress: the rule check for an identity with a policy, or, for a CN without one (another
    cell's), the line applying the default deny to that session."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", log.read_text(errors="replace"))  # zenoh colours its log
    return [line for line in text.splitlines()
            if (f"CertCommonName({cn})" in line and f"is unauthorized to Query (ingress) on {key}" in line)
            or f"{zid} did not match any configured ACL subject. Default permission `Deny`" in line]


def test_only_the_operator_identity_reaches_an_operator_action(traced_cell_router, certs):
    """The robot identity serves operator/clear-attention; operator.cell-1 gets its reply. monitor,
    vision, amr, a second robot session and operator.cell-2 (same CA) send the same query with
    `session.get` (no client-side filtering): the router receives it, refuses it at ingress (its
    trace says so), they get no reply at all (not even an error) and the handler never runs."""
    endpoint, log = traced_cell_router
    d = certs["cell1"]
    key = keys.operator_key(CELL, CLEAR_ATTENTION)
    action = OperatorAction()
    with client(endpoint, d, "robot") as robot:
        robot.queryable(key, action)
        with client(endpoint, d, "operator") as operator:
            (reply,) = ask_until_answered(operator, key, "operator")
            assert reply.ok and reply.action == CLEAR_ATTENTION and reply.detail.startswith("cleared for operator")

        refused = [("monitor", d), ("vision", d), ("amr", d), ("robot", d), ("operator", certs["cell2"])]
        for role, certs_dir in refused:
            cn = f"{role}.{certs_dir.name}"
            with client(endpoint, certs_dir, role) as other:
                replies = list(other.session.get(key, payload=operator_request(role).model_dump_json(), timeout=1.0))
                assert replies == [], f"{cn} got a reply from the operator action"
                assert other.query(key, OperatorReply, payload=operator_request(role), timeout_s=1.0) == []
                zid = str(other.session.zid())
            wait_for(lambda cn=cn, zid=zid: router_refusal(log, cn, zid, key), 5, what=f"the router refusing {cn}'s query")

        with client(endpoint, d, "operator") as operator:  # after every refused query: still only the operator
            (reply,) = ask_until_answered(operator, key, "operator-again")
            assert reply.ok
        assert set(action.who()) == {"operator", "operator-again"}, action.who()


def test_clear_attention_command_over_mutual_tls(traced_cell_router, certs, tmp_path):
    """`pickcell clear-attention --tls DIR --identity operator` gets the robot identity's reply;
    with `--identity monitor` the router drops the query: no reply, exit 2, the handler never ran."""
    endpoint, _ = traced_cell_router
    d = certs["cell1"]
    key = keys.operator_key(CELL, CLEAR_ATTENTION)
    cfg = tmp_path / "cell.toml"
    cfg.write_text(f'[cell]\nid = "{CELL}"\n[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n')
    action = OperatorAction()

    def clear_attention(identity: str, timeout_s: float) -> subprocess.CompletedProcess:
        return subprocess.run([*pickcell_cmd(), "clear-attention", "--config", str(cfg), "--connect", endpoint,
                               "--tls", str(d), "--identity", identity, "--note", "jogged clear",
                               "--timeout-s", str(timeout_s)], cwd=REPO, capture_output=True, text=True, timeout=60)

    with client(endpoint, d, "robot") as robot:
        robot.queryable(key, action)
        with client(endpoint, d, "operator") as operator:
            ask_until_answered(operator, key, "warm-up")  # the declaration has reached the router

        r = clear_attention("operator", 5.0)
        assert r.returncode == 0, r.stderr
        reply = OperatorReply.model_validate(json.loads(r.stdout.strip().splitlines()[-1]))
        assert reply.ok and reply.detail == "cleared for operator: jogged clear"

        r = clear_attention("monitor", 1.0)
        assert r.returncode == 2 and "no robot agent answered" in r.stderr and "Traceback" not in r.stderr
    assert action.who() == ["warm-up", "operator"]
    assert [r.note for r in action.asked] == [None, "jogged clear"]
