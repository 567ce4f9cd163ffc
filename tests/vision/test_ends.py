"""The end check of the learned detector (`agent.vision.learned.ends`): its pose arithmetic
(pure), the shipped model's predictions on rendered scenes no training used, the parts it puts
back that the edges alone measure millimetres off, and its checks at start."""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from agent.vision.learned.ends import ALONG_TOL_M, EndsModel, agrees, moved_by
from agent.vision.learned.refine import Refined
from schemas.config import load_config
from tests.conftest import REPO, pickcell_cmd
from tests.vision._vision_helpers import pipeline_error

BIN_CONFIG = REPO / "config" / "bin.example.toml"
ENDS = REPO / "models" / "bin-ends.onnx"
DETECTOR = REPO / "models" / "bin-detector.onnx"
needs_models = pytest.mark.skipif(not (ENDS.is_file() and DETECTOR.is_file()),
                                  reason="no shipped models (pickcell train detector / pickcell train ends make them)")


@pytest.fixture(scope="module")
def cfg():
    return load_config(BIN_CONFIG)


def _without_ends(cfg):
    out = cfg.model_copy(update={"detector": cfg.detector.model_copy(update={"ends_model": None})})
    out._source_path = cfg._source_path
    return out


# ----------------------------------------------------------------------------- pure


def test_a_prediction_moves_each_end_along_and_the_axis_across():
    r = Refined(0.2, 0.1, 0.017, 0.0, 0.120, 0.017, 0.0, True)
    # + end 5 mm further out, − end 3 mm further in (−3 outwards); axis 2 mm towards +y at the + end
    # (its across axis is +v) and at the − end (whose across axis is −v: −2 there)
    m = moved_by(r, np.array([[0.005, 0.002], [-0.003, -0.002]]))
    assert m.length_m == pytest.approx(0.122, abs=1e-9)
    assert m.x_m == pytest.approx(0.2 + (0.065 - 0.057) / 2, abs=1e-9)
    assert m.y_m == pytest.approx(0.102, abs=1e-9) and m.yaw_rad == pytest.approx(0.0, abs=1e-9)
    turned = moved_by(r, np.array([[0.0, 0.003], [0.0, 0.003]]))  # + end up, − end down: turned
    assert turned.yaw_rad == pytest.approx(math.atan2(0.006, 0.120), abs=1e-9)
    assert (turned.x_m, turned.y_m) == pytest.approx((0.2, 0.1), abs=1e-9)


def test_agreement_is_within_the_tolerances_at_both_ends():
    assert agrees(np.array([[0.002, 0.0015], [-0.002, -0.0015]]))
    assert not agrees(np.array([[ALONG_TOL_M + 1e-4, 0.0], [0.0, 0.0]]))
    assert not agrees(np.array([[0.0, 0.0], [0.0, -0.0021]]))


def test_only_rods_are_checked_and_an_unrefined_box_is_left_alone(cfg):
    """A bar, a puck, or a rod whose edges failed (the network's box reported) go back as they
    came, the model not asked (`CHECKED_SHAPES`)."""
    from agent.vision.learned.ends import CropGeometry, EndsCheck

    class Unasked:
        classes = ["marker", "bar"]
        geometry = {"marker": CropGeometry.of(cfg.object("marker")), "bar": CropGeometry.of(cfg.object("bar"))}

        def predict(self, crops, class_index):
            raise AssertionError("the model was asked")

    check = EndsCheck(Unasked())  # type: ignore[arg-type]
    bar = Refined(0.2, 0.1, 0.01, 0.3, 0.060, 0.020, 0.0, True)
    puck = Refined(0.1, 0.1, 0.015, 0.0, 0.040, 0.040, 0.0, True)
    rod_unrefined = Refined(0.2, 0.2, 0.017, 0.1, 0.125, 0.017, float("nan"), False)
    assert check.check(None, bar, cfg.object("bar")) is bar
    assert check.check(None, puck, cfg.object("puck")) is puck
    assert check.check(None, rod_unrefined, cfg.object("marker")) is rod_unrefined
    assert check.checked == 0


def test_a_model_that_gives_non_finite_offsets_leaves_the_measurement_alone(cfg):
    """A model giving NaN (a corrupt weight), infinity, or an end a metre away (off any crop): the
    rod's edge measurement goes back unchanged, never a pose with such a number in it."""
    from agent.vision.camera.scene import render_random
    from agent.vision.learned.ends import CropGeometry, EndsCheck
    from agent.vision.learned.refine import EdgeSampler

    for i in range(10):  # the first scene of seed 91 with a rod in it
        img, truth = render_random(cfg, np.random.default_rng([91, i]))
        rods = [o for o in truth.objects if o.label == "marker"]
        if rods:
            break
    sp = EdgeSampler(img, np.linalg.inv(truth.T_table_camera), cfg.camera.camera_matrix(), cfg.camera.dist_coeffs())
    rod = rods[0]
    r = Refined(rod.position_table_m[0], rod.position_table_m[1], 0.017, rod.yaw_table_rad, rod.length_m, 0.017, 0.0, True)
    for bad in (math.nan, math.inf, 1.0):
        class Broken:
            classes = ["marker", "bar"]
            geometry = {"marker": CropGeometry.of(cfg.object("marker"))}

            def predict(self, crops, class_index, bad=bad):
                return np.full((len(crops), 2), bad)

        check = EndsCheck(Broken())  # type: ignore[arg-type]
        out = check.check(sp, r, cfg.object("marker"))
        assert out == r and check.checked == 1


# ----------------------------------------------------------------------------- the shipped model


@needs_models
def test_the_model_finds_the_true_ends_of_measurements_drawn_off_them(cfg):
    """Scenes of seed 91 (no training run or figure uses it): each long part's true pose with one
    end moved 10 mm out and its axis 5 mm across; one prediction brings it back."""
    from agent.vision.camera.scene import render_random
    from agent.vision.learned.ends import CropGeometry, end_crops
    from agent.vision.learned.refine import EdgeSampler

    model = EndsModel.load(ENDS, cfg)
    errors_mm = []
    for i in range(6):
        img, truth = render_random(cfg, np.random.default_rng([91, i]))
        sp = EdgeSampler(img, np.linalg.inv(truth.T_table_camera), cfg.camera.camera_matrix(), cfg.camera.dist_coeffs())
        for o in truth.objects:
            if o.label not in model.classes or not o.visible:
                continue
            u = np.array([math.cos(o.yaw_table_rad), math.sin(o.yaw_table_rad)])
            v = np.array([-u[1], u[0]])
            c = np.array(o.position_table_m[:2]) + 0.005 * v + 0.005 * u  # + end 10 mm out, − end at the truth
            off = Refined(float(c[0]), float(c[1]), 0.0, o.yaw_table_rad, o.length_m + 0.010, 0.017, 0.0, True)
            crops = end_crops(sp, CropGeometry.of(cfg.object(o.label)), off.x_m, off.y_m, off.yaw_rad, off.length_m)
            pred = model.predict(crops, model.classes.index(o.label))
            assert not agrees(pred)  # it sees that the measurement is off
            back = moved_by(off, pred)
            errors_mm.append(1e3 * math.dist((back.x_m, back.y_m), o.position_table_m[:2]))
            errors_mm.append(1e3 * abs(back.length_m - o.length_m))
    assert len(errors_mm) >= 20
    assert np.median(errors_mm) < 0.6 and max(errors_mm) < 3.0


def _error_mm(cfg, seed: int, i: int, at: tuple[float, float], with_ends: bool) -> float:
    from agent.vision.camera.scene import render_random
    from agent.vision.learned.detector import LearnedDetector
    from agent.vision.workspace import WorkspaceLocator

    c = cfg if with_ends else _without_ends(cfg)
    det = LearnedDetector(c, WorkspaceLocator(c), track=False)
    img, truth = render_random(cfg, np.random.default_rng([seed, i]))
    o = min((o for o in truth.objects if o.label == "marker"), key=lambda o: math.dist(o.position_table_m[:2], at))
    assert math.dist(o.position_table_m[:2], at) < 0.001
    found = [d for d in det.measure(img) if d.label == "marker"]
    return 1e3 * min(math.dist(d.position_m[:2], o.position_table_m[:2]) for d in found)


@needs_models
@pytest.mark.parametrize(("seed", "i", "at", "what"), [
    (34, 74, (0.1159, 0.0559), "a black rod on a dark table, its shadow alongside: the edges pair the shadow's"),
    (37, 91, (0.1429, 0.0671), "a white rod on a light table, its shadow alongside"),
    (31, 85, (0.3648, 0.1345), "a rod lengthened into its shadow past its cap"),
    (34, 41, (0.3032, 0.1711), "a rod shortened by its dark body's end taken for its shadow"),
])
def test_the_end_check_puts_back_a_rod_the_edges_measure_millimetres_off(cfg, seed, i, at, what):
    assert _error_mm(cfg, seed, i, at, with_ends=False) > 4.0, what  # the edges alone
    assert _error_mm(cfg, seed, i, at, with_ends=True) < 0.5, what


# ----------------------------------------------------------------------------- checks at start


def _with_ends(tmp_path: Path, ends: Path, objects: str | None = None) -> Path:
    text = BIN_CONFIG.read_text().replace('model = "../models/bin-detector.onnx"', f'model = "{DETECTOR}"')
    text = text.replace('ends_model = "../models/bin-ends.onnx"', f'ends_model = "{ends}"')
    if objects is not None:
        text = text.replace('name = "bar"', f'name = "{objects}"')
    p = tmp_path / "cell.toml"
    p.write_text(text)
    return p


@pytest.mark.skipif(not DETECTOR.is_file(), reason="no shipped detector model")
def test_a_missing_corrupt_or_foreign_ends_model_is_an_error_at_start(tmp_path):
    assert "ends_model: file not found" in pipeline_error(_with_ends(tmp_path, tmp_path / "nope.onnx"))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07this is not a protobuf" * 50)
    assert "not a readable ONNX model" in pipeline_error(_with_ends(tmp_path, bad))
    msg = pipeline_error(_with_ends(tmp_path, DETECTOR))  # the detector's model is not an end check
    assert "not a pickcell end-check model" in msg and "pickcell train ends" in msg


@needs_models
def test_an_ends_model_for_other_classes_or_sizes_is_an_error_at_start(tmp_path):
    # (the detector's model checks the class names first: a rod of another diameter passes it)
    text = _with_ends(tmp_path, ENDS).read_text().replace("height_m = 0.017       # rod: its diameter",
                                                          "height_m = 0.019       # rod: its diameter")
    p = tmp_path / "fat.toml"
    p.write_text(text)
    msg = pipeline_error(p)
    assert "other sizes of 'marker'" in msg and "retrain" in msg


@needs_models
def test_cli_with_a_bad_ends_model_exits_2_with_one_line(tmp_path):
    import cv2

    img = tmp_path / "x.png"
    cv2.imwrite(str(img), np.full((720, 1280, 3), 128, np.uint8))
    r = subprocess.run([*pickcell_cmd(), "-q", "detect", str(img), "--config", str(_with_ends(tmp_path, DETECTOR)),
                        "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.strip().splitlines() if ln]
    assert len(lines) == 1 and "end-check" in lines[0] and "Traceback" not in r.stderr
    assert r.stdout == ""
