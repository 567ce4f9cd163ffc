"""The agents themselves (`pickcell vision`, `pickcell robot`) on the deploy router: mutual TLS +
ACL, identities from `--tls DIR --identity NAME`."""

from __future__ import annotations

import json
import sqlite3
import subprocess

import pytest

from schemas import keys
from schemas.vision import DetectionFrame
from tests.conftest import EXAMPLE_CONFIG, REPO, pickcell_cmd, stop_process, wait_for
from tests.deploy.conftest import CELL
from tests.deploy.test_security import Inbox, client

pytestmark = pytest.mark.integration


def test_vision_agent_publishes_through_the_tls_router(cell_router, certs):
    d = certs["cell1"]
    proc = subprocess.Popen([*pickcell_cmd(), "vision", "--config", str(EXAMPLE_CONFIG), "--source", "synthetic",
                             "--connect", cell_router, "--tls", str(d), "--identity", "vision"],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        with client(cell_router, d, "robot") as robot:
            frames = Inbox()
            robot.subscribe(keys.detections_key(CELL), DetectionFrame, frames)
            wait_for(lambda: len(frames.ids("seq")) >= 5 or proc.poll() is not None, 30, what="frames over TLS")
            assert proc.poll() is None, proc.stderr.read().decode()[-1500:]
            seqs = frames.ids("seq")
            assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
            assert any(f.detections for f in frames.items)
    finally:
        stop_process(proc)


def test_agent_with_tls_but_no_identity_is_a_one_line_error(certs):
    r = subprocess.run([*pickcell_cmd(), "vision", "--config", str(EXAMPLE_CONFIG), "--tls", str(certs["cell1"]),
                        "--connect", "tls/127.0.0.1:1"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "identity" in r.stderr


def test_robot_agent_acknowledges_a_delivery_through_the_tls_router(cell_router, certs, tmp_path):
    from agent.cell.amr import DeliveryTracker
    from robot.mock_ur.launcher import MockUR

    host = "127.0.0.41"
    cfg = tmp_path / "cell.toml"
    cfg.write_text(EXAMPLE_CONFIG.read_text().replace('host = "127.0.0.1"', f'host = "{host}"'), encoding="utf-8")
    d = certs["cell1"]
    with MockUR(host, config_path=cfg):
        proc = subprocess.Popen([*pickcell_cmd(), "robot", "--config", str(cfg), "--journal", str(tmp_path / "j.sqlite3"),
                                 "--connect", cell_router, "--tls", str(d), "--identity", "robot"],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            with client(cell_router, d, "amr") as amr:
                tracker = DeliveryTracker(amr, CELL)
                st = tracker.deliver("tls-d1", retry_s=0.2, timeout_s=30)
                assert st.delivery_id == "tls-d1" and st.job_id == "job-tls-d1"
                tracker.close()
            # the AMR bridge's CLI, repeating the same delivery: acknowledged with the same job
            r = subprocess.run([*pickcell_cmd(), "deliver", "tls-d1", "--config", str(cfg), "--connect", cell_router,
                                "--tls", str(d), "--identity", "amr", "--timeout-s", "30"],
                               cwd=REPO, capture_output=True, text=True, timeout=60)
            assert r.returncode == 0, r.stderr[-1500:]
            again = json.loads(r.stdout.strip().splitlines()[-1])
            assert again["job_id"] == "job-tls-d1" and again["delivery_id"] == "tls-d1"
            with sqlite3.connect(tmp_path / "j.sqlite3") as db:
                assert db.execute("SELECT COUNT(*) FROM jobs").fetchone()[0] == 1
            assert proc.poll() is None, proc.stderr.read().decode()[-1500:]
        finally:
            stop_process(proc)
