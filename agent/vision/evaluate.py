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

With `[detector] kind = "learned"` (`config/bin.example.toml`; `--mode workspace`): the scenes are
the bin-picking family (`--synthetic N`: scene i from `default_rng([S, i])`, the images
`pickcell synth --seed S` writes) or a dataset whose truth.csv has `class`, `length_m`, `width_m`;
the report is `agent.vision.metrics`' (rotated-footprint AP at IoU 0.5, 0.75, 0.5:0.95 per class
and mean, VOC07 11-point AP@0.5, the seed's Table 1 beside ours, position and orientation error
over the true positives at IoU ≥ 0.5, misses, false detections, class confusions).
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from agent.vision.geometry import orientation_error_rad
from agent.vision.metrics import SCORE_THRESHOLDS, Evaluation, Footprint
from schemas.errors import PickcellError
from schemas.stats import percentile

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


# ----------------------------------------------------------------------------- learned detector (bin scenes)

# Seed 001, Table 1: DRBox-v2's AP at confidence thresholds 0.1 … 0.9 (IoU threshold not stated).
SEED_TABLE1 = (0.69, 0.54, 0.54, 0.54, 0.54, 0.52, 0.51, 0.28, 0.01)
# Seed 001, Table 2: position error mean / max (m), orientation error mean / max (rad).
SEED_POSE = {"position_err_m": (0.0021, 0.0028), "orientation_err_rad": (math.radians(0.58), math.radians(1.23))}


def truth_footprint(label: str, shape: str, x_m: float, y_m: float, yaw_rad: float, length_m: float,
                    width_m: float) -> Footprint:
    """A true part's footprint: a circle for a cylinder standing on its face (a puck)."""
    if shape == "cylinder":
        return Footprint(label, x_m, y_m, 0.0, length_m, length_m, "circle")
    return Footprint(label, x_m, y_m, yaw_rad, length_m, width_m, "rect")


def detection_footprint(det, cfg) -> Footprint:
    """A detection's footprint: `width_m` along `yaw_rad` (the length), `height_m` across it; the
    configured size where the detector measured none; a circle for a cylinder class."""
    try:
        spec = cfg.object(det.label)
    except KeyError:
        spec = None
    nominal = (max(spec.width_m, spec.height_m), min(spec.width_m, spec.height_m)) if spec else (0.0, 0.0)
    length = det.width_m if det.width_m is not None else nominal[0]
    width = getattr(det, "height_m", None)
    width = width if width is not None else nominal[1]
    x, y = float(det.position_m[0]), float(det.position_m[1])
    if spec is not None and spec.resolved_shape == "cylinder":
        d = (length + width) / 2
        return Footprint(det.label, x, y, 0.0, d, d, "circle", float(det.confidence))
    return Footprint(det.label, x, y, float(det.yaw_rad), float(length), float(width), "rect", float(det.confidence))


AP_MIN_SCORE = 0.05  # the learned detector runs this low for the AP curves and Table 1


def score_scenes(cfg, scenes, detect, pose_min_score: float = 0.0) -> dict:
    """`scenes`: iterable of (image, [truth Footprint]); `detect(image)` -> detections (objects with
    label, position_m, yaw_rad, width_m, height_m, confidence). The metrics report
    (`agent.vision.metrics.Evaluation`) with the time `detect` took per image."""
    ev = Evaluation()
    times_s = []
    for img, truths in scenes:
        t0 = time.perf_counter()
        dets = list(detect(img))
        times_s.append(time.perf_counter() - t0)
        ev.add(truths, [detection_footprint(d, cfg) for d in dets])
    out = ev.report(pose_min_score)
    order = [o.name for o in cfg.objects]  # the config's class order, then any other label seen
    out["classes"] = dict(sorted(out["classes"].items(),
                                 key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)))
    if times_s:
        ms = np.array(times_s) * 1e3
        out["detect_ms"] = {"p50": percentile(ms, 50), "p99": percentile(ms, 99)}
    return out


def _pipeline_detect(cfg):
    from agent.vision.camera.base import Frame
    from agent.vision.pipeline import Pipeline

    pipeline = Pipeline(cfg)
    seq = [0]

    def detect(img):
        pipeline.reset()  # every image a new scene: no tracking, no filter history
        seq[0] += 1
        return pipeline.process(Frame(image_bgr=img, seq=seq[0], stamp_ns=seq[0], source="eval")).detections

    return detect


def family_scenes(cfg, n: int, seed: int):
    """N scenes of the bin-picking family, scene i drawn from `default_rng([seed, i])` (the images
    `pickcell synth --config … --seed S --count N` writes)."""
    from agent.vision.camera.scene import render_random

    for i in range(n):
        img, truth = render_random(cfg, np.random.default_rng([seed, i]))
        yield img, [truth_footprint(o.label, o.shape, o.position_table_m[0], o.position_table_m[1],
                                    o.yaw_table_rad, o.length_m, o.width_m) for o in truth.objects if o.visible]


def dataset_scenes(cfg, directory: Path):
    """The images of a dataset folder with their truth.csv rows (class, ws_x_m, ws_y_m,
    ws_yaw_rad, length_m, width_m; shape, else the class's configured shape)."""
    from agent.vision.detect_cmd import read_image

    truth_csv = directory / "truth.csv"
    if not truth_csv.is_file():
        raise PickcellError(f"dataset {directory}: no truth.csv (see `pickcell synth --out DIR --count N`)")
    by_image: dict[str, list[Footprint]] = {}
    need = "image,class,ws_x_m,ws_y_m,ws_yaw_rad,length_m,width_m"
    with open(truth_csv, newline="", encoding="utf-8") as f:
        for k, row in enumerate(csv.DictReader(f), start=2):
            try:
                label = row.get("class") or row["label"]
                shape = row.get("shape")
                if not shape:
                    shape = cfg.object(label).resolved_shape
                fp = truth_footprint(label, shape, float(row["ws_x_m"]), float(row["ws_y_m"]),
                                     float(row["ws_yaw_rad"]), float(row["length_m"]), float(row["width_m"]))
                name = row["image"]
            except (KeyError, TypeError, ValueError) as e:
                raise PickcellError(f"{truth_csv}:{k}: bad row ({e}); columns: {need}") from None
            if not all(math.isfinite(v) for v in (fp.x_m, fp.y_m, fp.yaw_rad, fp.length_m, fp.width_m)):
                raise PickcellError(f"{truth_csv}:{k}: non-finite value in a row")
            by_image.setdefault(name, []).append(fp)
    for name, truths in sorted(by_image.items()):
        path = directory / name
        img, _ = read_image(path, cfg.camera.width, cfg.camera.height)
        yield img, truths


def evaluate_learned(cfg, *, synthetic: int | None = None, seed: int = 1, dataset: Path | None = None,
                     detect=None) -> dict:
    """`pickcell eval --mode workspace` for `[detector] kind = "learned"`: footprint AP, Table 1,
    pose errors and counts (`agent.vision.metrics`)."""
    cell_score = cfg.detector.min_score
    ap_score = min(cell_score, AP_MIN_SCORE)
    if detect is None:  # the APs need the low-score detections too: the detector runs at ap_score
        low = cfg.model_copy(update={"detector": cfg.detector.model_copy(update={"min_score": ap_score})})
        low._source_path = cfg._source_path  # model paths resolve against the config's file
        detect = _pipeline_detect(low)
    if synthetic is not None:
        res = score_scenes(cfg, family_scenes(cfg, synthetic, seed), detect, cell_score)
        source = f"synthetic N={synthetic} seed={seed} (bin scene family)"
    else:
        res = score_scenes(cfg, dataset_scenes(cfg, dataset), detect, cell_score)
        source = str(dataset)
    return {"mode": "workspace", "detector": "learned", "model": cfg.detector.model,
            "ends_model": cfg.detector.ends_model, "source": source,
            "min_score": cell_score, "ap_min_score": ap_score, **res,
            "seed001": {"table1_ap": dict(zip((f"{t:.1f}" for t in SCORE_THRESHOLDS), SEED_TABLE1, strict=True)),
                        "position_err_m": dict(zip(("mean", "max"), SEED_POSE["position_err_m"], strict=True)),
                        "orientation_err_rad": dict(zip(("mean", "max"), SEED_POSE["orientation_err_rad"],
                                                        strict=True))}}


def _f(v, fmt: str = "{:.3f}") -> str:
    return "  -  " if v is None else fmt.format(v)


def format_learned(res: dict) -> str:
    ends = f", end check {res['ends_model']}" if res.get("ends_model") else ", no end check"
    lines = [f"pickcell eval: {res['source']}, mode workspace, learned detector {res['model']}{ends}",
             f"  objects {res['objects']} in {res['images']} scenes; at the cell's min_score {res['min_score']}: "
             f"found {res['found']}, missed {res['missed']}, false {res['false']} "
             f"(duplicates {res['duplicates']}), class confusions {res['confused']}",
             f"  (the APs over the {res['detections']} detections scoring >= {res.get('ap_min_score', 0.0)}; "
             f"counts and pose errors at the cell's min_score)"]
    for t_label, row in sorted(res["confusion"].items()):
        lines.append("    confused: " + ", ".join(f"{t_label} seen as {d}: {n}" for d, n in sorted(row.items())))
    lines.append("  AP, rotated IoU of the footprints (DOTA, all-point)   @0.5    @0.75   @0.5:0.95   VOC07 11-pt @0.5")
    for label, c in res["classes"].items():
        lines.append(f"    {label:12s} {c['objects']:5d} objects {c['detections']:5d} detections   "
                     f"{_f(c['ap50'])}   {_f(c['ap75'])}   {_f(c['ap50_95'])}       {_f(c['voc11_ap50'])}")
    m = res["mean"]
    lines.append(f"    {'mean':12s} {'':34s}{_f(m['ap50'])}   {_f(m['ap75'])}   {_f(m['ap50_95'])}       "
                 f"{_f(m['voc11_ap50'])}")
    thr = [row["min_score"] for row in res["score_table"]]
    lines.append("  Table 1 (seed 001): AP at score thresholds " + " ".join(f"{t:5.1f}" for t in thr))
    lines.append("    seed 001 DRBox-v2 (IoU not stated)       " + " ".join(f"{v:5.2f}" for v in SEED_TABLE1))
    for key, name in (("ap50", "ours AP@0.5, all-point"), ("voc11_ap50", "ours AP@0.5, VOC07 11-point"),
                      ("precision", "ours precision @0.5"), ("recall", "ours recall @0.5")):
        lines.append(f"    {name:40s} " + " ".join(_f(row[key], "{:5.2f}") for row in res["score_table"]))
    p, o = res["position_err_m"], res["orientation_err_rad"]
    sp, so = SEED_POSE["position_err_m"], SEED_POSE["orientation_err_rad"]
    lines.append(f"  position error (x-y, {p['n']} true positives at IoU >= 0.5): mean {_f(p['mean'] and p['mean'] * 1e3)} mm, "
                 f"max {_f(p['max'] and p['max'] * 1e3)} mm   (seed 001 Table 2: {sp[0] * 1e3:.1f} / {sp[1] * 1e3:.1f} mm)")
    lines.append(f"  orientation error asin|sin dθ| ({o['n']} rods and bars): mean "
                 f"{_f(o['mean'] and math.degrees(o['mean']))} deg, max {_f(o['max'] and math.degrees(o['max']))} deg"
                 f"   (seed 001: {math.degrees(so[0]):.2f} / {math.degrees(so[1]):.2f} deg)")
    if "detect_ms" in res:
        d = res["detect_ms"]
        lines.append(f"  pipeline per image (as run here, not a benchmark): p50 {d['p50']:.1f} ms, p99 {d['p99']:.1f} ms")
    return "\n".join(lines)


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
    if cfg.detector.kind == "learned":
        if mode != "workspace":
            raise PickcellError('the learned detector ([detector] kind = "learned") reports in the workspace frame: '
                                "use --mode workspace")
        if cfg.workspace is None:
            raise PickcellError('[detector] kind = "learned" needs a [workspace] table')
        if synthetic is not None and synthetic < 1:
            raise PickcellError(f"--synthetic must be >= 1, got {synthetic}")
        if dataset is not None and not dataset.is_dir():
            raise PickcellError(f"--dataset {dataset}: not a folder")
        res = evaluate_learned(cfg, synthetic=synthetic, seed=seed, dataset=dataset)
        sys.stdout.write((json.dumps(res) if json_out else format_learned(res)) + "\n")
        return 0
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
