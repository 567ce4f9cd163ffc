"""`pickcell calibrate handeye` end to end: the mock moves the held target (the real ur_rtde driver),
a vision stand-in answers `vision/latest` by rendering the target at the mock's true TCP through the
true camera pose and detecting it with the colour detector; the result is gated and written back."""

from __future__ import annotations

import math

import numpy as np
import pytest
import tomlkit

from robot.handeye import run_calibrate_handeye
from schemas import frames, keys
from schemas.base import now_ns
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.config import load_config
from schemas.vision import Detection, DetectionFrame
from tests.conftest import EXAMPLE_CONFIG, free_port

pytestmark = pytest.mark.integration

T_TRUE = frames.make_T(frames.rot_x(math.pi) @ frames.rot_z(0.02) @ frames.rot_x(0.002), [0.348, 0.003, 0.692])


def test_calibrate_handeye_command(tmp_path, router_endpoint, mock_ur_factory, capsys):
    synthetic = pytest.importorskip("agent.vision.camera.synthetic")
    from tests.vision._vision_helpers import detect_camera
    host = "127.0.42.9"
    doc = tomlkit.parse(EXAMPLE_CONFIG.read_text())
    doc["robot"]["host"] = host
    doc["pick"]["detection_timeout_s"] = 3.0
    doc["mock"]["speed_scale"] = 4.0
    path = tmp_path / "cell.toml"
    path.write_text(tomlkit.dumps(doc))
    cfg = load_config(path)
    spec = cfg.objects[0]
    mock = mock_ur_factory(host, config_path=str(path), control_port=free_port(host))
    rng = np.random.default_rng(5)

    def latest(_params: str, _payload: bytes | None) -> DetectionFrame | None:
        tcp = mock.control.world()["tcp_pose"]
        top = frames.transform_point(frames.pose_to_T(tcp), cfg.handeye.target_offset_m)
        obj = synthetic.SceneObject(spec=spec, x_m=top[0], y_m=top[1], base_z_m=top[2] - spec.thickness_m)
        img, _ = synthetic.render_scene(cfg, [obj], T_TRUE, rng, markers=False)
        found = detect_camera(img, cfg)
        if not found:
            return None
        m = found[0]
        return DetectionFrame(cell_id=cfg.cell.id, stamp_ns=now_ns(), camera_id="cam-1", seq=0, frame_id="camera",
                              source="stand-in", detections=(Detection(
                                  label=m.label, position_m=m.position_m, yaw_rad=m.yaw_rad,
                                  confidence=m.confidence, settled=True, pixel_box=m.pixel_box),))

    with ZenohBus(zenoh_config_json(mode="client", connect=[router_endpoint])) as vision:
        vision.queryable(keys.latest_key(cfg.cell.id), latest)
        code = run_calibrate_handeye(path, [router_endpoint], poses=16, holdout=2, settle_s=0.05)
    out = capsys.readouterr().out
    with capsys.disabled():
        print(out)  # the command's residual table
    assert code == 0, out
    assert "rms" in out and "hold" in out
    new = load_config(path)
    assert new.handeye.calibration_status == "passed" and new.handeye.calibration_id.startswith("he-")
    T = np.asarray(new.handeye.T_base_camera)
    assert np.linalg.norm(T[:3, 3] - T_TRUE[:3, 3]) < 0.002
    assert math.degrees(frames.rotation_angle_rad(T[:3, :3], T_TRUE[:3, :3])) < 0.2
    assert new.handeye.residual_rms_m < new.handeye.max_rms_m
    assert "# maps camera-frame points into the base frame" in path.read_text()  # comments kept
