"""The learned detector: decoding and rotated NMS (pure), targets -> decode round trip, the edge
refinement on rendered scenes (true boxes made coarse, as the network gives them), the model's
checks at start, a frame without markers, and the shipped model through the pipeline."""

from __future__ import annotations

import logging
import math
import subprocess
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from agent.vision.learned.data import PixelBox, targets
from agent.vision.learned.decode import HEAD_CHANNELS, Box, decode, nms, rotated_iou
from agent.vision.learned.rectify import RectifiedGrid
from schemas.config import load_config
from tests.conftest import REPO, pickcell_cmd
from tests.vision._vision_helpers import pipeline_error

BIN_CONFIG = REPO / "config" / "bin.example.toml"
MODEL = REPO / "models" / "bin-detector.onnx"


@pytest.fixture(scope="module")
def cfg():
    return load_config(BIN_CONFIG)


def _edges_only(cfg, **detector):
    """The config without the end check (`[detector] ends_model`): the edge refinement's own result."""
    out = cfg.model_copy(update={"detector": cfg.detector.model_copy(update={"ends_model": None, **detector})})
    out._source_path = cfg._source_path
    return out


def _true_boxes(truth, C: np.ndarray) -> list[Box]:
    """The parts' true boxes as the network sees them on the rectified plane z = 0: each top (a
    rod's axis) pushed out from the camera's foot by its parallax, its size grown with it."""
    boxes = []
    for o in truth.objects:
        h = o.position_table_m[2] / 2 if o.shape == "rod" else o.position_table_m[2]
        k = C[2] / (C[2] - h)
        x, y = o.position_table_m[:2]
        boxes.append(Box(0, 0.9, C[0] + (x - C[0]) * k, C[1] + (y - C[1]) * k, o.length_m * k, o.width_m * k,
                         o.yaw_table_rad))
    return boxes


# ----------------------------------------------------------------------------- pure


def test_rotated_iou_of_known_overlaps():
    a = Box(0, 0.9, 0.1, 0.1, 0.06, 0.02, 0.0)
    assert rotated_iou(a, a) == pytest.approx(1.0, abs=1e-6)
    half = Box(0, 0.9, 0.13, 0.1, 0.06, 0.02, 0.0)  # shifted by half its length: 1/3 IoU
    assert rotated_iou(a, half) == pytest.approx(1 / 3, abs=1e-3)
    cross = Box(0, 0.9, 0.1, 0.1, 0.06, 0.02, math.pi / 2)  # a 20 x 20 mm square in common
    assert rotated_iou(a, cross) == pytest.approx(400 / (2 * 1200 - 400), abs=1e-3)
    far = Box(0, 0.9, 0.3, 0.1, 0.06, 0.02, 0.0)
    assert rotated_iou(a, far) == 0.0


def test_nms_keeps_the_best_of_overlapping_boxes_and_touching_neighbours():
    best = Box(1, 0.9, 0.1, 0.1, 0.06, 0.02, 0.0)
    dup = Box(1, 0.6, 0.101, 0.1, 0.061, 0.02, 0.02)
    other_class_dup = Box(2, 0.5, 0.1, 0.1, 0.04, 0.04, 0.0)
    touching = Box(1, 0.7, 0.1, 0.12, 0.06, 0.02, 0.0)  # side by side, gap 0
    kept = nms([dup, touching, other_class_dup, best], 0.3)
    assert kept == [best, touching]


def test_targets_decode_round_trip(cfg):
    """A network that outputs exactly its training targets decodes to the boxes it was trained on."""
    grid = RectifiedGrid.for_config(cfg, 0.002)
    stride = 4
    oh, ow = grid.height_px // stride, grid.width_px // stride
    boxes = [PixelBox(0, 60.3, 50.7, 62.0, 8.5, 0.7, "rod"), PixelBox(1, 150.2, 120.9, 30.0, 10.0, -1.2, "box"),
             PixelBox(2, 100.0, 140.0, 20.0, 20.0, 0.0, "cylinder"), PixelBox(1, 160.4, 60.1, 30.0, 10.0, 1.5, "box")]
    heat, reg, _ = targets(boxes, 3, oh, ow, stride)
    out = np.concatenate([heat, reg])[None]
    assert out.shape == (1, 3 + HEAD_CHANNELS, oh, ow)
    found = nms(decode(out, grid, stride, 3, 0.5), 0.3)
    assert len(found) == len(boxes)
    for b in boxes:
        x, y = grid.to_workspace(b.col, b.row)
        d = min(found, key=lambda f: math.hypot(f.x_m - x, f.y_m - y))
        assert d.class_index == b.class_index
        assert math.hypot(d.x_m - x, d.y_m - y) < 1e-6
        assert d.length_m == pytest.approx(b.length_px * grid.m_per_px, rel=1e-4)
        assert d.width_m == pytest.approx(b.width_px * grid.m_per_px, rel=1e-4)
        if b.shape != "cylinder":
            assert abs(math.sin(d.yaw_rad - b.yaw_rad)) < 1e-4


def test_grid_pixel_workspace_round_trip(cfg):
    grid = RectifiedGrid.for_config(cfg, 0.002)
    assert grid.width_px % 16 == 0 and grid.height_px % 16 == 0
    x, y = grid.to_workspace(np.array([0.0, 10.5]), np.array([0.0, 20.25]))
    c, r = grid.to_pixel(x, y)
    assert np.allclose(c, [0.0, 10.5]) and np.allclose(r, [0.0, 20.25])
    assert y[1] < y[0]  # rows run towards -y: the table seen from above


# ----------------------------------------------------------------------------- refinement


def test_refinement_measures_each_class_to_a_fraction_of_a_millimetre(cfg):
    """Rendered scenes of the family; each part's true box made coarse (±1.5 mm, ±4 % size, ±1°,
    parallax not removed: as the network sees it) is refined on the image edges."""
    from agent.vision.camera.scene import render_random
    from agent.vision.learned.refine import EdgeSampler, refine
    from agent.vision.workspace import WorkspaceLocator

    loc = WorkspaceLocator(cfg)
    errs: dict[str, list[float]] = {}
    yaw_errs = []
    for i in range(12):  # until every class was seen twice
        if len(errs) == 3 and min(len(v) for v in errs.values()) >= 2:
            break
        rng = np.random.default_rng([4242, i])
        img, truth = render_random(cfg, rng)
        pose = loc.locate(img)
        assert pose is not None
        sp = EdgeSampler(img, pose.T_camera_workspace, cfg.camera.camera_matrix(), cfg.camera.dist_coeffs())
        C = sp.C
        for o in truth.objects:
            h = o.position_table_m[2] / 2 if o.shape == "rod" else o.position_table_m[2]
            k = C[2] / (C[2] - h)
            x, y = o.position_table_m[:2]
            coarse = Box(0, 0.9, C[0] + (x - C[0]) * k + rng.normal(0, 0.0015), C[1] + (y - C[1]) * k + rng.normal(0, 0.0015),
                         o.length_m * k * rng.uniform(0.96, 1.04), o.width_m * k * rng.uniform(0.96, 1.04),
                         o.yaw_table_rad + rng.normal(0, 0.017))
            r = refine(sp, coarse, cfg.object(o.label))
            assert r.refined
            errs.setdefault(o.label, []).append(math.hypot(r.x_m - x, r.y_m - y))
            if o.shape != "cylinder":
                yaw_errs.append(math.asin(min(1.0, abs(math.sin(r.yaw_rad - o.yaw_table_rad)))))
    assert set(errs) == {"marker", "bar", "puck"}
    all_errs = [e for v in errs.values() for e in v]
    assert np.mean(all_errs) < 0.0005 and np.max(all_errs) < 0.0015, errs
    assert np.max(yaw_errs) < math.radians(1.0)


def test_a_long_part_found_far_off_along_its_axis_is_put_back_by_its_long_sides(cfg):
    """The network's centre and length are its least certain outputs: a rod's or a bar's box 15-25 mm
    off along the axis (a cap's boundary or a neighbour's edge is then within the end search) is
    put back on the part by where its long sides run (`_extent`), to within 1.5 mm. (The shipped
    network's boxes that far off score low, 0.4 here: a confident one is within a tenth of the
    length, and a measurement that far from it is measured again near it, `_moved_far`.)"""
    from agent.vision.camera.scene import render_random
    from agent.vision.learned.refine import EdgeSampler, refine
    from agent.vision.workspace import WorkspaceLocator

    loc = WorkspaceLocator(cfg)
    errs = []
    for i in range(40):
        if len(errs) >= 16:
            break
        rng = np.random.default_rng([4343, i])
        img, truth = render_random(cfg, rng, labels=["marker", "bar"])
        pose = loc.locate(img)
        assert pose is not None
        sp = EdgeSampler(img, pose.T_camera_workspace, cfg.camera.camera_matrix(), cfg.camera.dist_coeffs())
        boxes = _true_boxes(truth, sp.C)
        for j, o in enumerate(truth.objects):
            if not o.visible:
                continue
            b = boxes[j]
            off = rng.choice([-1.0, 1.0]) * rng.uniform(0.015, 0.025)
            coarse = Box(0, 0.4, b.x_m + off * math.cos(b.yaw_rad), b.y_m + off * math.sin(b.yaw_rad),
                         b.length_m * rng.uniform(0.96, 1.04), b.width_m, b.yaw_rad + rng.normal(0, 0.01))
            r = refine(sp, coarse, cfg.object(o.label), tuple(boxes[:j] + boxes[j + 1:]))
            assert r.refined
            errs.append(math.hypot(r.x_m - o.position_table_m[0], r.y_m - o.position_table_m[1]))
    assert len(errs) >= 16
    assert max(errs) < 0.0015, [round(e * 1e3, 2) for e in errs]


def test_a_rod_whose_sides_barely_stand_out_stays_near_the_networks_centre(cfg, monkeypatch):
    """Rods of the family whose flanks are shaded to about the table's colour: their long sides
    give no extent (`_extent` returns None), so the ends are searched only WEAK_SPAN_M around the
    network's centre; each such rod is measured within 1 mm. Searched over the whole span
    instead, one is taken tens of mm along its axis."""
    from agent.vision.camera.scene import render_random
    from agent.vision.learned import refine as R
    from agent.vision.workspace import WorkspaceLocator

    loc = WorkspaceLocator(cfg)
    cases = []
    for seed, i in ((11, 45), (12, 6), (18, 0), (20, 42)):  # scenes holding such a rod (two, with these boxes)
        img, truth = render_random(cfg, np.random.default_rng([seed, i]))
        pose = loc.locate(img)
        assert pose is not None
        sp = R.EdgeSampler(img, pose.T_camera_workspace, cfg.camera.camera_matrix(), cfg.camera.dist_coeffs())
        boxes = _true_boxes(truth, sp.C)
        for j, o in enumerate(truth.objects):
            if not o.visible or o.shape != "rod":
                continue
            b, r2 = boxes[j], np.random.default_rng([seed, i, j])
            along, across = r2.normal(0, 0.002), r2.normal(0, 0.0007)
            coarse = Box(0, 0.9, b.x_m + along * math.cos(b.yaw_rad) - across * math.sin(b.yaw_rad),
                         b.y_m + along * math.sin(b.yaw_rad) + across * math.cos(b.yaw_rad),
                         b.length_m * r2.uniform(0.97, 1.03), b.width_m, b.yaw_rad + r2.normal(0, 0.01))
            cases.append((sp, coarse, tuple(boxes[:j] + boxes[j + 1:]), o))

    seen = []
    extent = R._extent
    monkeypatch.setattr(R, "_extent", lambda *a, **k: seen.append(extent(*a, **k)) or seen[-1])

    def weak_errors() -> list[float]:
        out = []
        for sp, coarse, others, o in cases:
            seen.clear()
            r = R.refine(sp, coarse, cfg.object(o.label), others)
            if any(x is None for x in seen):
                out.append(math.hypot(r.x_m - o.position_table_m[0], r.y_m - o.position_table_m[1]))
        return out

    near = weak_errors()
    assert len(near) >= 2 and max(near) < 0.001, [round(e * 1e3, 2) for e in near]
    monkeypatch.setattr(R, "WEAK_SPAN_M", R.END_SPAN_M)
    assert max(weak_errors()) > 0.01


def test_a_rods_end_is_not_taken_at_its_shadows_end(cfg, monkeypatch):
    """Dark caps whose cast shadow runs on past the end (family scenes): the shadow's far edge,
    against the lit table, is stronger than the cap's end against the shadow. A candidate end with
    the table darkened and flat just inside it and the table just past it is a shadow's end
    (`shadows_end`): with that test each rod is within 1 mm; without it, each is 2 mm or more off."""
    from agent.vision.camera.scene import render_random
    from agent.vision.learned import refine as R
    from agent.vision.workspace import WorkspaceLocator

    loc = WorkspaceLocator(cfg)
    cases = []
    for seed, i, label_at in ((14, 17, (0.1247, 0.1175)), (19, 54, (0.1373, 0.0312))):
        img, truth = render_random(cfg, np.random.default_rng([seed, i]))
        pose = loc.locate(img)
        assert pose is not None
        sp = R.EdgeSampler(img, pose.T_camera_workspace, cfg.camera.camera_matrix(), cfg.camera.dist_coeffs())
        boxes = _true_boxes(truth, sp.C)
        j = min(range(len(truth.objects)), key=lambda j: math.dist(truth.objects[j].position_table_m[:2], label_at))
        o, b = truth.objects[j], boxes[j]
        assert o.shape == "rod" and math.dist(o.position_table_m[:2], label_at) < 0.001
        coarse = Box(0, 0.9, b.x_m, b.y_m, b.length_m * 0.98, b.width_m, b.yaw_rad + 0.005)
        cases.append((sp, coarse, tuple(boxes[:j] + boxes[j + 1:]), o))

    def errors() -> list[float]:
        return [math.hypot(r.x_m - o.position_table_m[0], r.y_m - o.position_table_m[1])
                for sp, coarse, others, o in cases for r in [R.refine(sp, coarse, cfg.object(o.label), others)]]

    assert max(errors()) < 0.001, [round(e * 1e3, 2) for e in errors()]
    monkeypatch.setattr(R, "shadows_end", lambda inside, a, b, past: np.zeros(len(inside), bool))
    assert min(errors()) > 0.002, [round(e * 1e3, 2) for e in errors()]


def test_a_long_part_short_of_its_tolerance_against_a_neighbour_is_completed_from_its_free_end():
    from agent.vision.learned.refine import Refined, complete_hidden_end

    seen = Refined(0.10, 0.10, 0.01, 0.0, 0.054, 0.02, 0.0, True)  # 60 mm nominal, 6 mm hidden
    puck_at_plus_end = Box(2, 0.9, 0.10 + 0.027 + 0.019, 0.10, 0.04, 0.04, 0.0)
    puck_at_minus_end = Box(2, 0.9, 0.10 - 0.027 - 0.019, 0.10, 0.04, 0.04, 0.0)
    far = Box(2, 0.9, 0.30, 0.20, 0.04, 0.04, 0.0)
    done = complete_hidden_end(seen, 0.060, (puck_at_plus_end,))
    assert done.length_m == pytest.approx(0.060)
    assert done.x_m == pytest.approx(0.10 + 0.003) and done.y_m == pytest.approx(0.10)  # the minus end stays
    done = complete_hidden_end(seen, 0.060, (puck_at_minus_end, far))
    assert done.x_m == pytest.approx(0.10 - 0.003)
    assert complete_hidden_end(seen, 0.060, (far,)) == seen  # both ends free: as measured
    assert complete_hidden_end(seen, 0.060, (puck_at_plus_end, puck_at_minus_end)) == seen  # both against parts
    full = Refined(0.10, 0.10, 0.01, 0.0, 0.059, 0.02, 0.0, True)
    assert complete_hidden_end(full, 0.060, (puck_at_plus_end,)) == full  # within tolerance: as measured
    short = Refined(0.10, 0.10, 0.01, 0.0, 0.0565, 0.02, 0.0, True)  # a part at the family's short end (-5 %)
    assert complete_hidden_end(short, 0.060, (Box(2, 0.9, 0.10 + 0.02825 + 0.019, 0.10, 0.04, 0.04, 0.0),)) == short


def test_a_cast_shadow_is_the_table_darkened_whatever_its_colour():
    from agent.vision.learned.refine import shadow_like

    for table in ([128, 128, 128], [60, 180, 70], [150, 190, 215], [200, 120, 40]):
        t = np.array(table, float)
        shadows = np.array([t * k for k in (0.35, 0.6, 0.88)]) + np.array([2.0, -2.0, 1.0])  # noise
        assert shadow_like(shadows, t).all(), table
        assert not shadow_like(t[None, :], t)[0]  # the table itself
    grey = np.array([128.0, 128.0, 128.0])
    parts = np.array([[40.0, 160.0, 60.0], [200.0, 60.0, 60.0], [20.0, 20.0, 20.0], [230.0, 230.0, 230.0]])
    assert not shadow_like(parts, grey).any()  # other colours, black (darker than any shadow), white
    green = np.array([60.0, 180.0, 70.0])
    assert not shadow_like(np.array([[70.0, 70.0, 70.0]]), green)[0]  # a grey part on a green table


def test_rods_with_strong_cast_shadows_keep_their_ends_and_sides(cfg, monkeypatch):
    """Low, strong light: each rod's shadow lies alongside it or runs past an end, with edges along
    both sides like the rod's own. Network-like boxes (a few mm off) refined: with the shadow told
    from the part (the table's colour darkened, flat across), at most 3 % of the rods are off by
    more than 2 mm; with that test switched off, more than 5 % and twice as many are (measured:
    2.4 % and 5.9 %; 8 % and more before the size tolerance held some of those ends)."""
    from agent.vision.camera.scene import FamilyRanges, render, sample_scene
    from agent.vision.learned import refine as R
    from agent.vision.workspace import WorkspaceLocator

    loc = WorkspaceLocator(cfg)
    ranges = FamilyRanges(shadow_probability=1.0, shadow=(0.8, 1.0),
                          light_elevation_rad=(math.radians(35.0), math.radians(50.0)))
    cases = []
    for i in range(40):
        rng = np.random.default_rng([777, i])
        scene = sample_scene(cfg, rng, n_parts=int(rng.integers(1, 4)), labels=["marker"], ranges=ranges)
        img, truth = render(cfg, scene, rng)
        pose = loc.locate(img)
        if pose is None:  # a marker in the shadow of a low light (the count below holds the test)
            continue
        sp = R.EdgeSampler(img, pose.T_camera_workspace, cfg.camera.camera_matrix(), cfg.camera.dist_coeffs())
        boxes = _true_boxes(truth, sp.C)
        for j, o in enumerate(truth.objects):
            if not o.visible:
                continue
            b, r2 = boxes[j], np.random.default_rng([778, i, j])
            along, across = r2.normal(0, 0.002), r2.normal(0, 0.0007)
            coarse = Box(0, 0.9, b.x_m + along * math.cos(b.yaw_rad) - across * math.sin(b.yaw_rad),
                         b.y_m + along * math.sin(b.yaw_rad) + across * math.cos(b.yaw_rad),
                         b.length_m * r2.uniform(0.97, 1.03), b.width_m, b.yaw_rad + r2.normal(0, 0.01))
            cases.append((sp, coarse, tuple(boxes[:j] + boxes[j + 1:]), o))

    def share_off() -> float:
        errs = [math.hypot(r.x_m - o.position_table_m[0], r.y_m - o.position_table_m[1])
                for sp, coarse, others, o in cases
                for r in [R.refine(sp, coarse, cfg.object(o.label), others)]]
        return sum(e > 0.002 for e in errs) / len(errs)

    assert len(cases) >= 60
    with_test = share_off()
    assert with_test <= 0.03, with_test
    monkeypatch.setattr(R, "shadow_like", lambda bgr, table: np.zeros(len(bgr), bool))
    without = share_off()
    assert without > 0.05 and without >= 2 * with_test, (with_test, without)


# ----------------------------------------------------------------------------- bad input


def _with_model(tmp_path: Path, model: Path, objects: str | None = None) -> Path:
    text = BIN_CONFIG.read_text().replace('model = "../models/bin-detector.onnx"', f'model = "{model}"')
    if objects is not None:
        text = text.replace('name = "puck"', f'name = "{objects}"')
    p = tmp_path / "cell.toml"
    p.write_text(text)
    return p


def test_missing_or_corrupt_model_is_an_error_at_start(tmp_path):
    assert "file not found" in pipeline_error(_with_model(tmp_path, tmp_path / "nope.onnx"))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07this is not a protobuf" * 50)
    assert "not a readable ONNX model" in pipeline_error(_with_model(tmp_path, bad))


def test_relative_model_path_is_relative_to_the_config(tmp_path):
    (tmp_path / "sub").mkdir()
    text = BIN_CONFIG.read_text().replace('model = "../models/bin-detector.onnx"', 'model = "sub/m.onnx"')
    p = tmp_path / "cell.toml"
    p.write_text(text)
    assert str(tmp_path / "sub" / "m.onnx") in pipeline_error(p)


@pytest.mark.skipif(not MODEL.is_file(), reason="no shipped model (pickcell train detector makes it)")
def test_class_mismatch_and_wrong_input_size_are_errors_at_start(tmp_path):
    msg = pipeline_error(_with_model(tmp_path, MODEL, objects="washer"))
    assert "classes" in msg and "washer" in msg
    text = _with_model(tmp_path, MODEL).read_text().replace("x_m = 0.4", "x_m = 0.5")  # a wider workspace
    p = tmp_path / "wide.toml"
    p.write_text(text)
    msg = pipeline_error(p)
    assert "takes input" in msg and "retrain" in msg


@pytest.mark.skipif(not MODEL.is_file(), reason="no shipped model (pickcell train detector makes it)")
def test_cli_with_a_bad_model_exits_2_with_one_line(tmp_path):
    import cv2

    img = tmp_path / "x.png"
    cv2.imwrite(str(img), np.full((720, 1280, 3), 128, np.uint8))
    cfg = _with_model(tmp_path, MODEL, objects="washer")
    r = subprocess.run([*pickcell_cmd(), "detect", str(img), "--config", str(cfg), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.strip().splitlines() if ln]
    assert len(lines) == 1 and "classes" in lines[0] and "Traceback" not in r.stderr
    assert r.stdout == ""


@pytest.mark.skipif(not MODEL.is_file(), reason="no shipped model (pickcell train detector makes it)")
def test_image_without_markers_gives_no_detections_and_a_logged_reason(cfg, caplog):
    from agent.vision.camera.base import Frame
    from agent.vision.pipeline import Pipeline

    pipe = Pipeline(cfg)
    blank = np.full((720, 1280, 3), 90, np.uint8)
    with caplog.at_level(logging.WARNING):
        msg = pipe.process(Frame(image_bgr=blank, seq=1, stamp_ns=1, source="test"))
        msg2 = pipe.process(Frame(image_bgr=blank, seq=2, stamp_ns=2, source="test"))
    assert msg.detections == () and msg2.detections == ()
    reasons = [r for r in caplog.records if "markers" in r.getMessage()]
    assert len(reasons) == 1  # once per change, not once per frame


# ----------------------------------------------------------------------------- the shipped model


@pytest.mark.skipif(not MODEL.is_file(), reason="no shipped model (pickcell train detector makes it)")
def test_shipped_model_finds_and_measures_every_part(cfg):
    from agent.vision.camera.base import Frame
    from agent.vision.camera.scene import render_random
    from agent.vision.pipeline import Pipeline

    assert MODEL.stat().st_size <= 10 * 1024 * 1024
    pipe = Pipeline(cfg)
    n_truth = n_found = 0
    for i in range(3):
        img, truth = render_random(cfg, np.random.default_rng([777, i]))
        pipe.reset()
        msg = pipe.process(Frame(image_bgr=img, seq=i, stamp_ns=i + 1, source="test"))
        assert msg.frame_id == "workspace"
        for o in truth.objects:
            n_truth += 1
            near = [d for d in msg.detections if d.label == o.label
                    and math.hypot(d.position_m[0] - o.position_table_m[0], d.position_m[1] - o.position_table_m[1]) < 0.002]
            if near:
                n_found += 1
                d = near[0]
                assert d.width_m == pytest.approx(o.length_m, rel=0.06)
                assert d.height_m == pytest.approx(o.width_m, rel=0.12)
                assert d.position_m[2] == pytest.approx(o.position_table_m[2], abs=0.002)
                if o.shape != "cylinder":
                    assert abs(math.sin(d.yaw_rad - o.yaw_table_rad)) < math.sin(math.radians(1.5))
        assert len(msg.detections) <= len(truth.objects) + 1
    assert n_found >= n_truth - 1, (n_found, n_truth)


def test_a_rods_silhouettes_do_not_pair_across_the_table_or_a_shadow(cfg, monkeypatch):
    """The shipped network's box on a family scene where a neighbour's edge, paired with an edge on
    the table, out-scores a rod's silhouettes: a pair whose inside is the table's colour or its
    shadow loses evidence (`_table_between`), and the rod is within 1 mm (over 3 mm off without)."""
    from agent.vision.camera.scene import render_random
    from agent.vision.learned import refine as R
    from agent.vision.learned.detector import LearnedDetector
    from agent.vision.workspace import WorkspaceLocator

    det = LearnedDetector(_edges_only(cfg, min_score=0.3), WorkspaceLocator(cfg))

    def error_at(seed: int, i: int, at: tuple[float, float]) -> float:
        img, truth = render_random(cfg, np.random.default_rng([seed, i]))
        o = min(truth.objects, key=lambda o: math.dist(o.position_table_m[:2], at))
        assert o.shape == "rod" and math.dist(o.position_table_m[:2], at) < 0.001
        det.reset()  # the same frame again is otherwise not measured again
        found = [d for d in det.measure(img) if d.label == o.label]
        return min(math.dist(d.position_m[:2], o.position_table_m[:2]) for d in found)

    paired = (15, 2, (0.2079, 0.1813))  # a rod among three lying side by side
    assert error_at(*paired) < 0.001
    monkeypatch.setattr(R, "FILL_WEIGHT", 0.0)
    assert error_at(*paired) > 0.003


def test_a_black_rod_is_not_moved_off_itself_onto_the_table_beside_it(cfg, monkeypatch):
    """A black rod on a grey table: its middle is the table darkened and flat, like a shadow, so it
    is looked for one diameter aside (`_off_the_shadow`). A measurement there that runs along the
    rod's flank is not flat across either, but its middle is the table's colour: not taken (and
    taken if that colour test is switched off)."""
    from agent.vision.camera.scene import render_random
    from agent.vision.learned import refine as R
    from agent.vision.workspace import WorkspaceLocator

    img, truth = render_random(cfg, np.random.default_rng([12, 46]))  # such a rod
    pose = WorkspaceLocator(cfg).locate(img)
    sp = R.EdgeSampler(img, pose.T_camera_workspace, cfg.camera.camera_matrix(), cfg.camera.dist_coeffs())
    o = min(truth.objects, key=lambda o: math.dist(o.position_table_m[:2], (0.3095, 0.1446)))
    spec = cfg.object(o.label)
    on = R.Refined(o.position_table_m[0], o.position_table_m[1], o.width_m, o.yaw_table_rad, o.length_m, o.width_m,
                   0.0, True)
    v = np.array([-math.sin(o.yaw_table_rad), math.cos(o.yaw_table_rad)])

    def aside(sp_, cx, cy, yaw, *args, **kw):  # the measurement one diameter aside: along the flank
        p = np.array([on.x_m, on.y_m]) + 0.75 * np.sign((np.array([cx, cy]) - [on.x_m, on.y_m]) @ v) * on.width_m * v
        return R.Refined(float(p[0]), float(p[1]), on.z_m, on.yaw_rad, on.length_m, on.width_m, 0.0, True)

    monkeypatch.setattr(R, "refine_rod", aside)
    assert R._off_the_shadow(sp, on, spec, on.x_m, on.y_m, on.yaw_rad, on.width_m) is on
    looks = R._middle_looks
    monkeypatch.setattr(R, "_middle_looks", lambda sp_, out, beside: looks(sp_, out, beside)._replace(table=0.0))
    assert R._off_the_shadow(sp, on, spec, on.x_m, on.y_m, on.yaw_rad, on.width_m) is not on


@pytest.fixture(scope="module")
def shipped(cfg):
    """The learned detector with the shipped model, at the cell's min_score, its edges alone
    (without the end check, which tests/vision/test_ends.py tests)."""
    from agent.vision.learned.detector import LearnedDetector
    from agent.vision.workspace import WorkspaceLocator

    return LearnedDetector(_edges_only(cfg), WorkspaceLocator(cfg))


def _error_at(cfg, det, seed: int, i: int, label: str, at: tuple[float, float]) -> float:
    """The shipped detector on family scene (seed, i): how far its nearest measurement of the part
    of `label` lying at `at` (workspace m) is from the part's truth (m)."""
    from agent.vision.camera.scene import render_random

    img, truth = render_random(cfg, np.random.default_rng([seed, i]))
    o = min((o for o in truth.objects if o.label == label), key=lambda o: math.dist(o.position_table_m[:2], at))
    assert math.dist(o.position_table_m[:2], at) < 0.001
    det.reset()  # the same frame again is otherwise not measured again
    found = [d for d in det.measure(img) if d.label == label]
    return min(math.dist(d.position_m[:2], o.position_table_m[:2]) for d in found)


def test_a_shadows_fall_off_at_its_edges_counts_as_shadow():
    """`_grown_dark`: darkened and flat across is a shadow; beside a run of 3 such samples, up to 2
    more that are only darkened are too (the shadow's edges); a lone flat sample does not grow."""
    from agent.vision.learned.refine import _grown_dark

    shadow = np.array([0, 1, 1, 1, 1, 1, 1, 1, 0, 1, 1, 0], bool)
    flat = np.array([0, 0, 1, 1, 1, 0, 0, 0, 0, 1, 0, 0], bool)
    assert _grown_dark(shadow, flat).astype(int).tolist() == [0, 1, 1, 1, 1, 1, 1, 0, 0, 1, 0, 0]
    assert not _grown_dark(np.zeros(5, bool), np.ones(5, bool)).any()


def test_a_rod_is_not_lengthened_into_its_shadow_where_the_shadow_falls_off(cfg, shipped, monkeypatch):
    """A rod whose shadow runs on past its dark cap, its sides' edges strongest where the shadow's
    edges fall off onto the table (not flat across there): within 1 mm; counting only the flat
    samples as shadow, more than 2 mm off (measured: 7.6 mm)."""
    from agent.vision.learned import refine as R

    case = (14, 28, "marker", (0.2821, 0.2027))
    assert _error_at(cfg, shipped, *case) < 0.001
    monkeypatch.setattr(R, "_grown_dark", lambda shadow, flat, **kw: shadow & flat)
    assert _error_at(cfg, shipped, *case) > 0.002


def test_a_rod_measured_on_or_half_on_its_shadow_is_found_beside_it(cfg, shipped, monkeypatch):
    """Two rods whose network boxes sit across rod and shadow: one measured on the shadow, whose
    rod lies half a diameter aside; one measured half on it (its middle and one side's line
    darkened). Both within 1 mm; without looking half a diameter aside and towards the lit side,
    both more than 5 mm off (measured: 10.2 and 8.1 mm)."""
    from agent.vision.learned import refine as R

    cases = [(16, 37, "marker", (0.1702, 0.1690)), (16, 34, "marker", (0.2195, 0.2276))]
    assert all(_error_at(cfg, shipped, *c) < 0.001 for c in cases)
    monkeypatch.setattr(R, "OFF_SHADOW_STEPS", (1.0,))
    monkeypatch.setattr(R, "HALF_SHADOW_MIDDLE", 2.0)
    assert all(_error_at(cfg, shipped, *c) > 0.005 for c in cases)


def test_a_rods_extent_does_not_run_onto_the_part_its_end_touches(cfg, shipped, monkeypatch):
    """A rod whose end touches another rod's side (a T): the samples on the other's confident box
    count as bare table, and the rod is within 1 mm; without, its extent runs across the other rod
    and it is more than 3 mm off (measured: 5.2 mm)."""
    from agent.vision.learned import refine as R

    case = (15, 53, "marker", (0.1489, 0.1676))
    assert _error_at(cfg, shipped, *case) < 0.001
    monkeypatch.setattr(R, "OTHER_MIN_SCORE", 2.0)
    assert _error_at(cfg, shipped, *case) > 0.003


def test_a_faint_box_does_not_block_a_rods_extent(cfg):
    """`_on_others`: a point on another confident box is that part's; not on a box below
    OTHER_MIN_SCORE, nor on one that holds the part's own centre (a second box of it)."""
    from agent.vision.camera.scene import render_random
    from agent.vision.learned.refine import OTHER_MIN_SCORE, EdgeSampler, _on_others
    from agent.vision.workspace import WorkspaceLocator

    img, _ = render_random(cfg, np.random.default_rng([12, 0]))
    pose = WorkspaceLocator(cfg).locate(img)
    sp = EdgeSampler(img, pose.T_camera_workspace, cfg.camera.camera_matrix(), cfg.camera.dist_coeffs())
    pts = np.array([[0.20, 0.15], [0.30, 0.15]])
    own = np.array([0.10, 0.15])  # on the plane z = 0, the rectified plane itself: no parallax
    box = Box(1, OTHER_MIN_SCORE, 0.30, 0.15, 0.06, 0.02, 0.0)
    assert _on_others(sp, pts, 0.0, (box,), own).tolist() == [False, True]
    faint = Box(1, OTHER_MIN_SCORE - 0.01, 0.30, 0.15, 0.06, 0.02, 0.0)
    assert not _on_others(sp, pts, 0.0, (faint,), own).any()
    twin = Box(0, 0.9, 0.15, 0.15, 0.125, 0.017, 0.0)  # holds the part's own centre
    assert not _on_others(sp, pts, 0.0, (twin,), own).any()


def test_a_rods_end_is_not_taken_one_disc_too_far_out(cfg, shipped, monkeypatch):
    """Rods whose end disc faces the camera, lit like their top (the disc's top edge hardly shows):
    a candidate end one disc further out has the table where its disc would be and is not taken.
    Three such rods within 0.5 mm; without the check, the last two more than 1 mm off (measured 1.7
    and 1.3 mm; the first is now also held by the re-measure of a turned rod)."""
    from agent.vision.learned import refine as R

    cases = [(15, 2, "marker", (0.1693, 0.1877)), (15, 44, "marker", (0.1313, 0.2035)),
             (13, 15, "marker", (0.1111, 0.1393))]
    assert all(_error_at(cfg, shipped, *c) < 0.0005 for c in cases)
    monkeypatch.setattr(R, "_no_disc", lambda faces, *a: np.zeros_like(faces))
    assert all(_error_at(cfg, shipped, *c) > 0.001 for c in cases[1:])


def test_a_long_part_moved_far_from_a_confident_box_is_measured_again_near_it(cfg, shipped, monkeypatch):
    """Two rods and a bar whose measurement, led by a shadow or a dark body, moved along the axis
    more than a tenth of the length from a confident network box: measured again near the box,
    within 1 mm; without that, the second rod and the bar more than 10 mm off (measured: 16.5 and
    11.2 mm). The first rod (33.6 mm off without it when the rule came) is now measured right on
    its own, and the bar is now held by its over-long extent being set aside too
    (`BAR_EXTENT_IN_TOL`): without both, 17.7 mm off."""
    from agent.vision.learned import refine as R

    cases = [(22, 80, "marker", (0.1408, 0.0734)), (22, 92, "marker", (0.0638, 0.1324)),
             (21, 60, "bar", (0.0799, 0.1646))]
    assert all(_error_at(cfg, shipped, *c) < 0.001 for c in cases)
    monkeypatch.setattr(R, "MOVE_MAX", 10.0)
    assert _error_at(cfg, shipped, *cases[2]) < 0.001
    monkeypatch.setattr(R, "BAR_EXTENT_IN_TOL", False)
    assert all(_error_at(cfg, shipped, *c) > 0.010 for c in cases[1:])


def test_a_bars_extent_keeps_its_top_colour_closely(cfg, shipped, monkeypatch):
    """A bar's extent counts a sample only where the middle line keeps the bar's colour within
    EXTENT_COLOUR_TOL (35 grey levels), which its shadow past an end does not: two bars within
    0.5 mm; at 45 levels each more than 1 mm off (measured: 1.06 and 1.18 mm)."""
    from agent.vision.learned import refine as R

    cases = [(11, 46, "bar", (0.3559, 0.0907)), (14, 49, "bar", (0.2773, 0.2006))]
    assert all(_error_at(cfg, shipped, *c) < 0.0005 for c in cases)
    monkeypatch.setattr(R, "EXTENT_COLOUR_TOL", 45.0)
    assert all(_error_at(cfg, shipped, *c) > 0.001 for c in cases)


def test_a_rods_extent_stops_where_its_middle_is_the_bare_table(cfg, shipped, monkeypatch):
    """A pale rod on a dark table whose end lies between two pucks: past the end, each side line
    crosses a puck's rim, so both sides show edges there; the middle line between them is the bare
    table (its colour, flat across), which is not the rod. Within 0.5 mm; without that test, more
    than 5 mm off (measured: 6.5 mm, the rod lengthened 13 mm to the pucks)."""
    from agent.vision.learned import refine as R

    case = (24, 48, "marker", (0.0675, 0.1385))
    assert _error_at(cfg, shipped, *case) < 0.0005
    monkeypatch.setattr(R, "ROD_TABLE_MIDDLE", False)
    assert _error_at(cfg, shipped, *case) > 0.005


def test_a_rod_whose_body_looks_like_a_shadow_still_knows_the_table(cfg, shipped, monkeypatch):
    """A black rod with a light cap on a grey table: its body is the table's colour darkened, so
    colour cannot tell its shadow from it; the table's colour still tells the bare table and the
    cap, whose shaded flank is as dark as the table (its sides only just stand out). Within
    0.5 mm; without the table's colour there, more than 2 mm off (measured: 3.7 mm, the cap left
    out; the rod it came from, 9.4 mm off then, is now held by the size tolerance)."""
    from agent.vision.learned import refine as R

    case = (26, 71, "marker", (0.3313, 0.0720))
    assert _error_at(cfg, shipped, *case) < 0.0005
    monkeypatch.setattr(R, "ROD_TABLE_ALWAYS", False)
    assert _error_at(cfg, shipped, *case) > 0.002


def test_a_faint_cap_clipped_at_white_counts_in_its_rods_extent(cfg, shipped, monkeypatch):
    """White caps on light tables (beige, pale grey), clipped at white where lit: the cap's lit
    side shows no edge and its middle looks flat across towards that side, so it would not count
    as a faint cap. A middle clipped at white counts as shaded across: within 0.5 and 2 mm;
    without that, more than 3 mm off (measured: 8.6 and 3.6 mm, the caps left out). The rule came
    from a third rod (seed 26, scene 86), now held by the size tolerance; removed as without
    effect on the development scenes, it broke these two, on scenes not looked at until then."""
    from agent.vision.learned import refine as R

    cases = [(34, 0, "marker", (0.2752, 0.1983)), (34, 92, "marker", (0.1243, 0.2193))]
    assert _error_at(cfg, shipped, *cases[0]) < 0.0005
    assert _error_at(cfg, shipped, *cases[1]) < 0.002
    monkeypatch.setattr(R, "FAINT_CLIPPED", False)
    assert all(_error_at(cfg, shipped, *c) > 0.003 for c in cases)


def test_a_rod_whose_cap_is_in_its_extent_is_not_lengthened_into_its_shadow(cfg, shipped, monkeypatch):
    """Rods whose extent holds both their colours (body and cap, one at each end): a darkened run
    past either end cannot be more of the cap, so it is not searched for an end. Two rods within
    0.5 mm; searching the run (a shadow taken for a dark cap), each more than 2 mm off (measured:
    3.3 and 3.2 mm, lengthened 5-6 mm into their shadows; a third the rule came from is now held
    by the size tolerance)."""
    from agent.vision.learned import refine as R

    cases = [(24, 78, "marker", (0.1972, 0.1015)), (22, 49, "marker", (0.1495, 0.1101))]
    assert all(_error_at(cfg, shipped, *c) < 0.0005 for c in cases)
    monkeypatch.setattr(R, "TWO_COLOURS", False)
    assert all(_error_at(cfg, shipped, *c) > 0.002 for c in cases)


def test_a_bar_is_not_lengthened_into_its_shadow_past_its_extent(cfg, shipped, monkeypatch):
    """Dark and coloured bars whose shadow (or end face) lies past an end: the colour-checked refit
    from the extent took the shadow's edge, stronger than the top's, and came out 5-6 mm longer
    than where both long sides run. Their free ends put back at the extent's where the stretch
    between is not the top's colour: within 0.5 mm; without that, more than 2 mm off (measured:
    3.2, 2.2 and 3.0 mm). A white bar whose low-contrast end the extent missed keeps the refit's
    end (the stretch is the top's colour): within 0.5 mm, and more than 1 mm off when its colour
    is not asked (measured: 1.2 mm)."""
    from agent.vision.learned import refine as R

    cases = [(21, 21, "bar", (0.0902, 0.2709)), (27, 20, "bar", (0.2914, 0.2386)),
             (20, 28, "bar", (0.1879, 0.1591))]
    white = (20, 34, "bar", (0.0574, 0.2126))
    assert all(_error_at(cfg, shipped, *c) < 0.0005 for c in cases + [white])
    monkeypatch.setattr(R, "BAR_TOP_TOL", (-1.0, 0.0))
    assert _error_at(cfg, shipped, *white) > 0.001
    monkeypatch.setattr(R, "BAR_KEEP_EXTENT", False)
    monkeypatch.setattr(R, "BAR_OFF_CHECK", False)  # (it holds the first too: its top is off its colour)
    assert all(_error_at(cfg, shipped, *c) > 0.002 for c in cases)


def test_a_rods_length_is_searched_within_the_familys_tolerance(cfg, shipped, monkeypatch):
    """Each part is within 5 % of its nominal size: a rod's extent and ends are searched within that
    and half a millimetre more. A white rod whose end touches a bar's shadow, and a rod whose extent
    ran on at one end: within 1 mm and 0.5 mm; searched within 6 % (the tolerance before), each
    more than 2 mm off (measured: 5.8 mm, lengthened 12 mm into the shadow; 2.5 mm)."""
    from agent.vision.learned import refine as R

    cases = [(22, 11, "marker", (0.0889, 0.1977)), (26, 17, "marker", (0.2725, 0.1739))]
    assert _error_at(cfg, shipped, *cases[0]) < 0.001
    assert _error_at(cfg, shipped, *cases[1]) < 0.0005
    monkeypatch.setattr(R, "SIZE_TOL", 0.06)
    monkeypatch.setattr(R, "LENGTH_MARGIN_M", 0.0)
    assert all(_error_at(cfg, shipped, *c) > 0.002 for c in cases)


def test_a_rod_with_a_faint_cap_is_searched_past_its_short_extent(cfg, monkeypatch):
    """A rod whose light cap on a light table barely shows: its sides run along less than the
    shortest rod (`Extent.short`), so its ends are searched beyond that extent, and it is within
    1 mm; with the extent's ends held, more than 3 mm off (measured: 7.6 mm)."""
    import dataclasses

    from agent.vision.camera.parts import Material
    from agent.vision.camera.scene import render, sample_scene
    from agent.vision.learned import refine as R
    from agent.vision.workspace import WorkspaceLocator

    rng = np.random.default_rng([777, 5])
    scene = sample_scene(cfg, rng, 1, ["marker"])
    t = 200 + rng.uniform(0, 20)
    table = (t, t + rng.uniform(-5, 5), t + rng.uniform(-5, 5))
    cap = tuple(float(np.clip(c - rng.uniform(35, 50), 0, 255)) for c in table)
    rod = dataclasses.replace(scene.parts[0], body=Material((60.0, 60.0, 170.0)), cap=Material(cap), cap_fraction=0.33)
    scene = dataclasses.replace(scene, parts=(rod,), table=dataclasses.replace(scene.table, bgr=table))
    img, truth = render(cfg, scene, rng)
    pose = WorkspaceLocator(cfg).locate(img)
    sp = R.EdgeSampler(img, pose.T_camera_workspace, cfg.camera.camera_matrix(), cfg.camera.dist_coeffs())
    box, o = _true_boxes(truth, sp.C)[0], truth.objects[0]
    shorts = []
    extent = R._extent

    def seen(*a, **kw):
        out = extent(*a, **kw)
        shorts.append(out is not None and out.short)
        return out

    def error() -> float:
        r = R.refine(sp, box, cfg.object("marker"))
        return math.dist((r.x_m, r.y_m), o.position_table_m[:2])

    monkeypatch.setattr(R, "_extent", seen)
    assert error() < 0.001 and shorts == [True]
    monkeypatch.setattr(R, "_extent", lambda *a, **kw: dataclasses.replace(extent(*a, **kw), short=False))
    assert error() > 0.003


def test_vision_agent_with_a_missing_model_exits_2_before_the_bus(tmp_path):
    """No router runs here: the model's error comes first, at start, as one line."""
    cfg = _with_model(tmp_path, tmp_path / "missing.onnx")
    r = subprocess.run([*pickcell_cmd(), "vision", "--config", str(cfg), "--connect", "tcp/127.0.0.1:9",
                        "--max-frames", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "file not found" in r.stderr and "Traceback" not in r.stderr


def test_unchanged_sees_through_noise_but_not_a_moved_part():
    import cv2

    from agent.vision.learned.detector import unchanged

    rng = np.random.default_rng(5)
    base = cv2.GaussianBlur(rng.uniform(60, 200, (176, 224, 3)).astype(np.float32), (0, 0), 3)
    base[80:90, 100:130] = 40  # a dark bar (5 x 15 px at 2 mm/px)

    def noisy(img):  # the camera's σ 3 after the rectification's area averaging (about 2.6 px a side)
        return np.clip(img + rng.normal(0, 3 / 2.6, img.shape), 0, 255).astype(np.uint8)

    assert unchanged(noisy(base), noisy(base))
    moved = base.copy()
    moved[80:90, 100:130] = base[80:90, 100:130] * 0 + cv2.GaussianBlur(base, (0, 0), 3)[80:90, 100:130]
    moved[81:91, 101:131] = 40  # the bar moved by one pixel (2 mm) down and right
    assert not unchanged(noisy(base), noisy(moved))


def test_a_bar_turned_onto_its_own_shadow_is_fitted_again_near_its_box(cfg, shipped, monkeypatch):
    """A black bar on a grey table whose cast shadow, all the direct light blocked (the family's
    darkest), is nearly as dark as the bar: the first fit turned 8° from the network's box onto
    the shadow (3.9 mm and 12° off). A first fit turned further than the network's error is fitted
    again near its box, and the refit, whose top is one colour, is kept: within 1 mm and 1.5°."""
    import dataclasses

    from agent.vision.camera.render import render
    from agent.vision.camera.scene import sample_scene
    from agent.vision.learned import refine as R

    rng = np.random.default_rng([48, 96])
    scene = sample_scene(cfg, rng)
    scene = dataclasses.replace(scene, light=dataclasses.replace(scene.light, shadow=1.0))
    img, truth = render(cfg, scene, rng)
    o = min((o for o in truth.objects if o.label == "bar"), key=lambda o: math.dist(o.position_table_m[:2], (0.0443, 0.1842)))
    assert math.dist(o.position_table_m[:2], (0.0443, 0.1842)) < 0.001

    def measured():
        shipped.reset()
        d = min((d for d in shipped.measure(img) if d.label == "bar"),
                key=lambda d: math.dist(d.position_m[:2], o.position_table_m[:2]))
        turned = math.degrees(abs(math.asin(math.sin(d.yaw_rad - o.yaw_table_rad))))
        return math.dist(d.position_m[:2], o.position_table_m[:2]), turned

    err_m, turned_deg = measured()
    assert err_m < 0.001 and turned_deg < 1.5
    monkeypatch.setattr(R, "BAR_TURN_MAX_RAD", math.inf)
    monkeypatch.setattr(R, "BAR_OFF_CHECK", False)  # (it holds it too: the turned fit's top is off its colour)
    err_m, turned_deg = measured()
    assert err_m > 0.003 and turned_deg > 8.0


def test_a_bars_extent_longer_than_any_part_is_not_used(cfg, shipped, monkeypatch):
    """A black bar on a dark table, the image darkened (255·(x/255)^1.8, as another camera's tone
    curve): its cast shadow past an end is as dark as the bar, so where both long sides run goes on
    into the shadow, 66 mm for a 62.6 mm bar, longer than any bar of the family. Such an extent is
    not used and the first fit stands: within 1 mm; used, the bar is refitted along it, more than
    3 mm off (measured: 7.4 mm)."""
    from agent.vision.camera.scene import render_random
    from agent.vision.learned import refine as R

    img, truth = render_random(cfg, np.random.default_rng([48, 79]))
    img = np.clip(255.0 * (img / 255.0) ** 1.8 + 0.5, 0, 255).astype(np.uint8)
    at = (0.2538, 0.2578)
    o = min((o for o in truth.objects if o.label == "bar"), key=lambda o: math.dist(o.position_table_m[:2], at))
    assert math.dist(o.position_table_m[:2], at) < 0.001

    def error_m():
        shipped.reset()
        return min(math.dist(d.position_m[:2], o.position_table_m[:2]) for d in shipped.measure(img) if d.label == "bar")

    assert error_m() < 0.001
    monkeypatch.setattr(R, "BAR_EXTENT_IN_TOL", False)
    assert error_m() > 0.003


def test_a_bars_end_taken_at_its_end_faces_foot_is_moved_in(cfg, shipped, monkeypatch):
    """A bar's end facing the camera, its end face (3.7 mm wide in the top's plane) lit like its
    top: the top's end edge does not show and the face's foot was taken for the end, the bar 3.6 mm
    long and 2 mm off. Past the end is the table, not the top's colour shaded: the end is moved in
    by the face's width, within 0.5 mm; without the check, more than 1.5 mm off (measured: 1.99)."""
    from agent.vision.learned import refine as R

    error_m = partial(_error_at, cfg, shipped, 23, 56, "bar", (0.3044, 0.2450))

    assert error_m() < 0.0005
    monkeypatch.setattr(R, "BAR_FOOT_CHECK", False)
    assert error_m() > 0.0015


def test_a_bars_end_face_of_its_own_colour_shaded_is_not_taken_for_the_table(cfg, shipped, monkeypatch):
    """A grey bar on a darker grey table, its end face facing the camera in shade: the face's foot
    does not show against the table's shadow, so the image there has one edge, as a foot taken for
    the end has. The colour just past the end is the top's scaled (an end face of its colour), so
    the end is left, within 0.5 mm; taken for the table, the end is moved in by 3.2 mm, more than
    1.2 mm off (measured: 1.45)."""
    from agent.vision.learned import refine as R

    error_m = partial(_error_at, cfg, shipped, 36, 95, "bar", (0.3110, 0.1986))

    assert error_m() < 0.0005
    monkeypatch.setattr(R, "WALL_SHADE_TOL", (-1.0, 0.0))
    assert error_m() > 0.0012


def test_a_bars_first_fit_with_its_top_off_its_colour_is_fitted_again_near_its_box(cfg, shipped, monkeypatch):
    """A light grey bar on a white table, its shadow along one side: the first fit's pair of long
    sides moved 3.8 mm across, one onto the edge of the shadow, its turn within the network's
    error. A share of its top off the top's colour has it fitted again near the
    network's box, where its top is one colour: within 1 mm; without the check, more than 3 mm off
    (measured: 3.91)."""
    from agent.vision.learned import refine as R

    error_m = partial(_error_at, cfg, shipped, 38, 9, "bar", (0.1753, 0.2032))

    assert error_m() < 0.001
    monkeypatch.setattr(R, "BAR_OFF_CHECK", False)
    assert error_m() > 0.003


def test_a_bars_extent_at_the_shortest_length_does_not_move_its_first_fit(cfg, shipped, monkeypatch):
    """A white bar on a beige table, one end in a puck's shadow: where both long sides run with the
    top's colour stops at the shadow, at the shortest length searched, and moving the first fit
    (of the family's length) along it put the bar 1.24 mm off. Such an extent holds the sides, not
    the ends: within 0.5 mm; used, more than 1 mm off."""
    from agent.vision.learned import refine as R

    error_m = partial(_error_at, cfg, shipped, 30, 6, "bar", (0.2239, 0.0824))

    assert error_m() < 0.0005
    monkeypatch.setattr(R, "BAR_SHORT_EXTENT", False)
    assert error_m() > 0.001


def test_a_rods_end_one_disc_too_far_out_on_a_dark_table_is_not_taken(cfg, shipped, monkeypatch):
    """A magenta rod on a black table, an end facing the camera: a candidate one disc too far out
    has its top edge on the real disc's bottom edge and the table where its disc would be. The
    table there is darker than the rod, so the old test (a disc lit at least as the top) let it
    by, and the rod came out 4 mm long and 2.2 mm off. The black there is darker than a quarter of
    the rod's magenta, darker than its disc can be in shade (the ambient light reaches it): not a
    disc, and the end is the real one, within 0.5 mm; without that, more than 1.5 mm off."""
    from agent.vision.learned import refine as R

    error_m = partial(_error_at, cfg, shipped, 11, 7, "marker", (0.0810, 0.1485))
    assert error_m() < 0.0005
    monkeypatch.setattr(R, "ROD_DISC_SHADE", False)
    assert error_m() > 0.0015
