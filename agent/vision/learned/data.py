"""Training data: rendered scenes of the family, seen as the network sees them, and their targets.

`make_sample(cfg, grid, seed)` renders one random scene (`agent.vision.camera.scene`), finds the
markers as the pipeline does, rectifies the image onto the workspace grid and returns it with the
parts' boxes *as they appear* in that image: the rectification is at z = 0, so a part's top (rod:
its axis) appears displaced away from the camera's foot by the parallax of its height; the box is
that apparent footprint, the refinement (`agent.vision.learned.refine`) undoes the parallax.
`render_dataset` runs it in worker processes. `targets` builds the heatmap and regression targets
(TTFNet-style: elongated Gaussian centres, regression at every cell near the centre).
"""

from __future__ import annotations

import math
import multiprocessing as mp
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.vision.learned.decode import HEAD_CHANNELS
from agent.vision.learned.rectify import RectifiedGrid, Rectifier
from schemas.config import CellConfig


@dataclass(frozen=True)
class PixelBox:
    """A part's apparent footprint in the rectified image (px), yaw in the workspace frame."""

    class_index: int
    col: float
    row: float
    length_px: float
    width_px: float
    yaw_rad: float
    shape: str


def _seen_height_m(shape: str, height_m: float) -> float:
    """The height whose parallax the network sees: the top face; a rod's silhouette is its axis."""
    return height_m / 2 if shape == "rod" else height_m


def make_sample(cfg: CellConfig, grid: RectifiedGrid, seed: int) -> tuple[np.ndarray, list[PixelBox]]:
    from agent.vision.camera.scene import render_random
    from agent.vision.workspace import WorkspaceLocator

    rng = np.random.default_rng(seed)
    img, truth = render_random(cfg, rng)
    T_tc = np.asarray(truth.T_table_camera, float)
    pose = WorkspaceLocator(cfg).locate(img)
    T_cw = pose.T_camera_workspace if pose is not None else np.linalg.inv(T_tc)
    T_wc = np.linalg.inv(T_cw)
    C = T_wc[:3, 3]
    rect = Rectifier(cfg, grid).rectify(img, T_cw)
    names = [o.name for o in cfg.objects]
    boxes = []
    for o in truth.objects:
        x, y, _ = o.position_table_m
        h = _seen_height_m(o.shape, o.position_table_m[2])
        k = C[2] / (C[2] - h)  # z = h -> z = 0 along the ray from the camera centre
        px, py = C[0] + (x - C[0]) * k, C[1] + (y - C[1]) * k
        col, row = grid.to_pixel(px, py)
        boxes.append(PixelBox(class_index=names.index(o.label), col=float(col), row=float(row),
                              length_px=o.length_m * k / grid.m_per_px, width_px=o.width_m * k / grid.m_per_px,
                              yaw_rad=float(o.yaw_table_rad), shape=o.shape))
    return rect, boxes


def _work(args):
    cfg, grid, seed = args
    return make_sample(cfg, grid, seed)


def cache_key(cfg: CellConfig, grid: RectifiedGrid) -> str:
    """What a rendered sample depends on: the renderer's inputs from the config, the renderer's
    code, the grid, this format."""
    import hashlib

    from agent.vision.camera import render, scene, solids

    code = "".join(Path(m.__file__).read_text(encoding="utf-8") for m in (render, scene, solids))
    parts = [cfg.camera.model_dump_json(), cfg.workspace.model_dump_json() if cfg.workspace else "",
             *[o.model_dump_json() for o in cfg.objects], repr(grid), code, "sample-1"]
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()[:16]


def _save(path: Path, sample: tuple[np.ndarray, list[PixelBox]]) -> None:
    img, boxes = sample
    arr = np.array([[b.class_index, b.col, b.row, b.length_px, b.width_px, b.yaw_rad,
                     ["rod", "box", "cylinder"].index(b.shape)] for b in boxes], np.float64).reshape(-1, 7)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, image=img, boxes=arr)
    tmp.replace(path)


def _load(path: Path) -> tuple[np.ndarray, list[PixelBox]]:
    with np.load(path) as z:
        img, arr = z["image"], z["boxes"]
    return img, [PixelBox(int(r[0]), float(r[1]), float(r[2]), float(r[3]), float(r[4]), float(r[5]),
                          ("rod", "box", "cylinder")[int(r[6])]) for r in arr]


def render_dataset(cfg: CellConfig, grid: RectifiedGrid, seeds: list[int], workers: int = 2,
                   progress: Callable[[int], None] | None = None, cache_dir: Path | None = None
                   ) -> list[tuple[np.ndarray, list[PixelBox]]]:
    """`make_sample` for every seed, in `workers` processes (order kept). With `cache_dir`, each
    sample is kept there (under a key of what it depends on) and read back by a later run."""
    out: dict[int, tuple[np.ndarray, list[PixelBox]]] = {}
    folder = None
    if cache_dir is not None:
        folder = Path(cache_dir) / cache_key(cfg, grid)
        folder.mkdir(parents=True, exist_ok=True)
        for s in seeds:
            p = folder / f"{s}.npz"
            if p.is_file():
                try:
                    out[s] = _load(p)
                except (OSError, ValueError, KeyError):
                    continue
                if progress:
                    progress(1)
    todo = [s for s in seeds if s not in out]

    def keep(s: int, r) -> None:
        out[s] = r
        if folder is not None:
            _save(folder / f"{s}.npz", r)
        if progress:
            progress(1)

    if workers <= 1 or len(todo) <= 1:
        for s in todo:
            keep(s, make_sample(cfg, grid, s))
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            for s, r in zip(todo, pool.imap(_work, [(cfg, grid, s) for s in todo], chunksize=4), strict=True):
                keep(s, r)
    return [out[s] for s in seeds]


# ----------------------------------------------------------------------------- augmentation


def augment(img: np.ndarray, boxes: list[PixelBox], rng: np.random.Generator) -> tuple[np.ndarray, list[PixelBox]]:
    """Flips (boxes follow), channel permutation, per-channel gain, gamma, noise: colour agnostic."""
    H, W = img.shape[:2]
    out = img.astype(np.float32)
    bs = list(boxes)
    if rng.random() < 0.5:
        out = out[:, ::-1]
        bs = [PixelBox(b.class_index, W - 1 - b.col, b.row, b.length_px, b.width_px, math.pi - b.yaw_rad, b.shape)
              for b in bs]
    if rng.random() < 0.5:
        out = out[::-1]
        bs = [PixelBox(b.class_index, b.col, H - 1 - b.row, b.length_px, b.width_px, -b.yaw_rad, b.shape) for b in bs]
    out = out[..., rng.permutation(3)]
    if rng.random() < 0.2:
        out = np.repeat(out.mean(axis=2, keepdims=True), 3, axis=2)
    if rng.random() < 0.2:
        out = 255.0 - out
    gain = rng.uniform(0.7, 1.3, 3).astype(np.float32)
    gamma = float(rng.uniform(0.8, 1.25))
    out = 255.0 * (np.clip(out * gain, 0, 255) / 255.0) ** gamma
    out += rng.normal(0, rng.uniform(0, 3), out.shape).astype(np.float32)
    return np.ascontiguousarray(out.transpose(2, 0, 1)), bs


# ----------------------------------------------------------------------------- targets


def targets(boxes: list[PixelBox], n_classes: int, out_h: int, out_w: int, stride: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(heat (C, h, w), regression (6, h, w), weights (2, h, w): regression, angle) for one image."""
    heat = np.zeros((n_classes, out_h, out_w), np.float32)
    reg = np.zeros((HEAD_CHANNELS, out_h, out_w), np.float32)
    wts = np.zeros((2, out_h, out_w), np.float32)
    owner = np.zeros((out_h, out_w), np.float32)  # the Gaussian value of the cell's current owner
    qs, rs = np.meshgrid(np.arange(out_w, dtype=np.float32), np.arange(out_h, dtype=np.float32))
    alpha = 0.54
    for b in boxes:
        cx = (b.col + 0.5) / stride - 0.5  # in cells, centre of cell q at q
        cy = (b.row + 0.5) / stride - 0.5
        L, Wd = b.length_px / stride, b.width_px / stride
        su, sv = max(0.5, alpha * L / 6), max(0.5, alpha * Wd / 6)
        c, s = math.cos(b.yaw_rad), -math.sin(b.yaw_rad)  # the long axis in image axes (rows run towards −y)
        du, dv = qs - cx, rs - cy
        u = du * c + dv * s
        v = -du * s + dv * c
        g = np.exp(-0.5 * ((u / su) ** 2 + (v / sv) ** 2)).astype(np.float32)
        q0, r0 = int(round(cx)), int(round(cy))
        if 0 <= q0 < out_w and 0 <= r0 < out_h:
            g[r0, q0] = 1.0
        heat[b.class_index] = np.maximum(heat[b.class_index], g)
        take = (g > 0.3) & (g > owner)
        owner = np.where(take, g, owner)
        reg[0][take] = (cx - qs)[take]
        reg[1][take] = (cy - rs)[take]
        reg[2][take] = math.log(max(L, 1e-3))
        reg[3][take] = math.log(max(Wd, 1e-3))
        reg[4][take] = math.cos(2 * b.yaw_rad)
        reg[5][take] = math.sin(2 * b.yaw_rad)
        wts[0][take] = g[take]
        wts[1][take] = 0.0 if b.shape == "cylinder" else g[take]
    return heat, reg, wts


# ----------------------------------------------------------------------------- held-out scenes


def _eval_work(args):
    from agent.vision.camera.scene import render_random

    cfg, seed = args
    img, truth = render_random(cfg, np.random.default_rng(seed))
    return img, [(o.label, o.shape, tuple(o.position_table_m), float(o.yaw_table_rad), float(o.length_m),
                  float(o.width_m)) for o in truth.objects]


def render_scenes(cfg: CellConfig, seeds: list[int], workers: int = 2, progress: Callable[[int], None] | None = None):
    """Camera images of random scenes and their truth (label, shape, top centre, yaw, length, width)."""
    jobs = [(cfg, s) for s in seeds]
    if workers <= 1:
        out = []
        for j in jobs:
            out.append(_eval_work(j))
            if progress:
                progress(1)
        return out
    out = []
    with mp.get_context("spawn").Pool(workers) as pool:
        for r in pool.imap(_eval_work, jobs, chunksize=2):
            out.append(r)
            if progress:
                progress(1)
    return out
