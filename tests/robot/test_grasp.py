"""Grasp selection among several parts (robot.grasp) and its hook in check_pick: clear of the
neighbours, across the narrow side, never wider than the opening, then the most confident."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot import grasp
from robot.checks import Pick, Refusal, check_pick
from schemas import frames
from schemas.config import load_config, parse_config
from schemas.vision import Detection, DetectionFrame, PixelBox
from tests.conftest import REPO

WS_CONFIG = REPO / "config" / "workspace.example.toml"
TCP = (0.2, 0.15, 0.3, math.pi, 0.0, 0.0)  # tool down, closing axis along base +x


def cfg_bin(**gripper):
    base = load_config(WS_CONFIG).model_dump()
    base["objects"] = [
        {"name": "bar", "width_m": 0.060, "height_m": 0.020, "shape": "box", "thickness_m": 0.010,
         "hsv": [[0, 0, 0, 179, 255, 255]]},
        {"name": "puck", "width_m": 0.040, "height_m": 0.040, "thickness_m": 0.015,
         "hsv": [[0, 0, 0, 179, 255, 255]]},
        {"name": "marker", "width_m": 0.125, "height_m": 0.017, "shape": "rod", "thickness_m": 0.017,
         "hsv": [[0, 0, 0, 179, 255, 255]]},
        {"name": "plate", "width_m": 0.100, "height_m": 0.090, "shape": "box", "thickness_m": 0.005,
         "hsv": [[0, 0, 0, 179, 255, 255]]},
    ]
    base["synthetic"]["scene"] = []
    base["gripper"].update(gripper)
    return parse_config(base)


def det(label, x, y, yaw=0.0, conf=0.9, settled=True, width_m=None, height_m=None):
    return Detection(label=label, position_m=(x, y, 0.01), yaw_rad=yaw, confidence=conf, settled=settled,
                     pixel_box=PixelBox(u=0, v=0, w=1, h=1, angle_deg=0), width_m=width_m, height_m=height_m)


def frame(*dets, stamp_ns=10**18):
    return DetectionFrame(cell_id="cell-ws", stamp_ns=stamp_ns, camera_id="cam-ws", seq=1, frame_id="workspace",
                          source="test", detections=dets)


def line_angle(a, b):
    """Angle between two undirected lines, [0, π/2]."""
    return math.asin(min(1.0, abs(math.sin(a - b))))


# ----------------------------------------------------------------------------- geometry


def test_signed_distance_of_polygons_by_hand():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert grasp.signed_distance_polygons(sq, sq + [2.0, 0.0]) == pytest.approx(1.0)
    assert grasp.signed_distance_polygons(sq, sq + [0.75, 0.0]) == pytest.approx(-0.25)
    assert grasp.signed_distance_polygons(sq, sq + [2.0, 2.0]) == pytest.approx(math.sqrt(2))
    assert grasp.signed_distance_point_polygon(np.array([0.5, 0.4]), sq) == pytest.approx(-0.4)
    assert grasp.signed_distance_point_polygon(np.array([0.5, 1.3]), sq) == pytest.approx(0.3)


def test_finger_regions_sweep_from_the_part_to_the_finger_outer_face():
    cfg = cfg_bin()
    part = grasp.footprint(det("bar", 0.0, 0.0), cfg.object("bar"))
    regions = grasp.finger_regions(part, math.pi / 2, cfg.gripper)  # closing along y
    ys = sorted((float(r[:, 1].min()), float(r[:, 1].max())) for r in regions)
    # narrow 20 mm: from 10 mm; max_opening 85 / 2 + finger depth 10 = 52.5 mm
    np.testing.assert_allclose(ys, [(-0.0525, -0.010), (0.010, 0.0525)], atol=1e-12)
    for r in regions:  # finger_width_m 20 mm, centred on the part
        np.testing.assert_allclose([r[:, 0].min(), r[:, 0].max()], [-0.010, 0.010], atol=1e-12)


# ----------------------------------------------------------------------------- the choice


def test_a_lone_bar_is_closed_across_its_narrow_side():
    cfg = cfg_bin()
    d = det("bar", 0.2, 0.15, yaw=0.4)
    ch = grasp.choose_grasp(frame(d), "bar", cfg, TCP)
    assert isinstance(ch, grasp.GraspChoice) and ch.detection is d and ch.clearance_m == math.inf
    assert line_angle(ch.closing_yaw_rad, 0.4 + math.pi / 2) < 1e-12


def test_learned_detection_sizes_are_used():
    # the learned detector: width_m = footprint length (along yaw), height_m = its width
    cfg = cfg_bin()
    d = det("bar", 0.2, 0.15, yaw=0.4, width_m=0.061, height_m=0.0195)
    part = grasp.footprint(d, cfg.object("bar"))
    assert (part.along_m, part.across_m) == (0.061, 0.0195)
    ch = grasp.choose_grasp(frame(d), "bar", cfg, TCP)
    assert line_angle(ch.closing_yaw_rad, 0.4 + math.pi / 2) < 1e-12


def test_rod_closed_across_its_diameter():
    cfg = cfg_bin()
    ch = grasp.choose_grasp(frame(det("marker", 0.2, 0.15, yaw=-1.0)), "marker", cfg, TCP)
    assert line_angle(ch.closing_yaw_rad, -1.0 + math.pi / 2) < 1e-12


def test_neighbour_inside_the_finger_region_gives_the_reason():
    cfg = cfg_bin()
    # bar at the origin, closing along y: the +y finger region is x in ±10 mm, y in 10 … 52.5 mm.
    # A 40 mm puck centred at y = 68.5 mm reaches down to 48.5 mm: 4 mm inside.
    f = frame(det("bar", 0.0, 0.0), det("puck", 0.0, 0.0685))
    got = grasp.choose_grasp(f, "bar", cfg, TCP)
    assert isinstance(got, grasp.NoGrasp) and got.final
    assert got.reason.startswith("no clear grasp: nearest neighbour 4 mm inside the finger region")
    refusal = check_pick(f, "bar", 0, f.stamp_ns, TCP, cfg)
    assert isinstance(refusal, Refusal) and refusal.final
    assert "nearest neighbour 4 mm inside the finger region" in refusal.reason


def test_neighbour_beside_the_fingers_is_clear():
    cfg = cfg_bin()
    # the same puck moved 40 mm along the bar: its centre 30 mm beside the finger, 16 mm beyond its end
    ch = grasp.choose_grasp(frame(det("bar", 0.0, 0.0), det("puck", 0.040, 0.0685)), "bar", cfg, TCP)
    assert isinstance(ch, grasp.GraspChoice)
    assert ch.clearance_m == pytest.approx(math.hypot(0.030, 0.016) - 0.020)


def test_bars_touching_end_to_end_are_pickable_but_side_by_side_are_not():
    cfg = cfg_bin()
    # end to end (gap 0): the fingers close across the 20 mm side, far from the neighbour
    ch = grasp.choose_grasp(frame(det("bar", 0.0, 0.0), det("bar", 0.060, 0.0, conf=0.5)), "bar", cfg, TCP)
    assert isinstance(ch, grasp.GraspChoice) and ch.detection.confidence == 0.9
    assert ch.clearance_m == pytest.approx(0.020)  # finger edge at x = 10 mm, neighbour from x = 30 mm
    # side by side, 5 mm apart: the region spans x ±10, y 10 … 52.5 mm, the neighbour x ±30,
    # y 15 … 35 mm: the shortest way out is 35 − 10 = 25 mm along y (40 mm along x)
    got = grasp.choose_grasp(frame(det("bar", 0.0, 0.0), det("bar", 0.0, 0.025)), "bar", cfg, TCP)
    assert isinstance(got, grasp.NoGrasp)
    assert "nearest neighbour 25 mm inside the finger region" in got.reason
    assert "1 other bar blocked too" in got.reason


def test_the_clear_part_wins_over_the_more_confident_blocked_one():
    cfg = cfg_bin()
    blocked = det("bar", 0.0, 0.0, conf=0.95)
    neighbour = det("puck", 0.0, 0.045)
    clear = det("bar", 0.25, 0.2, conf=0.7)
    ch = grasp.choose_grasp(frame(blocked, neighbour, clear), "bar", cfg, TCP)
    assert ch.detection is clear
    # among clear ones: settled first, then the most confident
    a, b = det("bar", 0.1, 0.1, conf=0.95, settled=False), det("bar", 0.25, 0.2, conf=0.6)
    assert grasp.choose_grasp(frame(a, b), "bar", cfg, TCP).detection is b
    c = det("bar", 0.1, 0.25, conf=0.8)
    assert grasp.choose_grasp(frame(a, b, c), "bar", cfg, TCP).detection is c
    # another label is only a neighbour
    assert grasp.choose_grasp(frame(neighbour), "bar", cfg, TCP) is None


def test_never_a_part_wider_than_the_opening():
    cfg = cfg_bin()
    got = grasp.choose_grasp(frame(det("plate", 0.2, 0.15)), "plate", cfg, TCP)
    assert isinstance(got, grasp.NoGrasp)
    assert "plate is 90 mm across its narrow side, not narrower than [gripper] max_opening_m 85 mm" in got.reason
    wide = cfg_bin(max_opening_m=0.095)
    assert isinstance(grasp.choose_grasp(frame(det("plate", 0.2, 0.15)), "plate", wide, TCP), grasp.GraspChoice)


def test_puck_keeps_the_wrist_when_clear_and_turns_when_not():
    cfg = cfg_bin()
    ch = grasp.choose_grasp(frame(det("puck", 0.2, 0.15)), "puck", cfg, TCP)
    assert ch.closing_yaw_rad is None  # no wrist turn
    # a neighbour on the wrist's closing line (workspace x = base x here): another direction
    f = frame(det("puck", 0.2, 0.15), det("bar", 0.2 + 0.055, 0.15, yaw=math.pi / 2))
    ch = grasp.choose_grasp(f, "puck", cfg, TCP)
    assert isinstance(ch, grasp.GraspChoice) and ch.closing_yaw_rad is not None
    assert ch.clearance_m >= grasp.MIN_CLEARANCE_M
    assert line_angle(ch.closing_yaw_rad, 0.0) > math.radians(30)
    pick = check_pick(f, "puck", 0, f.stamp_ns, TCP, cfg)
    assert isinstance(pick, Pick)
    assert line_angle(pick.plan.tool_yaw_base_rad, ch.closing_yaw_rad) < 1e-9  # T_base_workspace = I


def test_unsettled_blocked_frame_is_not_final():
    cfg = cfg_bin()
    got = grasp.choose_grasp(frame(det("bar", 0.0, 0.0), det("bar", 0.0, 0.025, settled=False)), "bar", cfg, TCP)
    assert isinstance(got, grasp.NoGrasp) and not got.final


# ----------------------------------------------------------------------------- the plan


def test_plan_closes_across_the_bar_in_the_base_frame():
    cfg = cfg_bin()
    T = frames.make_T(frames.rot_z(math.pi / 2), [0.1, -0.2, 0.0])
    base = cfg.model_dump()
    base["handeye"]["T_base_workspace"] = T.tolist()
    cfg = parse_config(base)
    d = det("bar", 0.2, 0.15, yaw=0.3)
    f = frame(d)
    pick = check_pick(f, "bar", 0, f.stamp_ns, TCP, cfg)
    assert isinstance(pick, Pick)
    # the bar's long axis in the base frame: 0.3 + 90°; the closing axis across it: 0.3 + 180°
    assert line_angle(pick.plan.part_yaw_base_rad, 0.3 + math.pi / 2) < 1e-9
    assert line_angle(pick.plan.tool_yaw_base_rad, 0.3) < 1e-9
    R = frames.rotvec_to_R(pick.plan.grasp_pose[3:])
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-9)
    assert line_angle(math.atan2(R[1, 0], R[0, 0]), pick.plan.part_yaw_base_rad) == pytest.approx(math.pi / 2)
