"""`pickcell clear-attention` against a robot agent over a real router: the journaled attention is
cleared by the operator's command, and the agent takes jobs again."""

from __future__ import annotations

import json
import subprocess

import pytest

from robot.arm import SimArm
from robot.journal import Journal
from robot.node import RobotAgent
from schemas import keys
from schemas.base import now_ns
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.cell import DeliveryEvent, JobStatus
from tests.conftest import REPO, pickcell_cmd, wait_for
from tests.robot.test_agent import CELL, make_cfg

pytestmark = pytest.mark.integration


def test_clear_attention_command(tmp_path, router_endpoint):
    cfg = make_cfg(tmp_path)
    cfg_path = tmp_path / "cell.toml"
    cfg_path.write_text(f'[cell]\nid = "{CELL}"\n[zenoh]\nconnect = ["{router_endpoint}"]\n')
    with Journal(cfg.pick.journal_path) as j:
        j.set_flag("attention", "no safe retreat above [0.3, 0, 0.99]: the target is outside the safety limits")
    statuses: list[JobStatus] = []
    with ZenohBus(zenoh_config_json(connect=[router_endpoint])) as bus, Journal(cfg.pick.journal_path) as journal:
        bus.subscribe(keys.jobs_wildcard(CELL), JobStatus, statuses.append)
        agent = RobotAgent(cfg, bus, SimArm(cfg), journal)
        with agent:
            assert agent.attention
            bus.publish(keys.delivery_key(CELL), DeliveryEvent(cell_id=CELL, stamp_ns=now_ns(), delivery_id="d1"),
                        reliable=True)
            wait_for(lambda: any(s.state.terminal for s in statuses), 10, what="d1 answered")
            assert statuses[-1].state.value == "rejected" and statuses[-1].reason.startswith("arm needs attention")
            r = subprocess.run([*pickcell_cmd(), "clear-attention", "--config", str(cfg_path), "--note", "jogged clear",
                                "--timeout-s", "5"], cwd=REPO, capture_output=True, text=True, timeout=60)
            assert r.returncode == 0, r.stderr
            reply = json.loads(r.stdout.strip().splitlines()[-1])
            assert reply["ok"] and "no safe retreat" in reply["detail"]
            assert agent.attention is None
        with Journal(cfg.pick.journal_path) as j:
            assert j.flag("attention") is None  # durably cleared


def test_clear_attention_without_an_agent_is_one_line(tmp_path, router_endpoint):
    cfg_path = tmp_path / "cell.toml"
    cfg_path.write_text(f'[cell]\nid = "{CELL}"\n[zenoh]\nconnect = ["{router_endpoint}"]\n')
    r = subprocess.run([*pickcell_cmd(), "clear-attention", "--config", str(cfg_path), "--timeout-s", "0.5"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no robot agent answered" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
