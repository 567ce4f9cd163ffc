"""The operator actions and history behind the deploy ACL: the real robot agent (SimArm) serving on
a real cell router (mutual TLS, default-deny ACL, access-control trace), asked by real clients
with deploy/make-certs.sh certificates — and by the operator view itself."""

from __future__ import annotations

import subprocess

import pytest
from fastapi.testclient import TestClient

from agent.operator.server import OperatorView
from robot.arm import SimArm
from robot.journal import Journal
from robot.node import RobotAgent
from schemas import keys
from schemas.base import now_ns
from schemas.operator import PAUSE, RESUME, JobHistory, JobsRequest, OperatorReply, OperatorRequest
from tests.conftest import wait_for
from tests.deploy.conftest import CELL
from tests.deploy.test_security import client, router_refusal
from tests.robot.test_agent import make_cfg

pytestmark = pytest.mark.integration
TOKEN = "acl-test-token-0123456789"


@pytest.fixture
def robot_agent(traced_cell_router, certs, tmp_path):
    """The robot agent on the traced cell router with the robot identity."""
    endpoint, log = traced_cell_router
    cfg = make_cfg(tmp_path)
    assert cfg.cell.id == CELL
    bus = client(endpoint, certs["cell1"], "robot")
    journal = Journal(tmp_path / "jobs.sqlite3")
    agent = RobotAgent(cfg, bus, SimArm(cfg), journal)
    agent.start()
    try:
        yield agent, endpoint, log, cfg
    finally:
        agent.stop()
        journal.close()
        bus.close()


def request(identity: str) -> OperatorRequest:
    return OperatorRequest(cell_id=CELL, stamp_ns=now_ns(), identity=identity)


def test_monitor_vision_and_amr_cannot_pause_the_cell(robot_agent, certs):
    agent, endpoint, log, _ = robot_agent
    d = certs["cell1"]
    pause = keys.operator_key(CELL, PAUSE)
    with client(endpoint, d, "operator") as op:  # the operator identity may: the queryable is there
        (reply,) = wait_for(lambda: op.query(pause, OperatorReply, payload=request("operator"), timeout_s=1.0), 15,
                            interval_s=0.05, what="the robot agent's pause answering the operator")
        assert reply.ok and reply.paused is True and agent.pause.paused
        (reply,) = op.query(keys.operator_key(CELL, RESUME), OperatorReply, payload=request("operator"))
        assert reply.ok and not agent.pause.paused

    for role in ("monitor", "vision", "amr"):
        with client(endpoint, d, role) as other:
            # session.get, no client-side filtering: the router itself must drop the query
            replies = list(other.session.get(pause, payload=request(role).model_dump_json(), timeout=1.0))
            assert replies == [], f"{role} got a reply from operator/pause"
            zid = str(other.session.zid())
        cn = f"{role}.{CELL}"
        wait_for(lambda cn=cn, zid=zid: router_refusal(log, cn, zid, pause), 5, what=f"the router refusing {cn}")
        assert not agent.pause.paused, f"{role} paused the cell"
    who = [(e["identity"], e["action"]) for e in agent.journal.operator_log()]
    assert who == [("operator", PAUSE), ("operator", RESUME)]  # nothing from the refused identities


def test_job_history_is_readable_by_operator_and_monitor_only(robot_agent, certs):
    agent, endpoint, log, _ = robot_agent
    d = certs["cell1"]
    key = keys.recent_jobs_key(CELL)
    req = JobsRequest(cell_id=CELL, stamp_ns=now_ns())
    for role in ("operator", "monitor"):
        with client(endpoint, d, role) as c:
            (hist,) = wait_for(lambda c=c: c.query(key, JobHistory, payload=req, timeout_s=1.0), 15, interval_s=0.05,
                               what=f"robot/jobs answering {role}")
            assert hist.cell_id == CELL and hist.jobs == ()
    with client(endpoint, d, "vision") as v:
        assert list(v.session.get(key, payload=req.model_dump_json(), timeout=1.0)) == []
        zid = str(v.session.zid())
    wait_for(lambda: router_refusal(log, f"vision.{CELL}", zid, key), 5, what="the router refusing vision")


@pytest.mark.parametrize("identity, status, paused", [("monitor", 504, False), ("operator", 200, True)])
def test_a_view_with_the_monitor_identity_cannot_pause(robot_agent, certs, identity, status, paused):
    """The page's own path: POST /api/actions/pause with the right bearer token, the view's Zenoh
    session holding the `identity` certificate. The monitor's query never reaches the agent."""
    agent, endpoint, _, cfg = robot_agent
    with client(endpoint, certs["cell1"], identity) as bus:
        ov = OperatorView(cfg, bus, token=TOKEN, reads_need_token=False, identity=identity)
        ov.start()
        try:
            with TestClient(ov.app) as http:
                if identity == "operator":  # the queryable's declaration has reached this client's router
                    wait_for(lambda: bus.query(keys.operator_key(CELL, RESUME), OperatorReply,
                                               payload=request("warm-up"), timeout_s=1.0), 15, what="warm-up")
                r = http.post("/api/actions/pause", headers={"Authorization": f"Bearer {TOKEN}"})
                assert r.status_code == status, r.text
        finally:
            ov.stop()
    assert agent.pause.paused is paused


def test_operator_command_over_mutual_tls_serving_https(robot_agent, certs, tmp_path):
    """`pickcell operator --tls DIR --identity operator --certfile F --keyfile F`: the whole command,
    a Zenoh client with its certificate behind the ACL, serving HTTPS (the router's certificate,
    SAN 127.0.0.1, signed by the cell's CA); a pause with the token pauses the real agent."""
    import httpx

    from tests.conftest import REPO, free_port, pickcell_cmd, port_open, stop_process

    agent, endpoint, _, _ = robot_agent
    d = certs["cell1"]
    cfg = tmp_path / "cell.toml"
    cfg.write_text(f'[cell]\nid = "{CELL}"\n[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n')
    (tmp_path / "token").write_text(TOKEN + "\n")
    port = free_port()
    proc = subprocess.Popen([*pickcell_cmd(), "operator", "--config", str(cfg), "--tls", str(d), "--identity", "operator",
                             "--listen", f"127.0.0.1:{port}", "--token-file", str(tmp_path / "token"),
                             "--certfile", str(d / "router.pem"), "--keyfile", str(d / "router.key")],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: port_open("127.0.0.1", port) or proc.poll() is not None, 30, what="the view's port")
        assert proc.poll() is None, proc.stderr.read()
        with httpx.Client(base_url=f"https://127.0.0.1:{port}", verify=str(d / "ca.pem"), timeout=10) as http:
            wait_for(lambda: http.get("/api/cell").json()["agents"]["robot"], 15, what="the robot agent's token")
            assert http.post("/api/actions/pause").status_code == 401
            r = wait_for(lambda: (r := http.post("/api/actions/pause", headers={"Authorization": f"Bearer {TOKEN}"}))
                         .status_code == 200 and r, 15, what="the pause through the view")
            assert r.json()["paused"] is True and agent.pause.paused
        with pytest.raises(httpx.TransportError):  # HTTPS only: a plain-HTTP request gets no page
            httpx.get(f"http://127.0.0.1:{port}/api/cell", timeout=5).raise_for_status()
    finally:
        stop_process(proc)
    assert "Traceback" not in (proc.stderr.read() or "")
