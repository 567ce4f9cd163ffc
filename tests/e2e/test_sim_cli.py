"""`pickcell sim` end to end, as a user runs it (a child process; the last stdout line is JSON)."""

import json
import subprocess
import tomllib

import numpy as np
import pytest

from agent.cell.sim import Simulation
from tests.conftest import FAST_CONFIG, REPO, pickcell_cmd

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


def test_sim_calibrate_recovers_the_true_camera_pose_and_loads(tmp_path):
    """The configured T_base_camera is off by 5.4 mm and 0.67° (an imperfect calibration);
    `--calibrate` runs the hand-eye calibration in the simulation first and the job loads."""
    import math

    import tomlkit

    from schemas import frames as F

    doc = tomlkit.parse(FAST_CONFIG.read_text())
    T_true = np.array(doc["synthetic"]["T_table_camera"], float)
    T_err = F.make_T(F.rot_z(math.radians(0.6)) @ F.rot_x(math.radians(0.3)), [0.004, -0.003, 0.002])
    doc["handeye"]["T_base_camera"] = [[float(v) for v in row] for row in T_err @ T_true]
    cfg = tmp_path / "off.toml"
    cfg.write_text(tomlkit.dumps(doc))
    work = tmp_path / "work"
    r = subprocess.run([*pickcell_cmd(), "-q", "sim", "--config", str(cfg), "--deliveries", "1", "--calibrate", "--json",
                        "--base-host", "127.0.0.12", "--workdir", str(work)],
                       cwd=REPO, capture_output=True, text=True, timeout=500)
    assert r.returncode == 0 and r.stdout.strip(), (r.stdout[-2000:], r.stderr[-3000:])
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["loaded"] == 1 and out["jobs"][0]["pick_error_m"] <= 0.002
    import tomllib

    cal = tomllib.loads((work / "cell-1" / "cell.toml").read_text())["handeye"]
    T = np.array(cal["T_base_camera"])
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) <= 0.001
    assert math.degrees(F.rotation_angle_rad(T[:3, :3], T_true[:3, :3])) <= 0.1
    assert cal["calibration_status"] == "passed" and cal["residual_rms_m"] < 0.001


def test_sim_four_cells_through_one_router(tmp_path):
    r = subprocess.run([*pickcell_cmd(), "-q", "sim", "--config", str(FAST_CONFIG), "--deliveries", "1", "--cells", "4",
                        "--json",
                        "--base-host", "127.0.0.13", "--workdir", str(tmp_path)],
                       cwd=REPO, capture_output=True, text=True, timeout=500)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.returncode == 0, (out, r.stderr[-2000:])
    assert out["deliveries"] == 4 and out["loaded"] == 4
    assert sorted(j["cell_id"] for j in out["jobs"]) == ["cell-1-1", "cell-1-2", "cell-1-3", "cell-1-4"]
    assert all(j["pick_error_m"] <= 0.002 for j in out["jobs"])
    hosts = sorted(tomllib.loads((tmp_path / c / "cell.toml").read_text())["robot"]["host"]
                   for c in ("cell-1-1", "cell-1-2", "cell-1-3", "cell-1-4"))
    assert hosts == ["127.0.0.13", "127.0.0.14", "127.0.0.15", "127.0.0.16"]
