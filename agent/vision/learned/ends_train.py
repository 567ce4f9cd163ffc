"""Training data, network and training of the end check (`ends`). Needs the `[train]` extra (torch).

Data (`end_samples`): one rendered scene of the family per seed (`default_rng([seed, i])`, seeds
chosen by the command apart from every other set), and around each long part in full view,
`PERTURBATIONS` measurements drawn off its true pose as the edge refinement goes wrong: turned up
to 1.5°, moved across up to 7 mm, each end moved along up to 13 mm (a shadow, a cap, an end face),
and half of them with their direction reversed. The crops are cut from the camera image with the
true camera pose, by the same `end_crops` the detector uses; the targets are the true end's
offset along the measurement's axis and the true axis's across, in each crop's frame.

Network (`EndNet`, plain `torch.nn`): five 3×3 convolutions (batch norm, ReLU; three of stride 2)
over the 4 × 48 × 80 input, then two linear layers to the 2 outputs (in units of
`TARGET_SCALE_M`). Loss: smooth L1 (β = 0.05). Augmentation: the crop mirrored across the axis
(and the across target negated), the colour channels permuted.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from agent.vision.learned.ends import (
    ACROSS_SAMPLES,
    ALONG_SAMPLES,
    ALONG_STEP_M,
    ENDS_FORMAT,
    TARGET_SCALE_M,
    CropGeometry,
    end_crops,
    long_classes,
    network_input,
)
from agent.vision.learned.refine import EdgeSampler
from schemas.config import CellConfig

PERTURBATIONS = 2  # measurements drawn around each part
MAX_TURN_RAD = math.radians(1.5)
MAX_ACROSS_M = 0.007
MAX_END_M = 0.013


def _scene_samples(args: tuple[CellConfig, int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from agent.vision.camera.scene import render_random

    cfg, seed, i = args
    img, truth = render_random(cfg, np.random.default_rng([seed, i]))
    T_camera_table = np.linalg.inv(np.asarray(truth.T_table_camera, float))
    sp = EdgeSampler(img, T_camera_table, cfg.camera.camera_matrix(), cfg.camera.dist_coeffs())
    classes = long_classes(cfg)
    rng = np.random.default_rng([seed, i, 1])
    crops, targets, labels = [], [], []
    for t in truth.objects:
        if not t.visible or t.label not in classes:
            continue
        geom = CropGeometry.of(cfg.object(t.label))
        c_true = np.array(t.position_table_m[:2], float)
        u_true = np.array([math.cos(t.yaw_table_rad), math.sin(t.yaw_table_rad)])
        for _ in range(PERTURBATIONS):
            yaw = t.yaw_table_rad + rng.uniform(-MAX_TURN_RAD, MAX_TURN_RAD) + (math.pi if rng.uniform() < 0.5 else 0.0)
            u = np.array([math.cos(yaw), math.sin(yaw)])
            v = np.array([-u[1], u[0]])
            ut = u_true if u_true @ u > 0 else -u_true
            plus_true, minus_true = c_true + ut * t.length_m / 2, c_true - ut * t.length_m / 2
            c = c_true + rng.uniform(-MAX_ACROSS_M, MAX_ACROSS_M) * v
            plus = c + ((plus_true - c) @ u + rng.uniform(-MAX_END_M, MAX_END_M)) * u
            minus = c + ((minus_true - c) @ u - rng.uniform(-MAX_END_M, MAX_END_M)) * u
            mid, length = (plus + minus) / 2, float((plus - minus) @ u)
            crops.append(end_crops(sp, geom, float(mid[0]), float(mid[1]), yaw, length))
            for sign, true_end in ((1.0, plus_true), (-1.0, minus_true)):
                end = mid + sign * length / 2 * u
                rel = c_true - end
                across = float((rel - (rel @ ut) * ut) @ v) / max(abs(float(ut @ u)), 1e-6)
                targets.append((sign * float((true_end - end) @ u), sign * across))
                labels.append(classes.index(t.label))
    if not crops:
        return (np.zeros((0, ACROSS_SAMPLES, ALONG_SAMPLES, 3), np.uint8), np.zeros((0, 2), np.float32),
                np.zeros(0, np.int64))
    return np.concatenate(crops), np.array(targets, np.float32), np.array(labels, np.int64)


def end_samples(cfg: CellConfig, seed: int, scenes: int, workers: int = 2,
                progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(crops (n, H, W, 3) uint8, targets (n, 2) m, class indices (n,)) from `scenes` renders."""
    jobs = [(cfg, seed, i) for i in range(scenes)]
    parts = []
    if workers <= 1:
        for j in jobs:
            parts.append(_scene_samples(j))
            if progress:
                progress(1)
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            for r in pool.imap(_scene_samples, jobs, chunksize=4):
                parts.append(r)
                if progress:
                    progress(1)
    return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
            np.concatenate([p[2] for p in parts]))


def _block(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class EndNet(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(_block(4, 16, 2), _block(16, 16, 1), _block(16, 32, 2), _block(32, 32, 1),
                                      _block(32, 64, 2))
        h, w = -(-ACROSS_SAMPLES // 8), -(-ALONG_SAMPLES // 8)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(64 * h * w, 64), nn.ReLU(inplace=True), nn.Linear(64, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


@dataclass
class EndTrainResult:
    model: EndNet
    seconds: float
    losses: list[float]


def train_ends(crops: np.ndarray, targets_m: np.ndarray, labels: np.ndarray, epochs: int, seed: int,
               batch: int = 128, max_lr: float = 3e-3, progress: Callable[[str, int], object] | None = None
               ) -> EndTrainResult:
    torch.manual_seed(seed)
    x_all = torch.from_numpy(network_input(crops, labels))
    y_all = torch.from_numpy((targets_m / TARGET_SCALE_M).astype(np.float32))
    model = EndNet()
    opt = torch.optim.AdamW(model.parameters(), lr=max_lr, weight_decay=1e-4)
    n = len(x_all)
    per_epoch = max(n // batch, 1)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr, total_steps=epochs * per_epoch)
    gen = torch.Generator().manual_seed(seed)
    losses: list[float] = []
    t0 = time.monotonic()
    for epoch in range(epochs):
        model.train()
        bar = progress(f"epoch {epoch + 1}/{epochs}", per_epoch) if progress else None
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        for k in range(per_epoch):
            idx = perm[k * batch:(k + 1) * batch]
            x, y = x_all[idx].clone(), y_all[idx].clone()
            flip = torch.rand(len(idx), generator=gen) < 0.5  # mirrored across the axis
            x[flip] = torch.flip(x[flip], dims=[2])
            y[flip, 1] = -y[flip, 1]
            x[:, :3] = x[:, torch.randperm(3, generator=gen)]
            loss = nn.functional.smooth_l1_loss(model(x), y, beta=0.05)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss)
            if bar is not None:
                bar.update(1, f"loss {float(loss):.4f}")  # type: ignore[attr-defined]
        if bar is not None:
            bar.close()  # type: ignore[attr-defined]
        losses.append(total / per_epoch)
    model.eval()
    return EndTrainResult(model=model, seconds=time.monotonic() - t0, losses=losses)


def predict_m(model: EndNet, crops: np.ndarray, labels: np.ndarray) -> np.ndarray:
    model.eval()
    x = torch.from_numpy(network_input(crops, labels))
    with torch.no_grad():
        return torch.cat([model(x[i:i + 512]) for i in range(0, len(x), 512)]).numpy().astype(np.float64) * TARGET_SCALE_M


def export_ends_onnx(model: EndNet, path, cfg: CellConfig, extra: dict | None = None) -> None:
    """The ONNX file (legacy exporter, opset 17, batch size free) with its metadata: the long
    classes, their crop geometry, the crop size (checked against the config at start)."""
    import onnx

    model.eval()
    dummy = torch.zeros(2, 4, ACROSS_SAMPLES, ALONG_SAMPLES)
    torch.onnx.export(model, dummy, str(path), dynamo=False, opset_version=17, input_names=["crops"],
                      output_names=["ends"], dynamic_axes={"crops": {0: "n"}, "ends": {0: "n"}})
    m = onnx.load(str(path))
    classes = long_classes(cfg)
    crops = {name: vars(CropGeometry.of(cfg.object(name))) for name in classes}
    meta = {"format": ENDS_FORMAT, "classes": json.dumps(classes), "crops": json.dumps(crops),
            "across_samples": str(ACROSS_SAMPLES), "along_samples": str(ALONG_SAMPLES),
            "along_step_m": repr(ALONG_STEP_M), **{k: str(v) for k, v in (extra or {}).items()}}
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    m.producer_name = "pickcell train ends"
    onnx.save(m, str(path))
