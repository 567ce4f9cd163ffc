"""`pickcell sim` end to end, as a user runs it (a child process; the last stdout line is JSON)."""

import json
import subprocess

import numpy as np
import pytest

from agent.cell.sim import Simulation
from tests.conftest import REPO, pickcell_cmd

pytestmark = pytest.mark.integration


def test_sim_three_deliveries_loaded_within_2mm(tmp_path):
    r = subprocess.run([*pickcell_cmd(), "-q", "sim", "--deliveries", "3", "--seed", "7", "--json",
                        "--base-host", "127.0.0.11", "--workdir", str(tmp_path)],
                       cwd=REPO, capture_output=True, text=True, timeout=400)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.returncode == 0, (out, r.stderr[-2000:])
    assert out["deliveries"] == 3 and out["loaded"] == 3 and out["failed"] == 0
    assert len(out["jobs"]) == 3 and len({j["delivery_id"] for j in out["jobs"]}) == 3
    for job in out["jobs"]:
        assert job["status"] == "loaded"
        assert job["pick_error_m"] is not None and job["pick_error_m"] <= 0.002, job
        assert job["cycle_s"] > 0
        # the operator's picture of the pick, kept with the job's record
        import cv2

        pic = tmp_path / "cell-1" / "jobs.sqlite3.pictures" / f"job-{job['delivery_id']}.jpg"
        img = cv2.imread(str(pic))
        assert img is not None and img.shape[:2] == (720, 1280), pic


def test_delivery_poses_reproducible_with_seed():
    a = Simulation(None, deliveries=3, seed=5, cells=2, connect=[])
    b = Simulation(None, deliveries=3, seed=5, cells=2, connect=[])
    c = Simulation(None, deliveries=3, seed=6, cells=2, connect=[])
    poses = [[s.random_pose(np.random.default_rng([s.seed, i])) for i in range(2)] for s in (a, b, c)]
    assert poses[0] == poses[1] and poses[0] != poses[2]
    zone_lo, zone_hi = a.cfg0.sim.delivery_zone_min_m, a.cfg0.sim.delivery_zone_max_m
    for p in poses[0]:
        assert zone_lo[0] <= p[0] <= zone_hi[0] and zone_lo[1] <= p[1] <= zone_hi[1]
    for s in (a, b, c):
        s.stop()


def test_sim_bad_input_is_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim]\ndelivery_zone_min_m = [0.5, 0.1]\ndelivery_zone_max_m = [0.4, 0.2]\n")
    r = subprocess.run([*pickcell_cmd(), "sim", "--config", str(bad)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "delivery_zone_min_m" in r.stderr
    r = subprocess.run([*pickcell_cmd(), "sim", "--cells", "0"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--cells" in r.stderr and "Traceback" not in r.stderr
