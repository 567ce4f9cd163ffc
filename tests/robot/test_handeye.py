"""Hand-eye solver: noisy correspondences, and end to end through the synthetic camera + detector."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot import handeye
from schemas import frames
from schemas.config import load_config
from tests.conftest import EXAMPLE_CONFIG

# The true camera pose: the design pose (config/cell.example.toml) off by 1.7 deg of yaw, 0.17 deg of
# tilt and a few mm, as after mounting. (The detector's position bias grows with the tilt: at 0.6 deg
# the fit rotates by ~0.17 deg, so the end-to-end test uses a realistic, small tilt.)
T_TRUE = frames.make_T(frames.rot_x(math.pi) @ frames.rot_z(0.03) @ frames.rot_x(0.003), [0.352, -0.004, 0.688])


def rot_err_deg(A, B):
    return math.degrees(frames.rotation_angle_rad(A[:3, :3], B[:3, :3]))


def test_kabsch_exact_and_rejects_degenerate():
    rng = np.random.default_rng(0)
    pc = rng.uniform(-0.2, 0.2, (8, 3)) + [0, 0, 0.6]
    pb = (T_TRUE[:3, :3] @ pc.T).T + T_TRUE[:3, 3]
    np.testing.assert_allclose(handeye.kabsch(pc, pb), T_TRUE, atol=1e-12)
    with pytest.raises(ValueError, match="collinear"):
        line = np.outer(np.linspace(0, 1, 5), [1, 2, 3])
        handeye.kabsch(line, line)
    with pytest.raises(ValueError, match="at least 3"):
        handeye.kabsch(pc[:2], pb[:2])


def test_noisy_pairs_recover_within_1mm_and_0p1deg_with_residuals():
    rng = np.random.default_rng(1)
    poses = handeye.grid_poses((0.25, -0.15, 0.03), (0.45, 0.15, 0.18), 16, z_levels_m=[0.03, 0.18])
    pb = np.array([p[:3] for p in poses])
    pc = (np.linalg.inv(T_TRUE)[:3, :3] @ pb.T).T + np.linalg.inv(T_TRUE)[:3, 3]
    pc_noisy = pc + rng.normal(0, 0.0005, pc.shape)  # 0.5 mm per axis, like the detector's depth noise
    res = handeye.solve(pc_noisy, pb, holdout=2)
    err_mm = 1e3 * np.linalg.norm(res.T_base_camera[:3, 3] - T_TRUE[:3, 3])
    assert err_mm < 1.0 and rot_err_deg(res.T_base_camera, T_TRUE) < 0.1
    assert len(res.residuals_m) == 14 and len(res.holdout_residuals_m) == 2
    assert 0.0002 < res.rms_m < 0.002
    assert res.passes(0.002, 0.005)
    assert not res.passes(0.0001, 0.005)
    assert "rms" in res.report()


def test_yaw_refinement_keeps_solution():
    rng = np.random.default_rng(2)
    poses = handeye.grid_poses((0.25, -0.15, 0.03), (0.45, 0.15, 0.18), 12, z_levels_m=[0.03, 0.18])
    pb = np.array([p[:3] for p in poses])
    T_cb = np.linalg.inv(T_TRUE)
    pc = (T_cb[:3, :3] @ pb.T).T + T_cb[:3, 3] + rng.normal(0, 0.0003, pb.shape)
    yaw_b = rng.uniform(-1, 1, len(pb))
    yaw_c = [frames.direction_to_yaw(frames.transform_direction(T_cb, frames.yaw_to_direction(y))) for y in yaw_b]
    res = handeye.solve(pc, pb, yaw_camera_rad=yaw_c, yaw_base_rad=list(yaw_b + math.pi))  # half-turn ambiguity
    assert rot_err_deg(res.T_base_camera, T_TRUE) < 0.1
    assert max(res.yaw_residuals_rad) < 0.01


def test_end_to_end_synthetic_camera_and_detector():
    """Render the held puck at each TCP position through the true camera pose, detect it, solve."""
    cv2 = pytest.importorskip("cv2")  # noqa: F841
    synthetic = pytest.importorskip("agent.vision.camera.synthetic")
    from tests.vision._vision_helpers import detect_camera
    cfg = load_config(EXAMPLE_CONFIG)
    spec = cfg.objects[0]
    T_table_camera_true = T_TRUE  # the simulated cell's table frame is the base frame
    rng = np.random.default_rng(3)
    lo, hi = cfg.handeye.grid_min_m, cfg.handeye.grid_max_m
    poses = handeye.grid_poses(lo, hi, 27, z_levels_m=[lo[2], (lo[2] + hi[2]) / 2, hi[2]])
    p_cam, p_base = [], []
    for pose in poses:
        top = handeye.target_in_base(pose, cfg.handeye.target_offset_m)
        obj = synthetic.SceneObject(spec=spec, x_m=top[0], y_m=top[1], yaw_rad=0.0,
                                    base_z_m=top[2] - spec.thickness_m)
        img, truth = synthetic.render_scene(cfg, [obj], T_table_camera_true, rng, markers=False)
        found = detect_camera(img, cfg)
        assert found, f"target not detected at {top}"
        p_cam.append(found[0].position_m)
        p_base.append(top)
    res = handeye.solve(p_cam, p_base, holdout=2)
    print(res.report())
    err_mm = 1e3 * np.linalg.norm(res.T_base_camera[:3, 3] - T_TRUE[:3, 3])
    assert err_mm < 1.0, res.report()
    assert rot_err_deg(res.T_base_camera, T_TRUE) < 0.1, res.report()
    assert res.rms_m < 0.002


def test_write_back_keeps_comments(tmp_path):
    path = tmp_path / "cell.toml"
    path.write_text(EXAMPLE_CONFIG.read_text())
    rng = np.random.default_rng(4)
    pb = rng.uniform(-0.2, 0.2, (6, 3))
    pc = (np.linalg.inv(T_TRUE)[:3, :3] @ pb.T).T + np.linalg.inv(T_TRUE)[:3, 3]
    res = handeye.solve(pc, pb)
    handeye.write_handeye(path, res, calibration_id="he-test", passed=True)
    text = path.read_text()
    assert "# maps camera-frame points into the base frame" in text or "# camera 0.69 m above" in text
    cfg = load_config(path)
    np.testing.assert_allclose(np.asarray(cfg.handeye.T_base_camera), T_TRUE, atol=1e-8)
    assert cfg.handeye.calibration_id == "he-test" and cfg.handeye.calibration_status == "passed"
    handeye.write_handeye(path, res, calibration_id="he-bad", passed=False)
    cfg = load_config(path)
    assert cfg.handeye.calibration_status == "failed"
    np.testing.assert_allclose(np.asarray(cfg.handeye.T_base_camera), T_TRUE, atol=1e-8)  # old transform kept


@pytest.mark.parametrize("bad", ["not a rotation", "nan"])
def test_write_back_refuses_an_invalid_transform_and_leaves_the_file(tmp_path, bad):
    from schemas.errors import ConfigError

    path = tmp_path / "cell.toml"
    path.write_text(EXAMPLE_CONFIG.read_text())
    before = path.read_text()
    T = np.eye(4)
    if bad == "nan":
        T[0, 3] = math.nan
    else:
        T[:3, :3] *= 2.0  # a scaled matrix: no rigid transform
    res = handeye.HandEyeResult(T_base_camera=T, residuals_m=[0.0], rms_m=0.0, max_m=0.0)
    with pytest.raises(ConfigError, match="T_base_camera"):
        handeye.write_handeye(path, res, calibration_id="he-bad", passed=True)
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["cell.toml"]  # no temporary file left behind
