"""The simulated bin cell's tray layouts (agent.cell.tray) against the robot agent's grasp
selection (robot.grasp) and the mock's grasp check (robot.mock_ur.grasp): with exact detections,
the delivered part is always the one chosen, the plan closes across its narrow side, and the mock
holds it; a neighbour pushed into the finger region makes the agent refuse instead."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.cell.tray import Tray
from robot.checks import Pick, Refusal, check_pick
from robot.grasp import GraspChoice, choose_grasp
from robot.mock_ur.grasp import grasp_problem
from schemas import frames as F
from schemas.config import load_config
from schemas.vision import Detection, DetectionFrame, PixelBox
from tests.conftest import REPO

BIN = REPO / "config" / "bin.example.toml"
TCP = (0.3, 0.0, 0.3, math.pi, 0.0, 0.0)


def detection(part, conf=0.9):
    """An exact detection of a tray part (workspace frame, the learned detector's fields)."""
    return Detection(label=part.label, position_m=(part.x_m, part.y_m, part.top_z_m), yaw_rad=part.yaw_rad,
                     confidence=conf, settled=True, pixel_box=PixelBox(u=0, v=0, w=1, h=1, angle_deg=0),
                     width_m=part.length_m, height_m=part.width_m)


def frame(dets):
    return DetectionFrame(cell_id="cell-bin", stamp_ns=10**18, camera_id="cam-bin", seq=1, frame_id="workspace",
                          source="test", detections=tuple(dets))


@pytest.mark.parametrize("label", ["marker", "bar", "puck"])
def test_tray_layouts_leave_a_grasp_the_agent_finds_and_the_mock_holds(label):
    cfg = load_config(BIN)
    tray = Tray(cfg, label)
    for k in range(12):
        layout = tray.layout(np.random.default_rng([99, k]))
        mine = detection(layout.delivered.part, conf=0.6)  # the neighbours score higher: they must not win
        f = frame([mine, *(detection(t.part, conf=0.95) for t in layout.clutter)])
        ch = choose_grasp(f, label, cfg, TCP)
        assert isinstance(ch, GraspChoice) and ch.detection is mine, (k, ch)
        pick = check_pick(f, label, 0, f.stamp_ns, TCP, cfg)
        assert isinstance(pick, Pick), (k, pick)
        d = layout.delivered
        T_base_tcp = F.pose_to_T(pick.plan.grasp_pose)
        assert grasp_problem(F.pose_to_T(d.pose), d.size_m, T_base_tcp, cfg.gripper.max_opening_m) is None
        np.testing.assert_allclose(T_base_tcp[:3, 3], d.pose[:3], atol=1e-9)


def test_a_neighbour_moved_into_the_finger_region_is_refused():
    cfg = load_config(BIN)
    layout = Tray(cfg, "bar").layout(np.random.default_rng(5))
    bar = layout.delivered.part
    # a puck laid against the bar's long side, on its middle: inside the region the fingers sweep
    across = bar.yaw_rad + math.pi / 2
    r = bar.width_m / 2 + 0.020 + 0.005
    puck = detection(bar).model_copy(update={
        "label": "puck", "position_m": (bar.x_m + r * math.cos(across), bar.y_m + r * math.sin(across), 0.015),
        "width_m": 0.040, "height_m": 0.040})
    f = frame([detection(bar), puck])
    got = check_pick(f, "bar", 0, f.stamp_ns, TCP, cfg)
    assert isinstance(got, Refusal) and got.final
    assert got.reason.startswith("no clear grasp: nearest neighbour") and "inside the finger region" in got.reason
