"""The detector's ONNX model under onnxruntime (one thread, no torch), checked when it is loaded.

`OnnxModel.load(path, cfg)` raises `ConfigError` with one line that says what is wrong — the file
missing or not an ONNX model, metadata that is not a pickcell rotated-box model, classes that
differ from `[[objects]]` (names and order), an input size that is not the rectified grid of this
workspace — so a bad model stops the agent at start, never at its first frame.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.vision.learned.decode import HEAD_CHANNELS
from agent.vision.learned.rectify import RectifiedGrid
from schemas.config import CellConfig
from schemas.errors import ConfigError

log = logging.getLogger(__name__)

MODEL_FORMAT = "pickcell-rotated-box-1"


def open_session(path: Path, key: str) -> tuple[object, dict[str, str]]:
    """An onnxruntime session of the file that `[detector] <key>` names (one thread, CPU) and its
    metadata; `ConfigError` with one line when the file is missing or not a readable ONNX model."""
    import onnxruntime as ort

    if not path.is_file():
        raise ConfigError(f"[detector] {key}: file not found: {path}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 3
    try:
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own untyped errors for any bad file
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ConfigError(f"[detector] {key} {path} is not a readable ONNX model: {first[:200]}") from None
    return sess, dict(sess.get_modelmeta().custom_metadata_map)


@dataclass
class OnnxModel:
    session: object
    input_name: str
    classes: list[str]
    grid: RectifiedGrid
    stride: int
    metadata: dict[str, str]

    @classmethod
    def load(cls, path: Path, cfg: CellConfig) -> OnnxModel:
        sess, meta = open_session(path, "model")
        if meta.get("format") != MODEL_FORMAT:
            raise ConfigError(f"[detector] model {path} is not a pickcell rotated-box model "
                              f"(metadata format {meta.get('format')!r}, expected {MODEL_FORMAT!r}); "
                              "make one with `pickcell train detector`")
        try:
            classes = list(json.loads(meta["classes"]))
            m_per_px = float(meta["m_per_px"])
            stride = int(meta["stride"])
        except (KeyError, ValueError, TypeError) as e:
            raise ConfigError(f"[detector] model {path}: bad metadata ({e})") from None
        names = [o.name for o in cfg.objects]
        if classes != names:
            raise ConfigError(f"[detector] model {path} knows the classes {classes}, but [[objects]] are {names} "
                              "(same names, same order)")
        if cfg.workspace is None:
            raise ConfigError('[detector] kind = "learned" needs a [workspace] table (the markers)')
        grid = RectifiedGrid.for_config(cfg, m_per_px)
        inputs = sess.get_inputs()
        outputs = sess.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1:
            raise ConfigError(f"[detector] model {path}: expected 1 input and 1 output, got {len(inputs)} and {len(outputs)}")
        shape = list(inputs[0].shape)
        want = [1, 3, grid.height_px, grid.width_px]
        if shape != want:
            raise ConfigError(f"[detector] model {path} takes input {shape}, but this workspace's rectified image "
                              f"at {m_per_px * 1000:g} mm/px is {want} (N, C, H, W): retrain it for this workspace")
        oshape = list(outputs[0].shape)
        owant = [1, len(classes) + HEAD_CHANNELS, grid.height_px // stride, grid.width_px // stride]
        if oshape != owant:
            raise ConfigError(f"[detector] model {path} gives output {oshape}, expected {owant}")
        log.info("detector model %s: classes %s, input %s, %g mm/px", path, classes, want, m_per_px * 1000)
        return cls(session=sess, input_name=inputs[0].name, classes=classes, grid=grid, stride=stride, metadata=meta)

    def infer(self, rectified_bgr: np.ndarray) -> np.ndarray:
        """The rectified uint8 BGR image (H, W, 3) -> the network's output (1, C + 6, h, w)."""
        x = np.ascontiguousarray(rectified_bgr.transpose(2, 0, 1)[None], dtype=np.float32)
        return self.session.run(None, {self.input_name: x})[0]  # type: ignore[attr-defined]
