"""`pickcell sim` end to end, as a user runs it (a child process; the last stdout line is JSON)."""

import json
import subprocess
import tomllib

import numpy as np
import pytest

from tests.conftest import FAST_CONFIG, REPO, pickcell_cmd

pytestmark = pytest.mark.integration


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

    cal = tomllib.loads((work / "cell-1" / "cell.toml").read_text())["handeye"]
    T = np.array(cal["T_base_camera"])
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) <= 0.001
    assert math.degrees(F.rotation_angle_rad(T[:3, :3], T_true[:3, :3])) <= 0.1
    assert cal["calibration_status"] == "passed" and cal["residual_rms_m"] < 0.001
