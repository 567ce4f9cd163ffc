"""The bin cell's tray in `pickcell sim`: layouts (pure), and the mock's world rendered by the
simulated camera (a real mock controller over its control API)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.cell.tray import CLUTTER_RANGE, Tray, finger_regions
from agent.cell.world_camera import MockWorldCamera
from agent.vision.camera.render import polygons_overlap
from agent.vision.camera.scene import MIN_CONTRAST, contrast
from robot.mock_ur.launcher import MockUR
from schemas.config import load_config
from schemas.errors import ArmError
from tests.vision._vision_helpers import REPO

BIN = REPO / "config" / "bin.example.toml"
HOST = "127.0.0.107"


@pytest.fixture(scope="module")
def cfg():
    return load_config(BIN)


def test_layouts_surround_a_free_delivered_part(cfg):
    tray = Tray(cfg, "bar")
    T_ws_base = np.linalg.inv(np.asarray(cfg.handeye.T_base_workspace, float))
    touching = 0
    for i in range(15):
        lay = tray.layout(np.random.default_rng([3, i]))
        mine = lay.delivered
        assert mine.label == "bar" and CLUTTER_RANGE[0] <= len(lay.clutter) <= CLUTTER_RANGE[1]
        assert all(p.label != "bar" for p in lay.clutter)  # the others are of other classes
        # the base-frame pose is the workspace part's top centre mapped by T_base_workspace
        p_ws = T_ws_base @ np.array([*mine.pose[:3], 1.0])
        assert p_ws[:3] == pytest.approx([mine.part.x_m, mine.part.y_m, mine.part.top_z_m], abs=1e-9)
        assert mine.pose[5] == pytest.approx(mine.part.yaw_rad, abs=1e-9)
        assert mine.size_m == (mine.part.length_m, mine.part.width_m, mine.part.height_m)
        regions = finger_regions(mine.part, cfg)
        parts = [mine.part] + [c.part for c in lay.clutter]
        for j, a in enumerate(parts):
            assert contrast(a.body.bgr, cfg.synthetic.table_bgr) >= MIN_CONTRAST
            for b in parts[j + 1:]:
                assert not polygons_overlap(a.footprint_xy(), b.footprint_xy())
        for c in lay.clutter:
            assert not any(polygons_overlap(r, c.part.footprint_xy()) for r in regions)
            grown = c.part.footprint_xy()
            centre = grown.mean(axis=0)
            grown = centre + (grown - centre) * 1.02
            touching += polygons_overlap(grown, mine.part.footprint_xy())
    assert touching >= 2  # the delivered part is dropped against a neighbour now and then


def test_finger_regions_lie_across_the_narrow_side(cfg):
    tray = Tray(cfg, "bar")
    bar = tray.layout(np.random.default_rng(1)).delivered.part
    regions = finger_regions(bar, cfg)
    assert len(regions) == 2
    u = np.array([-math.sin(bar.yaw_rad), math.cos(bar.yaw_rad)])  # the narrow axis
    for r, side in zip(regions, (1.0, -1.0), strict=True):
        off = (r - [bar.x_m, bar.y_m]) @ u
        assert side * off.min() >= bar.width_m / 2 - 1e-9 or side * off.max() <= -bar.width_m / 2 + 1e-9
        assert np.abs(off).max() == pytest.approx(cfg.gripper.max_opening_m / 2 + cfg.gripper.finger_depth_m + 0.002)


@pytest.fixture(scope="module")
def mock(tmp_path_factory):
    with MockUR(HOST, config_path=BIN) as m:
        yield m


def test_the_world_camera_renders_the_trays_looks(cfg, mock):
    lay = Tray(cfg, "bar").layout(np.random.default_rng(9))
    ids = []
    try:
        for j, p in enumerate((lay.delivered, *lay.clutter)):
            w, d, h = p.size_m
            mock.control.place_part(f"t{j}", p.label, p.pose, width_m=w, depth_m=d, thickness_m=h, look=p.look)
            ids.append(f"t{j}")
        world = mock.control.world()
        assert {q["part_id"]: q["look"]["shape"] for q in world["parts"]}["t0"] == "box"
        cam = MockWorldCamera(cfg, HOST, mock.control_port, pace=False)
        try:
            frame = cam.read()
        finally:
            cam.close()
        assert sorted(o.label for o in frame.truth.objects) == sorted(p.label for p in (lay.delivered, *lay.clutter))
        for o, p in zip(frame.truth.objects, (lay.delivered, *lay.clutter), strict=True):
            assert o.position_table_m == pytest.approx((p.part.x_m, p.part.y_m, p.part.top_z_m), abs=1e-6)
            u, v = (int(round(c)) for c in o.pixel_uv)
            seen = frame.image_bgr[v - 1:v + 2, u - 1:u + 2].reshape(-1, 3).mean(axis=0)
            # the top centre shows the part (its colour under the cell's light, not the table's)
            assert contrast(seen, p.part.body.bgr) < 70  # (a rod's centre is its body, the cap is at an end)
            assert contrast(seen, cfg.synthetic.table_bgr) >= 20
        with pytest.raises(ArmError, match="look"):
            mock.control.place_part("bad", "bar", [0.3, 0, 0.01, 0, 0, 0], look={"shape": "sphere", "body_bgr": [1, 2, 3]})
    finally:
        for pid in ids:
            mock.control.remove_part(pid)
