"""`pickcell synth --config PATH --out PATH [--count N] [--seed S] [--objects K]`.

With `--out scene.png` and `--count 1`: the configured scene (`synthetic.scene`; a random one when
it is empty). With `--out DIR` (no image suffix) or `--count N > 1`: a dataset of N random scenes
(K objects each, seeded) in DIR — `scene_0000.png`, … and `truth.csv` (the format
`pickcell eval --dataset DIR` reads): one row per object,

    image,label,shape,cam_x_m,cam_y_m,cam_z_m,cam_yaw_rad,ws_x_m,ws_y_m,ws_z_m,ws_yaw_rad,class,length_m,width_m

`cam_*`: the centre of the seen face and the yaw in the camera frame; `ws_*`: in the
workspace/table frame (the marker plane is the table here). `class` is the label (the learned
detector's class), `length_m` >= `width_m` the footprint and `ws_yaw_rad`/`cam_yaw_rad` the
direction of its long axis. Rows of objects that are not wholly inside the image are left out.

With `[detector] kind = "learned"` (e.g. `config/bin.example.toml`) the scenes are the bin-picking
family of `agent.vision.camera.scene` (random camera pose, materials, light, 1–8 parts, touching;
`--objects K` fixes the part count); otherwise the configured camera and colours
(`agent.vision.camera.synthetic`).
"""

from __future__ import annotations

import csv
import logging
import math
from pathlib import Path

import cv2
import numpy as np

from schemas.errors import PickcellError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
TRUTH_COLUMNS = ["image", "label", "shape", "cam_x_m", "cam_y_m", "cam_z_m", "cam_yaw_rad",
                 "ws_x_m", "ws_y_m", "ws_z_m", "ws_yaw_rad", "class", "length_m", "width_m"]


def truth_rows(image_name: str, truth, cfg=None) -> list[dict[str, object]]:
    """CSV rows of the visible objects of one image. The footprint comes from the truth (family
    scenes) or, for the configured-camera scenes, from the object's nominal size in `cfg`."""
    rows = []
    for o in truth.objects:
        if not o.visible:
            continue
        cx, cy, cz = o.position_camera_m
        wx, wy, wz = o.position_table_m
        length_m, width_m = getattr(o, "length_m", None), getattr(o, "width_m", None)
        if length_m is None and cfg is not None:
            spec = cfg.object(o.label)
            length_m, width_m = max(spec.width_m, spec.height_m), min(spec.width_m, spec.height_m)
        rows.append({"class": o.label,
                     "length_m": "" if length_m is None else f"{length_m:.6f}",
                     "width_m": "" if width_m is None else f"{width_m:.6f}","image": image_name, "label": o.label, "shape": o.shape,
                     "cam_x_m": f"{cx:.6f}", "cam_y_m": f"{cy:.6f}", "cam_z_m": f"{cz:.6f}",
                     "cam_yaw_rad": f"{o.yaw_camera_rad:.6f}", "ws_x_m": f"{wx:.6f}", "ws_y_m": f"{wy:.6f}",
                     "ws_z_m": f"{wz:.6f}", "ws_yaw_rad": f"{o.yaw_table_rad:.6f}"})
    return rows


def write_image(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise PickcellError(f"cannot write image {path}")


def run_synth(config: Path | None, out: Path, count: int = 1, seed: int | None = None,
              objects: int | None = None) -> list[Path]:
    from agent.vision.camera.synthetic import random_scene, render_scene
    from schemas.config import load_config

    cfg = load_config(config)
    if count < 1:
        raise PickcellError(f"--count must be >= 1, got {count}")
    if objects is not None and objects < 1:
        raise PickcellError(f"--objects must be >= 1, got {objects}")
    if cfg.detector.kind == "learned":
        return _run_family(cfg, out, count, cfg.synthetic.seed if seed is None else seed, objects)
    seed = cfg.synthetic.seed if seed is None else seed
    per_scene = objects if objects is not None else max(3, len(cfg.objects))
    single = out.suffix.lower() in IMAGE_SUFFIXES and count == 1
    if single:
        out.parent.mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng(seed)
        scene = list(cfg.synthetic.scene) or random_scene(cfg, rng, per_scene)
        img, _ = render_scene(cfg, scene, rng=rng)
        write_image(out, img)
        log.debug("wrote %s", out)
        return [out]
    if out.suffix.lower() in IMAGE_SUFFIXES:
        raise PickcellError(f"--count {count} writes a dataset: give a directory for --out, not {out}")
    out.mkdir(parents=True, exist_ok=True)
    digits = max(4, int(math.log10(count)) + 1)
    paths, rows = [], []
    for i in range(count):
        rng = np.random.default_rng([seed, i])
        scene = random_scene(cfg, rng, per_scene)
        img, truth = render_scene(cfg, scene, rng=rng)
        name = f"scene_{i:0{digits}d}.png"
        write_image(out / name, img)
        paths.append(out / name)
        rows.extend(truth_rows(name, truth, cfg))
    write_truth(out, rows)
    return paths


def write_truth(out: Path, rows: list[dict[str, object]]) -> None:
    with open(out / "truth.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=TRUTH_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    log.debug("wrote %s (%d rows)", out / "truth.csv", len(rows))


def _run_family(cfg, out: Path, count: int, seed: int, objects: int | None) -> list[Path]:
    """Bin-picking family scenes: image i is drawn from `default_rng([seed, i])` (the same scene
    for the same seed and index, whatever the count)."""
    from agent.vision.camera.scene import render_random

    if cfg.workspace is None:
        raise PickcellError('[detector] kind = "learned" scenes need a [workspace] (the tray\'s markers)')
    if objects is not None and objects > 8:
        raise PickcellError(f"--objects must be at most 8 for the bin scenes, got {objects}")
    if out.suffix.lower() in IMAGE_SUFFIXES:
        if count != 1:
            raise PickcellError(f"--count {count} writes a dataset: give a directory for --out, not {out}")
        out.parent.mkdir(parents=True, exist_ok=True)
        img, _ = render_random(cfg, np.random.default_rng([seed, 0]), objects)
        write_image(out, img)
        return [out]
    out.mkdir(parents=True, exist_ok=True)
    digits = max(4, int(math.log10(count)) + 1)
    paths, rows = [], []
    for i in range(count):
        img, truth = render_random(cfg, np.random.default_rng([seed, i]), objects)
        name = f"scene_{i:0{digits}d}.png"
        write_image(out / name, img)
        paths.append(out / name)
        rows.extend(truth_rows(name, truth, cfg))
    write_truth(out, rows)
    return paths
