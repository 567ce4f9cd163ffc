"""`pickcell eval --mode workspace` for the learned detector's config: the wiring from scenes and
detections to the metrics report (a detector stand-in with known errors), and the two scene
sources (`--synthetic N --seed S` and a `pickcell synth` dataset of the same seed) agreeing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.vision.evaluate import (
    SEED_TABLE1,
    dataset_scenes,
    evaluate_learned,
    family_scenes,
    format_learned,
    run_eval,
    score_scenes,
    truth_footprint,
)
from agent.vision.synth_cmd import run_synth
from schemas.config import load_config
from schemas.errors import PickcellError
from schemas.vision import Detection, PixelBox
from tests.conftest import REPO

BIN = REPO / "config" / "bin.example.toml"


def det(label, x, y, yaw=0.0, length=None, width=None, conf=0.9):
    return Detection(label=label, position_m=(x, y, 0.01), yaw_rad=yaw, confidence=conf, settled=True,
                     pixel_box=PixelBox(u=0, v=0, w=1, h=1, angle_deg=0), width_m=length, height_m=width)


def test_report_from_known_detections():
    cfg = load_config(BIN)
    bar = truth_footprint("bar", "box", 0.10, 0.10, 0.3, 0.060, 0.020)
    puck = truth_footprint("puck", "cylinder", 0.25, 0.15, 1.0, 0.040, 0.040)
    marker = truth_footprint("marker", "rod", 0.20, 0.20, -0.5, 0.125, 0.017)
    scenes = [("a", [bar, puck]), ("b", [marker])]
    answers = {
        "a": [det("bar", 0.101, 0.10, 0.3 + math.radians(0.5) + math.pi, 0.060, 0.020),  # half turn: the same box
              det("puck", 0.25, 0.15, 2.0, 0.040, 0.040, conf=0.8)],
        "b": [det("bar", 0.30, 0.05, conf=0.3)],  # on nothing; the marker is missed
    }
    res = score_scenes(cfg, scenes, lambda img: answers[img])
    assert res["classes"]["bar"]["ap50"] == pytest.approx(1.0)
    assert res["classes"]["puck"]["ap50"] == pytest.approx(1.0)
    assert res["classes"]["marker"]["ap50"] == 0.0
    assert res["mean"]["ap50"] == pytest.approx(2 / 3)
    assert res["position_err_m"]["n"] == 2 and res["position_err_m"]["mean"] == pytest.approx(0.0005)
    assert res["orientation_err_rad"]["n"] == 1  # the puck has no yaw
    assert math.degrees(res["orientation_err_rad"]["max"]) == pytest.approx(0.5)
    assert (res["found"], res["missed"], res["false"]) == (2, 1, 1)
    # the configured size stands in where a detector measures none (the colour detector)
    res2 = score_scenes(cfg, [("x", [bar])], lambda img: [det("bar", 0.10, 0.10, 0.3)])
    assert res2["classes"]["bar"]["ap75"] == pytest.approx(1.0)
    text = format_learned({**evaluate_learned(cfg, synthetic=1, seed=3, detect=lambda img: []), "model": "m"})
    assert "Table 1" in text and "0.69  0.54" in text
    assert f"{SEED_TABLE1[-1]:5.2f}" in text


def test_dataset_of_the_same_seed_is_the_same_evaluation(tmp_path):
    cfg = load_config(BIN)
    run_synth(BIN, tmp_path / "ds", count=2, seed=11)
    from_files = list(dataset_scenes(cfg, tmp_path / "ds"))
    rendered = list(family_scenes(cfg, 2, 11))
    assert len(from_files) == len(rendered) == 2
    for (img_a, ta), (img_b, tb) in zip(from_files, rendered, strict=True):
        assert np.array_equal(img_a, img_b)  # PNG is lossless: the same pixels
        assert len(ta) == len(tb) >= 1
        for a, b in zip(sorted(ta, key=lambda f: f.x_m), sorted(tb, key=lambda f: f.x_m), strict=True):
            assert (a.label, a.shape) == (b.label, b.shape)
            np.testing.assert_allclose([a.x_m, a.y_m, a.length_m, a.width_m], [b.x_m, b.y_m, b.length_m, b.width_m],
                                       atol=2e-6)
            if a.shape == "rect":
                assert abs(math.sin(a.yaw_rad - b.yaw_rad)) < 1e-5


def test_bad_requests_are_one_line_errors(tmp_path):
    with pytest.raises(PickcellError, match="use --mode workspace"):
        run_eval(BIN, synthetic=1, mode="camera")
    with pytest.raises(PickcellError, match="not a folder"):
        run_eval(BIN, dataset=tmp_path / "nope", mode="workspace")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "truth.csv").write_text("image,class,ws_x_m\nscene_0000.png,bar,0.1\n")
    with pytest.raises(PickcellError, match="truth.csv:2: bad row"):
        list(dataset_scenes(load_config(BIN), tmp_path / "bad"))


@pytest.mark.skipif(not (REPO / "models" / "bin-detector.onnx").is_file(), reason="models/bin-detector.onnx not built")
def test_eval_cli_on_the_shipped_model():
    import json
    import subprocess

    from tests.conftest import pickcell_cmd

    r = subprocess.run([*pickcell_cmd(), "eval", "--mode", "workspace", "--config", str(BIN), "--synthetic", "1",
                        "--seed", "424242", "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["images"] == 1 and res["objects"] >= 1
    present = list(res["classes"])
    assert present == [c for c in ("marker", "bar", "puck") if c in present]  # the config's order
    assert len(res["score_table"]) == 9 and res["seed001"]["table1_ap"]["0.5"] == 0.54
