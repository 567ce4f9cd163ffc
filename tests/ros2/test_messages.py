"""CDR round trips through rosbags' Jazzy typestore, and the frame conversions of the bridge."""

from __future__ import annotations

import numpy as np
import pytest

from agent.ros2 import bridge as B
from agent.ros2 import messages as M
from schemas import frames
from schemas.config import load_config
from schemas.robot import RobotState
from schemas.vision import Detection, DetectionFrame, PixelBox
from tests.conftest import EXAMPLE_CONFIG


def random_T(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return frames.make_T(q, rng.uniform(-2, 2, 3))


def test_quaternion_round_trip_at_any_angle():
    rng = np.random.default_rng(0)
    cases = [np.eye(4), frames.make_T(frames.rot_x(np.pi)), frames.make_T(frames.rot_z(np.pi)),
             frames.make_T(np.diag([1.0, -1.0, -1.0]))] + [random_T(rng) for _ in range(200)]
    for T in cases:
        q = M.quat_xyzw(T[:3, :3])
        assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[3] >= 0
        np.testing.assert_allclose(M.R_from_quat_xyzw(q), T[:3, :3], atol=1e-12)


def test_tf_message_cdr_round_trip():
    rng = np.random.default_rng(1)
    Ts = [random_T(rng) for _ in range(3)]
    cdr = M.tf_message([M.transform_stamped(T, "base", f"f{i}", 1_765_000_000_123_456_789 + i)
                        for i, T in enumerate(Ts)])
    assert cdr[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation, as rmw_zenoh sends it
    msg = M.deserialize(cdr, M.TF_MESSAGE)
    assert [t.child_frame_id for t in msg.transforms] == ["f0", "f1", "f2"]
    assert msg.transforms[1].header.stamp.sec == 1_765_000_000 and msg.transforms[1].header.stamp.nanosec == 123_456_790
    for t, T in zip(msg.transforms, Ts, strict=True):
        assert t.header.frame_id == "base"
        np.testing.assert_allclose(M.T_of_transform(t), T, atol=1e-12)


def test_joint_state_pose_array_and_image_round_trip():
    js = M.deserialize(M.joint_state([0.1, -1.5, 1.5, -1.5, -1.5, 0.2], 5), M.JOINT_STATE)
    assert list(js.name) == list(M.UR_JOINTS) and js.position.tolist() == [0.1, -1.5, 1.5, -1.5, -1.5, 0.2]
    pa = M.deserialize(M.pose_array([frames.make_T(t=[1, 2, 3])], "base", 7), M.POSE_ARRAY)
    assert pa.header.frame_id == "base" and (pa.poses[0].position.x, pa.poses[0].position.z) == (1.0, 3.0)
    img = M.deserialize(M.compressed_image(b"\xff\xd8jpeg\xff\xd9", "cam-1", 9), M.COMPRESSED_IMAGE)
    assert img.format == "jpeg" and bytes(img.data) == b"\xff\xd8jpeg\xff\xd9" and img.header.frame_id == "cam-1"


def test_static_transforms_are_the_configured_ones():
    cfg = load_config(EXAMPLE_CONFIG)
    ts = B.static_transforms(cfg, 1)
    assert [(t.header.frame_id, t.child_frame_id) for t in ts] == [("base", cfg.camera.id), ("base", "workspace")]
    np.testing.assert_allclose(M.T_of_transform(ts[0]), np.asarray(cfg.handeye.T_base_camera), atol=1e-12)


def det(label: str, settled: bool, track: int | None, x: float = 0.0, yaw: float = 0.3) -> Detection:
    return Detection(label=label, position_m=(x, 0.01, 0.66), yaw_rad=yaw, confidence=0.9, settled=settled,
                     pixel_box=PixelBox(u=1, v=1, w=1, h=1, angle_deg=0), track_id=track)


def test_part_frames_settled_only_named_label_track():
    cfg = load_config(EXAMPLE_CONFIG)
    frame = DetectionFrame(cell_id=cfg.cell.id, stamp_ns=1, camera_id="cam-1", seq=1, frame_id="camera",
                           source="t", detections=(det("red-puck", True, 4), det("red-puck", False, 5, 0.05)))
    settled = B.part_frames(frame, cfg, settled_only=True)
    assert [n for n, _ in settled] == ["red-puck_4"]
    T = settled[0][1]
    p_base = frames.transform_point(np.asarray(cfg.handeye.T_base_camera), (0.0, 0.01, 0.66))
    np.testing.assert_allclose(T[:3, 3], p_base, atol=1e-12)
    assert abs(T[2, 2] - 1.0) < 1e-12  # the part's +z is up in base
    assert len(B.part_frames(frame, cfg, settled_only=False)) == 2


def test_tool0_is_the_tcp_less_the_tcp_offset():
    cfg = load_config(EXAMPLE_CONFIG)
    pose = (0.4, -0.1, 0.3, 3.14159, 0.0, 0.0)
    st = RobotState(cell_id=cfg.cell.id, stamp_ns=1, connected=True, tcp_pose_rotvec=pose)
    T = B.T_base_tool0(st, cfg)
    back = T @ frames.pose_to_T(cfg.robot.tcp_offset_pose)
    np.testing.assert_allclose(back, frames.pose_to_T(pose), atol=1e-12)
    assert B.T_base_tool0(RobotState(cell_id="c", stamp_ns=1, connected=False), cfg) is None


@pytest.mark.parametrize("cell", ["cell-1", "line3.cell_2"])
def test_topics_of_any_cell_id_are_valid_ros_names(cell):
    from agent.ros2 import rmw

    for rest in ("detections", "preview/compressed"):
        rmw.check_topic(B.cell_topic(cell, rest))
    assert B.node_name(cell).replace("_", "").isalnum()


def test_cli_refuses_a_bad_domain_id_in_one_line():
    import subprocess

    from tests.conftest import REPO, pickcell_cmd

    r = subprocess.run([*pickcell_cmd(), "ros2", "--config", str(EXAMPLE_CONFIG), "--domain-id", "300"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--domain-id must be 0..232" in r.stderr and "Traceback" not in r.stderr
