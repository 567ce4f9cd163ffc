"""Training smoke test: a few rendered images, one epoch, export, load with onnxruntime, infer.
Needs the [train] extra (torch, onnx); skipped without it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import REPO

torch = pytest.importorskip("torch", reason="torch is not installed (pip install -e '.[train]')")
pytest.importorskip("onnx", reason="onnx is not installed (pip install -e '.[train]')")


def test_train_export_load_infer(tmp_path):
    from agent.vision.learned.decode import HEAD_CHANNELS
    from agent.vision.learned.runner import OnnxModel
    from agent.vision.train_cmd import run_train_detector
    from schemas.config import load_config

    cfg_path = REPO / "config" / "bin.example.toml"
    out = tmp_path / "m.onnx"
    card = run_train_detector(cfg_path, out, images=4, epochs=1, seed=3, eval_images=1, workers=1, threads=1)
    assert out.is_file() and (tmp_path / "README.md").is_file()
    text = (tmp_path / "README.md").read_text()
    assert "pickcell train detector" in text and "parameters" in text and "AP@0.5" in text
    assert card["parameters"] > 1000 and len(card["losses"]) == 1 and np.isfinite(card["losses"][0])
    assert json.loads((tmp_path / "m.json").read_text())["images"] == 4
    cfg = load_config(cfg_path)
    model = OnnxModel.load(out, cfg)  # the checks at start pass on what the command writes
    assert model.classes == [o.name for o in cfg.objects]
    y = model.infer(np.zeros((model.grid.height_px, model.grid.width_px, 3), np.uint8))
    assert y.shape == (1, len(model.classes) + HEAD_CHANNELS, model.grid.height_px // 4, model.grid.width_px // 4)
    assert np.all(np.isfinite(y))


def test_train_ends_export_load_predict(tmp_path):
    """`pickcell train ends` on a few scenes, one epoch: the file it writes passes the checks at
    start, predicts finite offsets for a part's two end crops, and its card names the command."""
    from agent.vision.ends_cmd import run_train_ends
    from agent.vision.learned.ends import ACROSS_SAMPLES, ALONG_SAMPLES, EndsModel
    from schemas.config import load_config

    cfg_path = REPO / "config" / "bin.example.toml"
    out = tmp_path / "e.onnx"
    card = run_train_ends(cfg_path, out, images=3, epochs=1, seed=5, eval_images=1, workers=1, threads=1)
    text = (tmp_path / "e.md").read_text()
    assert "pickcell train ends" in text and "parameters" in text and "along mean" in text
    assert card["crops"] > 0 and len(card["losses"]) == 1 and np.isfinite(card["losses"][0])
    assert json.loads((tmp_path / "e.json").read_text())["images"] == 3
    model = EndsModel.load(out, load_config(cfg_path))
    assert model.classes == ["marker", "bar"]
    pred = model.predict(np.zeros((2, ACROSS_SAMPLES, ALONG_SAMPLES, 3), np.uint8), 0)
    assert pred.shape == (2, 2) and np.all(np.isfinite(pred))
