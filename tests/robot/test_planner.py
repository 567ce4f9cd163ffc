"""Pure planner: frames, yaw as a direction, grasp orientation, the checks and their reasons."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot import planner
from robot.checks import Pick, Refusal, check_pick
from schemas import frames
from schemas.config import load_config, parse_config
from schemas.vision import Detection, DetectionFrame, PixelBox
from tests.conftest import EXAMPLE_CONFIG

T_BASE_CAMERA = ((1, 0, 0, 0.35), (0, -1, 0, 0), (0, 0, -1, 0.69), (0, 0, 0, 1))


def cfg_with(**pick):
    base = load_config(EXAMPLE_CONFIG).model_dump()
    base["pick"].update(pick)
    return parse_config(base)


def det(x=0.05, y=0.02, z=0.69, yaw=0.0, conf=0.9, settled=True, label="red-puck"):
    return Detection(label=label, position_m=(x, y, z), yaw_rad=yaw, confidence=conf, settled=settled,
                     pixel_box=PixelBox(u=0, v=0, w=1, h=1, angle_deg=0))


def frame(d, stamp_ns=10**18, frame_id="camera"):
    return DetectionFrame(cell_id="cell-1", stamp_ns=stamp_ns, camera_id="cam-1", seq=1, frame_id=frame_id,
                          source="test", detections=(d,))


def test_point_transformed_as_point_and_grasp_lowered():
    cfg = cfg_with(grasp_depth_m=0.01)
    d = det(x=0.05, y=0.02, z=0.69)
    p_base, _ = planner.detection_to_base(d, "camera", cfg.handeye)
    np.testing.assert_allclose(p_base, [0.40, -0.02, 0.0], atol=1e-12)
    plan = planner.plan_grasp(d, frame(d), cfg, (0.3, 0, 0.3, math.pi, 0, 0))
    np.testing.assert_allclose(plan.grasp_pose[:3], [0.40, -0.02, -0.01], atol=1e-12)
    np.testing.assert_allclose(plan.approach_pose[:3], [0.40, -0.02, -0.01 + cfg.pick.approach_height_m], atol=1e-12)
    np.testing.assert_allclose(planner.grasp_point_base_m(d, "camera", cfg), plan.grasp_pose[:3], atol=1e-12)


def test_yaw_is_rotated_as_a_direction_not_added():
    # The camera's y axis points along -y base: a yaw of +30 deg in the camera is -30 deg in the base.
    cfg = load_config(EXAMPLE_CONFIG)
    _, yaw_base = planner.detection_to_base(det(yaw=math.radians(30)), "camera", cfg.handeye)
    assert yaw_base == pytest.approx(math.radians(-30))
    # A rotated camera (about the optical axis by 90 deg) turns the yaw by 90 deg.
    T = np.asarray(T_BASE_CAMERA, float) @ frames.make_T(frames.rot_z(math.pi / 2))
    he = cfg.handeye.model_copy(update={"T_base_camera": tuple(map(tuple, T.tolist()))})
    _, yaw_base = planner.detection_to_base(det(yaw=0.0), "camera", he)
    assert yaw_base == pytest.approx(-math.pi / 2)


def test_workspace_frame_uses_T_base_workspace():
    cfg = load_config(EXAMPLE_CONFIG)
    T = frames.make_T(frames.rot_z(math.pi / 2), [0.2, 0.1, 0.0])
    he = cfg.handeye.model_copy(update={"T_base_workspace": tuple(map(tuple, T.tolist()))})
    p, yaw = planner.detection_to_base(det(x=0.1, y=0.0, z=0.0, yaw=0.1), "workspace", he)
    np.testing.assert_allclose(p, [0.2, 0.2, 0.0], atol=1e-12)
    assert yaw == pytest.approx(0.1 + math.pi / 2)


def test_tool_points_down_and_closes_along_the_width_axis():
    pose = planner.tool_down_pose([0.4, 0.0, 0.0], 0.3)
    R = frames.rotvec_to_R(pose[3:])
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-9)
    np.testing.assert_allclose(R[:, 0], [math.cos(0.3), math.sin(0.3), 0], atol=1e-9)
    assert planner.wrist_yaw_rad(pose) == pytest.approx(0.3)


@pytest.mark.parametrize("part_yaw, wrist, expected", [
    (0.1, 0.0, 0.1),
    (0.1, 3.0, 0.1 + math.pi),            # the equivalent yaw nearest the wrist
    (-1.5, 1.5, -1.5 + math.pi),
    (0.0, -2.9, -math.pi),
])
def test_box_yaw_nearest_the_wrist(part_yaw, wrist, expected):
    got = planner.grasp_tool_yaw_rad(part_yaw, wrist, "box")
    assert got == pytest.approx(expected)
    assert abs(got - wrist) <= math.pi / 2 + 1e-9


def test_cylinder_keeps_the_wrist_yaw():
    assert planner.grasp_tool_yaw_rad(1.0, -0.7, "cylinder") == pytest.approx(-0.7)


@pytest.mark.parametrize("kw, now_offset_s, needle", [
    ({"conf": 0.2}, 0.0, "low confidence"),
    ({"settled": False}, 0.0, "unsettled"),
    ({}, 2.5, "stale detection"),
    ({"x": 0.5}, 0.0, "outside pick zone"),  # base x = 0.85 > 0.6
    ({"z": 0.90}, 0.0, "outside pick zone"),  # base z = -0.21 < -0.05
])
def test_checks_give_a_reason(kw, now_offset_s, needle):
    cfg = load_config(EXAMPLE_CONFIG)
    d = det(**kw)
    f = frame(d)
    got = check_pick(f, None, 0, f.stamp_ns + int(now_offset_s * 1e9), (0.3, 0, 0.3, math.pi, 0, 0), cfg)
    assert isinstance(got, Refusal) and needle in got.reason
    assert got.final == (needle == "outside pick zone")  # the others may change with the next frame


def test_good_detection_passes():
    cfg = load_config(EXAMPLE_CONFIG)
    d = det()
    f = frame(d)
    got = check_pick(f, "red-puck", f.stamp_ns, f.stamp_ns + int(0.1e9), (0.3, 0, 0.3, math.pi, 0, 0), cfg)
    assert isinstance(got, Pick) and got.detection is d
    assert got.plan.grasp_pose == planner.plan_grasp(d, f, cfg, (0.3, 0, 0.3, math.pi, 0, 0)).grasp_pose
    assert check_pick(f, "red-puck", f.stamp_ns + 1, f.stamp_ns, (0.3, 0, 0.3, math.pi, 0, 0), cfg).reason == \
        "no detection of red-puck newer than the delivery"


def test_unknown_label_and_selection():
    cfg = load_config(EXAMPLE_CONFIG)
    d = det(label="blue-thing")
    with pytest.raises(ValueError, match="unknown object"):
        planner.plan_grasp(d, frame(d), cfg, (0.3, 0, 0.3, math.pi, 0, 0))
    a, b = det(conf=0.9, settled=False), det(conf=0.6, settled=True)
    f = DetectionFrame(cell_id="c", stamp_ns=1, camera_id="c", seq=0, frame_id="camera", source="t", detections=(a, b))
    assert planner.select_detection(f, None) is b
    assert planner.select_detection(f, "other") is None


@pytest.mark.parametrize("field, value", [("yaw_rad", math.nan), ("position_m", (math.inf, 0.0, 0.69)),
                                          ("position_m", (0.05, math.nan, 0.69))])
def test_planner_refuses_a_non_finite_detection_on_its_own(field, value):
    """Defence in depth: even a Detection that bypassed the message checks (model_construct) never
    becomes a grasp pose."""
    cfg = load_config(EXAMPLE_CONFIG)
    d = det().model_copy(update={field: value})  # model_copy does not validate
    with pytest.raises(ValueError, match="non-finite"):
        planner.plan_grasp(d, frame(d), cfg, (0.3, 0, 0.3, math.pi, 0, 0))
    got = check_pick(frame(d), None, 0, frame(d).stamp_ns, (0.3, 0, 0.3, math.pi, 0, 0), cfg)
    assert isinstance(got, Refusal) and got.final and "non-finite" in got.reason
