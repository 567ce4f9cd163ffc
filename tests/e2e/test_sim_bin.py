"""`pickcell sim` on the bin cell, end to end as a user runs it: each delivered part lies in a tray
beside 2-5 others (other classes and colours, some touching), the learned detector finds it in the
rendered world, the robot picks it across its narrow side, the mill is loaded."""

import json
import subprocess

import pytest

from tests.conftest import REPO, pickcell_cmd

pytestmark = pytest.mark.integration

MODEL = REPO / "models" / "bin-detector.onnx"


@pytest.mark.skipif(not MODEL.is_file(), reason="models/bin-detector.onnx is not built (pickcell train detector)")
def test_bin_sim_loads_every_delivery_within_1mm(tmp_path):
    r = subprocess.run([*pickcell_cmd(), "-q", "sim", "--config", str(REPO / "config" / "bin.example.toml"),
                        "--deliveries", "2", "--seed", "3", "--json", "--base-host", "127.0.0.151",
                        "--workdir", str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=500)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.returncode == 0, (out, r.stderr[-2000:])
    assert out["deliveries"] == 2 and out["loaded"] == 2
    for job in out["jobs"]:
        assert job["status"] == "loaded"
        assert 2 <= job["tray_parts"] <= 5
        assert job["pick_error_m"] is not None and job["pick_error_m"] <= 0.001, job
