"""`pickcell sim --amr vda5050`: the CLI end to end (amr-bridge as its own process, a simulated vehicle)."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.conftest import REPO, pickcell_cmd
from tests.vda5050.helpers import needs_mosquitto, relaxed_fast_config

pytestmark = pytest.mark.integration


@needs_mosquitto
def test_sim_amr_vda5050_loads_every_delivery(tmp_path):
    config = relaxed_fast_config(tmp_path)
    r = subprocess.run([*pickcell_cmd(), "sim", "--config", str(config), "--amr", "vda5050", "--deliveries", "2",
                        "--json", "--base-host", "127.0.13.2", "--workdir", str(tmp_path)],
                       cwd=REPO, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert (out["deliveries"], out["loaded"], out["failed"]) == (2, 2, 0)
    ids = [j["delivery_id"] for j in out["jobs"]]
    assert ids == ["pickcell-sim-amr-cell-1-s0-o1-drop-1", "pickcell-sim-amr-cell-1-s0-o2-drop-2"]
    # the bridge, a separate process, delivered each drop once
    counts = json.loads((tmp_path / "cell-1" / "amr-bridge.out").read_text().strip().splitlines()[-1])["counts"]
    assert counts["drops.deliver"] == 2 and counts["deliveries.acknowledged"] == 2, counts
    assert not any(k.startswith("rejected.") for k in counts), counts
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("args, message", [
    (["--mqtt", "mqtt://127.0.0.1:1883"], "--mqtt needs --amr vda5050"),
    (["--amr", "mir"], "--amr 'mir': the one AMR protocol is vda5050"),
    (["--amr", "vda5050", "--mqtt", "mqtts://127.0.0.1:8883"], "the simulation connects to mqtt://HOST:PORT"),
    (["--amr", "vda5050", "--mqtt", "mqtt://"], "invalid MQTT URL"),
])
def test_sim_amr_bad_flags_are_one_line(args, message):
    r = subprocess.run([*pickcell_cmd(), "sim", "--deliveries", "1", *args], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_amr_bridge_without_amr_table_is_one_line(tmp_path):
    cfg = tmp_path / "cell.toml"
    cfg.write_text('[cell]\nid = "cell-1"\n')
    r = subprocess.run([*pickcell_cmd(), "amr-bridge", "--config", str(cfg)], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "has no [amr] table" in r.stderr and "Traceback" not in r.stderr, r.stderr


@needs_mosquitto
def test_the_stop_watchdog_kills_the_bridges_and_the_broker_too(tmp_path):
    import sys

    from agent.vda5050.broker import Mosquitto
    from agent.vda5050.sim import BridgeChild, VdaSimulation
    from tests.conftest import wait_for

    sim = VdaSimulation(None, deliveries=0, seed=0, cells=1, connect=[], workdir=tmp_path)
    sim.broker = Mosquitto(tmp_path / "mosquitto")
    sim.broker.start()
    sim.bridges["cell-1"] = BridgeChild("amr-bridge cell-1", [sys.executable, "-c", "import time; time.sleep(60)"],
                                        tmp_path / "b.log", tmp_path / "b.out")
    try:
        sim.kill_children()
        wait_for(lambda: not sim.broker.alive() and not sim.bridges["cell-1"].alive(), 10, what="children killed")
    finally:
        sim.bridges["cell-1"].stop()
        sim.broker.stop()
