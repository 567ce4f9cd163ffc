"""`pickcell eval --dataset DIR | --synthetic N --config PATH [--mode camera|workspace]`.

The seeds' accuracy tables: per axis the mean error and its standard deviation (seed 000,
Table 1; also mean |error| and max |error|), the position error (Euclidean, in the x-y plane of
the frame, and in 3-D) and the orientation error asin(|sin(θ̂ − θ)|) (seed 001, Table 2; boxes
only: a cylinder has no yaw), mean and max; and the counts of objects found, missed and of false
detections (a detection with no object of its label within `MATCH_RADIUS_M`).

`--mode camera`: pinhole poses in the camera frame (a `[workspace]` table is ignored for the
measurement; its markers are still rendered). `--mode workspace`: poses in the workspace frame;
needs `[workspace]`. Synthetic scenes: N random scenes (seeded by `--seed`) of the configured
objects; in workspace mode the camera pose is also jittered per scene (±2°, ±1 cm), since the
markers, not the config, tell the pipeline where the camera is. Datasets: see `agent.vision.synth_cmd`.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from agent.vision.geometry import orientation_error_rad
from schemas.errors import PickcellError

MATCH_RADIUS_M = 0.01


@dataclass(frozen=True)
class TruthItem:
    label: str
    shape: str
    position_m: tuple[float, float, float]
    yaw_rad: float


@dataclass
class Scores:
    """Accumulates matched errors over scenes (pure)."""

    errors_m: list[np.ndarray] = field(default_factory=list)
    orientation_rad: list[float] = field(default_factory=list)
    scenes: int = 0
    objects: int = 0
    found: int = 0
    missed: int = 0
    false: int = 0

    def add(self, truth: list[TruthItem], detections) -> None:
        """`detections`: iterable of objects with `label`, `position_m`, `yaw_rad`."""
        self.scenes += 1
        self.objects += len(truth)
        dets = list(detections)
        pairs = []
        for i, t in enumerate(truth):
            for j, d in enumerate(dets):
                if d.label != t.label:
                    continue
                dist = math.hypot(d.position_m[0] - t.position_m[0], d.position_m[1] - t.position_m[1])
                if dist <= MATCH_RADIUS_M:
                    pairs.append((dist, i, j))
        pairs.sort()
        ti, dj = set(), set()
        for _, i, j in pairs:
            if i in ti or j in dj:
                continue
            ti.add(i)
            dj.add(j)
            t, d = truth[i], dets[j]
            self.errors_m.append(np.asarray(d.position_m, float) - np.asarray(t.position_m, float))
            if t.shape == "box":
                self.orientation_rad.append(orientation_error_rad(d.yaw_rad, t.yaw_rad))
        self.found += len(ti)
        self.missed += len(truth) - len(ti)
        self.false += len(dets) - len(dj)

    def table(self) -> dict[str, object]:
        out: dict[str, object] = {"scenes": self.scenes, "objects": self.objects, "found": self.found,
                                  "missed": self.missed, "false": self.false}
        if self.errors_m:
            e = np.array(self.errors_m)
            out["axis"] = {ax: {"mean_err_m": float(e[:, k].mean()), "std_m": float(e[:, k].std(ddof=1) if len(e) > 1 else 0.0),
                                "mean_abs_m": float(np.abs(e[:, k]).mean()), "max_abs_m": float(np.abs(e[:, k]).max())}
                           for k, ax in enumerate("xyz")}
            xy = np.hypot(e[:, 0], e[:, 1])
            xyz = np.linalg.norm(e, axis=1)
            out["position_err_m"] = {"mean": float(xy.mean()), "max": float(xy.max())}
            out["position3d_err_m"] = {"mean": float(xyz.mean()), "max": float(xyz.max())}
        if self.orientation_rad:
            o = np.array(self.orientation_rad)
            out["orientation_err_rad"] = {"mean": float(o.mean()), "max": float(o.max())}
        return out


def _jitter(T: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    ang = np.radians(rng.uniform(-2.0, 2.0, 3))
    R, _ = cv2.Rodrigues(ang)
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ R
    out[:3, 3] = T[:3, 3] + rng.uniform(-0.01, 0.01, 3)
    return out


def evaluate_synthetic(cfg, n: int, mode: str, seed: int, objects_per_scene: int | None = None) -> dict:
    from agent.vision.camera.base import Frame
    from agent.vision.camera.synthetic import markers_in_view, random_scene, render_scene
    from agent.vision.pipeline import Pipeline

    eval_cfg = cfg if mode == "workspace" else cfg.model_copy(update={"workspace": None})
    pipeline = Pipeline(eval_cfg)
    per_scene = objects_per_scene or max(3, len(cfg.objects))
    scores = Scores()
    T0 = np.asarray(cfg.synthetic.T_table_camera, float)
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        T = T0
        if mode == "workspace":
            for _ in range(100):  # a pose that keeps every marker in view
                T = _jitter(T0, rng)
                if markers_in_view(cfg, T):
                    break
            else:
                T = T0
        scene = random_scene(cfg, rng, per_scene, T_table_camera=T)
        img, truth = render_scene(cfg, scene, T, rng)
        pipeline.reset()
        msg = pipeline.process(Frame(image_bgr=img, seq=i, stamp_ns=i, source=f"synthetic:{seed}:{i}"))
        items = []
        for o in truth.objects:
            if mode == "workspace":
                items.append(TruthItem(o.label, o.shape, o.position_table_m, o.yaw_table_rad))
            else:
                items.append(TruthItem(o.label, o.shape, o.position_camera_m, o.yaw_camera_rad))
        scores.add(items, msg.detections)
    return {"mode": mode, "source": f"synthetic N={n} seed={seed}", **scores.table()}


def evaluate_dataset(cfg, directory: Path, mode: str) -> dict:
    from agent.vision.camera.base import Frame
    from agent.vision.detect_cmd import read_image
    from agent.vision.pipeline import Pipeline

    truth_csv = directory / "truth.csv"
    if not truth_csv.is_file():
        raise PickcellError(f"dataset {directory}: no truth.csv (see `pickcell synth --out DIR --count N`)")
    prefix = "ws" if mode == "workspace" else "cam"
    by_image: dict[str, list[TruthItem]] = {}
    with open(truth_csv, newline="", encoding="utf-8") as f:
        for k, row in enumerate(csv.DictReader(f), start=2):
            try:
                item = TruthItem(row["label"], row.get("shape") or "cylinder",
                                 (float(row[f"{prefix}_x_m"]), float(row[f"{prefix}_y_m"]), float(row[f"{prefix}_z_m"])),
                                 float(row.get(f"{prefix}_yaw_rad") or 0.0))
            except (KeyError, TypeError, ValueError) as e:
                raise PickcellError(f"{truth_csv}:{k}: bad row ({e}); columns: image,label,shape,"
                                    f"{prefix}_x_m,{prefix}_y_m,{prefix}_z_m,{prefix}_yaw_rad") from None
            by_image.setdefault(row["image"], []).append(item)
    eval_cfg = cfg if mode == "workspace" else cfg.model_copy(update={"workspace": None})
    pipeline = Pipeline(eval_cfg)
    scores = Scores()
    for i, (name, items) in enumerate(sorted(by_image.items())):
        img, stamp = read_image(directory / name, cfg.camera.width, cfg.camera.height)
        pipeline.reset()
        msg = pipeline.process(Frame(image_bgr=img, seq=i, stamp_ns=stamp, source=str(directory / name)))
        scores.add(items, msg.detections)
    return {"mode": mode, "source": str(directory), **scores.table()}


def format_table(res: dict) -> str:
    lines = [f"pickcell eval: {res['source']}, mode {res['mode']}",
             f"  objects {res['objects']} in {res['scenes']} scenes: found {res['found']}, "
             f"missed {res['missed']}, false detections {res['false']}"]
    if "axis" in res:
        lines.append("  axis   mean error   std        mean |err|   max |err|   (mm; seed 000 Table 1)")
        for ax, a in res["axis"].items():
            lines.append(f"  {ax}      {a['mean_err_m'] * 1e3:+9.3f}  {a['std_m'] * 1e3:9.3f}  "
                         f"{a['mean_abs_m'] * 1e3:9.3f}    {a['max_abs_m'] * 1e3:9.3f}")
        p, p3 = res["position_err_m"], res["position3d_err_m"]
        lines.append(f"  position error (x-y): mean {p['mean'] * 1e3:.3f} mm, max {p['max'] * 1e3:.3f} mm "
                     f"(3-D: mean {p3['mean'] * 1e3:.3f}, max {p3['max'] * 1e3:.3f})  (seed 001 Table 2)")
    if "orientation_err_rad" in res:
        o = res["orientation_err_rad"]
        lines.append(f"  orientation error: mean {math.degrees(o['mean']):.3f} deg, max {math.degrees(o['max']):.3f} deg")
    return "\n".join(lines)


def run_eval(config: Path | None, *, dataset: Path | None = None, synthetic: int | None = None,
             mode: str = "camera", seed: int = 1, json_out: bool = False) -> int:
    from schemas.config import load_config

    if mode not in ("camera", "workspace"):
        raise PickcellError(f"--mode must be camera or workspace, got {mode!r}")
    if (dataset is None) == (synthetic is None):
        raise PickcellError("give exactly one of --dataset DIR or --synthetic N")
    cfg = load_config(config)
    if not cfg.objects:
        raise PickcellError("no [[objects]] configured: nothing to evaluate")
    if mode == "workspace" and cfg.workspace is None:
        raise PickcellError("--mode workspace needs a [workspace] table (e.g. config/workspace.example.toml)")
    if synthetic is not None:
        if synthetic < 1:
            raise PickcellError(f"--synthetic must be >= 1, got {synthetic}")
        res = evaluate_synthetic(cfg, synthetic, mode, seed)
    else:
        res = evaluate_dataset(cfg, dataset, mode)
    sys.stdout.write((json.dumps(res) if json_out else format_table(res)) + "\n")
    return 0
