"""A second, small network that checks where a long part's measurement ends and where its axis runs.

The edge refinement (`refine`) is sub-millimetre on most parts, but on a few it takes the wrong
edge with full confidence: a cast shadow lying alongside a rod (white on white, black on dark),
a cap or a shadow past an end. Those choices are discrete, millimetres apart, and the local edge
evidence cannot tell them. The network's box is no help there either: it is 2-5 mm off itself.

This model looks at the two ends of the measured part at 0.5 mm per sample along the axis: each
end crop is the camera image sampled on the plane of the part's axis (rod) or top (bar), in the
frame of the measurement (along the axis, outwards; across it), through the lens model
(`EdgeSampler.colours`). For each crop it predicts how far the true end lies along the axis and
how far the true axis lies across it. Trained on rendered scenes around perturbed true poses
(`ends_train`), it is within 0.3 mm along and 0.2 mm across on average (models/bin-ends.md).

`EndsCheck.check` keeps the edge measurement of a rod where the model agrees with it (within
`ALONG_TOL_M` at each end, `ACROSS_TOL_M` across); where not, it moves the pose by the model's
prediction, once and twice, and measures the edges again from each with narrow windows. Of those
the model agrees with (and within the family's size tolerance), the one it agrees with best is
taken. Where it agrees with none, the model's own pose is taken only where the first measurement
was grossly off (`MODEL_POSE_ALONG_M`, `MODEL_POSE_ACROSS_M`: the model's own worst predictions
are 2-4 mm off), else the first measurement stands. Bars are not checked (`CHECKED_SHAPES`): on
the development scenes the model disagreed with a bar's right edges too often (its end face), and
measuring again from its pose made two bars worse by more than 1 mm.

`EndsModel.load(path, cfg)` checks the file at start like the detector's model (`runner`): one
`ConfigError` line for a missing or unreadable file, another format, classes or crops that do
not match `[[objects]]`.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.vision.learned.decode import wrap_half
from agent.vision.learned.refine import (
    LENGTH_MARGIN_M,
    SIZE_TOL,
    EdgeSampler,
    Refined,
    long_footprint,
    remeasure_long,
    seen_height_m,
)
from agent.vision.learned.runner import open_session
from schemas.config import CellConfig, ObjectSpec
from schemas.errors import ConfigError

log = logging.getLogger(__name__)

ENDS_FORMAT = "pickcell-end-check-1"
ALONG_SAMPLES = 80  # per crop, along the axis (outwards), ...
ACROSS_SAMPLES = 48  # ... and across it
ALONG_STEP_M = 0.0005
ACROSS_MARGIN_M = 0.010  # a crop spans the part's half width (5 % and a bit more) and this much each side
ALONG_TOL_M = 0.0025  # the model and the edges agree at an end within this along the axis ...
ACROSS_TOL_M = 0.002  # ... and within this across it
TARGET_SCALE_M = 0.01  # the network's outputs are in these units
MODEL_POSE_ALONG_M = 0.004  # where no edge measurement agrees with the model, its own pose is taken when the first
MODEL_POSE_ACROSS_M = 0.003  # measurement is this far off at an end, along or across (the model's worst are 2-4 mm off)
CHECKED_SHAPES = ("rod",)  # a bar's ends: the model disagreed with right edges too often (its end face), not checked


def is_long(spec: ObjectSpec) -> bool:
    """A rod, or a box whose footprint is more than 1.5 times as long as wide (the parts with ends)."""
    if spec.resolved_shape == "rod":
        return True
    if spec.resolved_shape == "cylinder":
        return False
    return long_footprint((max(spec.width_m, spec.height_m), min(spec.width_m, spec.height_m)))


def long_classes(cfg: CellConfig) -> list[str]:
    return [o.name for o in cfg.objects if is_long(o)]


@dataclass(frozen=True)
class CropGeometry:
    """Where a class's end crops are sampled: the plane z_m (a rod's axis, a box's top) and the
    half width across (the part's nominal half width, 6 % more, and ACROSS_MARGIN_M)."""

    z_m: float
    across_half_m: float

    @classmethod
    def of(cls, spec: ObjectSpec) -> CropGeometry:
        if spec.resolved_shape == "rod":
            width = spec.height_m
        else:
            width = min(spec.width_m, spec.height_m)
        return cls(z_m=seen_height_m(spec), across_half_m=0.53 * width + ACROSS_MARGIN_M)

    def offsets(self) -> tuple[np.ndarray, np.ndarray]:
        """The sample offsets (along (ALONG_SAMPLES,), across (ACROSS_SAMPLES,)) about an end, m."""
        along = (np.arange(ALONG_SAMPLES) - (ALONG_SAMPLES - 1) / 2) * ALONG_STEP_M
        across = np.linspace(-self.across_half_m, self.across_half_m, ACROSS_SAMPLES)
        return along, across


def end_crops(sp: EdgeSampler, geom: CropGeometry, x_m: float, y_m: float, yaw_rad: float, length_m: float
              ) -> np.ndarray:
    """The two end crops (2, ACROSS_SAMPLES, ALONG_SAMPLES, 3) uint8 of a measurement: first the
    end at +length/2 along yaw, then the one at −length/2, each with its along axis pointing out
    of the part and its across axis turned with it (so both ends look alike to the network)."""
    along, across = geom.offsets()
    u = np.array([math.cos(yaw_rad), math.sin(yaw_rad)])
    v = np.array([-u[1], u[0]])
    c = np.array([x_m, y_m])
    out = []
    for sign in (1.0, -1.0):
        end = c + sign * length_m / 2 * u
        pts = end + (sign * along)[None, :, None] * u + (sign * across)[:, None, None] * v
        out.append(sp.colours(pts, geom.z_m))
    return np.clip(np.rint(np.stack(out)), 0, 255).astype(np.uint8)


def network_input(crops: np.ndarray, class_index: np.ndarray) -> np.ndarray:
    """Crops (n, H, W, 3) uint8 -> the network's input (n, 4, H, W) float32: each crop's colours
    less their mean, over their spread (any colour of part and table looks alike), and a plane
    holding the class index."""
    x = crops.astype(np.float32) / 255.0
    x = x - x.mean(axis=(1, 2), keepdims=True)
    x = x / (x.std(axis=(1, 2, 3), keepdims=True) + 0.02)
    x = np.transpose(x, (0, 3, 1, 2))
    plane = np.broadcast_to(np.asarray(class_index, np.float32)[:, None, None, None], (len(x), 1, *x.shape[2:]))
    return np.ascontiguousarray(np.concatenate([x, plane], axis=1))


def moved_by(r: Refined, pred_m: np.ndarray) -> Refined:
    """The measurement with its ends moved by the model's prediction (2, 2): per end (+, −), the
    true end's offset along the axis (outwards) and the axis's across (in that end's frame)."""
    u = np.array([math.cos(r.yaw_rad), math.sin(r.yaw_rad)])
    v = np.array([-u[1], u[0]])
    c = np.array([r.x_m, r.y_m])
    plus = c + (r.length_m / 2 + pred_m[0, 0]) * u + pred_m[0, 1] * v
    minus = c - (r.length_m / 2 + pred_m[1, 0]) * u - pred_m[1, 1] * v
    mid, d = (plus + minus) / 2, plus - minus
    return Refined(float(mid[0]), float(mid[1]), r.z_m, wrap_half(math.atan2(d[1], d[0])), float(np.hypot(d[0], d[1])), r.width_m,
                   r.edge_rms_m, r.refined)


def within_size(r: Refined, spec: ObjectSpec) -> bool:
    """Is a measurement's length within the family's tolerance of the class's (and the margin the
    refinement searches beyond it)?"""
    nominal = spec.width_m if spec.resolved_shape == "rod" else max(spec.width_m, spec.height_m)
    return abs(r.length_m - nominal) <= SIZE_TOL * nominal + LENGTH_MARGIN_M


def usable(pred_m: np.ndarray, geom: CropGeometry) -> bool:
    """Is a prediction finite and inside the crop it was made on (its end within the crop's
    along span, its axis within its across span)? Outside, the model cannot have seen it."""
    half_along_m = (ALONG_SAMPLES - 1) / 2 * ALONG_STEP_M
    return bool(np.all(np.isfinite(pred_m)) and np.abs(pred_m[:, 0]).max() <= half_along_m
                and np.abs(pred_m[:, 1]).max() <= geom.across_half_m)


def residual(pred_m: np.ndarray) -> float:
    """How far a prediction is from agreement, in tolerances (1: at the edge of agreeing)."""
    return float(max(np.abs(pred_m[:, 0]).max() / ALONG_TOL_M, np.abs(pred_m[:, 1]).max() / ACROSS_TOL_M))


def agrees(pred_m: np.ndarray) -> bool:
    """Does the model agree with the measurement it was shown (within the tolerances at both ends)?"""
    return residual(pred_m) <= 1.0


@dataclass
class EndsModel:
    session: object
    input_name: str
    classes: list[str]
    geometry: dict[str, CropGeometry]

    @classmethod
    def load(cls, path: Path, cfg: CellConfig) -> EndsModel:
        sess, meta = open_session(path, "ends_model")
        if meta.get("format") != ENDS_FORMAT:
            raise ConfigError(f"[detector] ends_model {path} is not a pickcell end-check model "
                              f"(metadata format {meta.get('format')!r}, expected {ENDS_FORMAT!r}); "
                              "make one with `pickcell train ends`")
        try:
            classes = list(json.loads(meta["classes"]))
            crops = {k: CropGeometry(**v) for k, v in json.loads(meta["crops"]).items()}
            shape = [int(meta["across_samples"]), int(meta["along_samples"])]
            step = float(meta["along_step_m"])
        except (KeyError, ValueError, TypeError) as e:
            raise ConfigError(f"[detector] ends_model {path}: bad metadata ({e})") from None
        want = long_classes(cfg)
        if classes != want:
            raise ConfigError(f"[detector] ends_model {path} knows the long classes {classes}, but those of "
                              f"[[objects]] are {want} (same names, same order)")
        geometry = {o.name: CropGeometry.of(o) for o in cfg.objects if o.name in classes}
        for name, g in geometry.items():
            m = crops.get(name)
            if m is None or abs(m.z_m - g.z_m) > 1e-6 or abs(m.across_half_m - g.across_half_m) > 1e-6:
                raise ConfigError(f"[detector] ends_model {path} was trained for other sizes of {name!r} "
                                  "than [[objects]] has: retrain it with `pickcell train ends`")
        if shape != [ACROSS_SAMPLES, ALONG_SAMPLES] or abs(step - ALONG_STEP_M) > 1e-9:
            raise ConfigError(f"[detector] ends_model {path} takes crops of {shape} samples at {step * 1e3:g} mm, "
                              f"this version samples {[ACROSS_SAMPLES, ALONG_SAMPLES]} at {ALONG_STEP_M * 1e3:g} mm")
        inputs, outputs = sess.get_inputs(), sess.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1 or list(inputs[0].shape)[1:] != [4, ACROSS_SAMPLES, ALONG_SAMPLES]:
            raise ConfigError(f"[detector] ends_model {path}: expected one input (N, 4, {ACROSS_SAMPLES}, "
                              f"{ALONG_SAMPLES}) and one output, got {[list(i.shape) for i in inputs]}")
        log.info("end-check model %s: classes %s", path, classes)
        return cls(session=sess, input_name=inputs[0].name, classes=classes, geometry=geometry)

    def predict(self, crops: np.ndarray, class_index: int) -> np.ndarray:
        """Crops (n, H, W, 3) of one class -> (n, 2): per crop, the end along (outwards) and the
        axis across, metres."""
        x = network_input(crops, np.full(len(crops), class_index))
        return self.session.run(None, {self.input_name: x})[0].astype(np.float64) * TARGET_SCALE_M  # type: ignore[attr-defined]


@dataclass
class EndsCheck:
    """The check of `EndsModel` on a frame's rods; counts what it did (`pickcell bench vision` prints it)."""

    model: EndsModel
    checked: int = 0
    doubted: int = 0
    remeasured: int = 0
    model_pose: int = 0
    seconds: float = 0.0  # spent in `check`

    def _predict(self, sp: EdgeSampler, spec: ObjectSpec, r: Refined) -> np.ndarray:
        crops = end_crops(sp, self.model.geometry[spec.name], r.x_m, r.y_m, r.yaw_rad, r.length_m)
        return self.model.predict(crops, self.model.classes.index(spec.name))

    def check(self, sp: EdgeSampler, r: Refined, spec: ObjectSpec, others: tuple = ()) -> Refined:
        if spec.name not in self.model.geometry or spec.resolved_shape not in CHECKED_SHAPES or not r.refined:
            return r
        t0 = time.perf_counter()
        try:
            out = self._check(sp, r, spec, others)
        finally:
            self.seconds += time.perf_counter() - t0
        return out if all(math.isfinite(v) for v in (out.x_m, out.y_m, out.yaw_rad, out.length_m, out.width_m)) else r

    def _check(self, sp: EdgeSampler, r: Refined, spec: ObjectSpec, others: tuple) -> Refined:
        self.checked += 1
        pred = self._predict(sp, spec, r)
        geom = self.model.geometry[spec.name]
        if not usable(pred, geom) or agrees(pred):
            return r  # (a prediction off its crop, or not finite, says nothing: the edges' measurement stands)
        self.doubted += 1
        poses = []  # the model's pose, moved by its prediction once and twice
        moved, p = r, pred
        for _ in range(2):
            moved = moved_by(moved, p)
            p = self._predict(sp, spec, moved)
            if not usable(p, geom):
                return r
            poses.append((moved, p))
        best = None  # the edges measured again from each: the one the model agrees with best
        for m, _ in poses:
            again = remeasure_long(sp, spec, m.x_m, m.y_m, m.yaw_rad, m.length_m, r.width_m, others)
            if again is None or not within_size(again, spec):
                continue
            q = self._predict(sp, spec, again)
            if agrees(q) and (best is None or residual(q) < best[0]):
                best = (residual(q), again)
        if best is not None:
            self.remeasured += 1
            return best[1]
        last, p_last = poses[-1]
        gross = np.abs(pred[:, 0]).max() > MODEL_POSE_ALONG_M or np.abs(pred[:, 1]).max() > MODEL_POSE_ACROSS_M
        if gross and agrees(p_last):
            self.model_pose += 1
            return last
        return r
