"""Training the rotated-box network (torch; the `[train]` extra). Pure of I/O except the export.

Loss: the penalty-reduced focal loss of CenterNet on the class heatmaps (normalized by the number
of parts), and L1 on the regression channels weighted by the target Gaussian (offset, log size,
(cos 2θ, sin 2θ); no angle for pucks). AdamW with a cosine learning rate, batch norm.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from agent.vision.learned.data import PixelBox, augment, targets
from agent.vision.learned.net import STRIDE, RotatedBoxNet
from agent.vision.learned.rectify import RectifiedGrid
from agent.vision.learned.runner import MODEL_FORMAT


def focal_loss(logits: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = gt.eq(1).float()
    neg = 1.0 - pos
    pos_loss = torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = torch.log(1 - p) * p ** 2 * (1 - gt) ** 4 * neg
    n = pos.sum().clamp(min=1.0)
    return -(pos_loss.sum() + neg_loss.sum()) / n


def regression_loss(pred: torch.Tensor, reg: torch.Tensor, wts: torch.Tensor) -> torch.Tensor:
    w = wts[:, 0:1]
    wa = wts[:, 1:2]
    norm = w.sum().clamp(min=1.0)
    l_off = (torch.abs(pred[:, 0:2] - reg[:, 0:2]) * w).sum() / norm
    l_size = (torch.abs(pred[:, 2:4] - reg[:, 2:4]) * w).sum() / norm
    l_ang = (torch.abs(pred[:, 4:6] - reg[:, 4:6]) * wa).sum() / wa.sum().clamp(min=1.0)
    return l_off + l_size + l_ang


@dataclass
class TrainResult:
    model: RotatedBoxNet
    losses: list[float]
    seconds: float
    steps: int = 0


class ProgressBar:
    """A one-line progress bar on stderr (a TTY or a log file alike)."""

    def __init__(self, total: int, label: str, stream=sys.stderr, width: int = 30) -> None:
        self.total, self.label, self.stream, self.width = max(total, 1), label, stream, width
        self.n, self.t0, self._last = 0, time.monotonic(), -1.0
        self.tty = hasattr(stream, "isatty") and stream.isatty()

    def update(self, k: int = 1, note: str = "") -> None:
        self.n += k
        now = time.monotonic()
        if not self.tty and now - self._last < 10 and self.n < self.total:
            return
        self._last = now
        frac = self.n / self.total
        done = int(frac * self.width)
        el = now - self.t0
        eta = el / frac - el if frac > 0 else 0.0
        line = f"{self.label} [{'#' * done}{'.' * (self.width - done)}] {self.n}/{self.total} {el:5.0f}s eta {eta:4.0f}s {note}"
        self.stream.write(("\r" if self.tty else "") + line + ("" if self.tty else "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _lr_at(progress: float, max_lr: float, warmup: float = 0.1) -> float:
    """One cycle: linear warm-up to `max_lr`, then cosine down to 1/100 of it."""
    if progress < warmup:
        return max_lr * (0.04 + 0.96 * progress / warmup)
    t = min(1.0, (progress - warmup) / (1 - warmup))
    return max_lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * t)))


def train(samples: list[tuple[np.ndarray, list[PixelBox]]], n_classes: int, epochs: int, seed: int,
          batch: int = 16, lr: float = 3e-3, width: int = 32,
          progress: Callable[[str, int], ProgressBar] | None = None, max_seconds: float | None = None) -> TrainResult:
    """`epochs` passes, or fewer when `max_seconds` runs out first: the learning rate follows
    whichever of the two (steps done, time spent) is further along, so a time budget still ends
    with the schedule's low learning rate (a shared machine's speed is not known in advance)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = RotatedBoxNet(n_classes, width)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    steps_per_epoch = max(1, len(samples) // batch)
    total = epochs * steps_per_epoch
    H, W = samples[0][0].shape[:2]
    oh, ow = H // STRIDE, W // STRIDE
    losses = []
    t0 = time.monotonic()
    bar = progress("training", total) if progress else None
    step = 0
    done = False
    for ep in range(epochs):
        order = rng.permutation(len(samples))
        run = 0.0
        n_run = 0
        for b in range(steps_per_epoch):
            frac = step / total
            if max_seconds is not None:
                frac = max(frac, (time.monotonic() - t0) / max_seconds)
            if frac >= 1.0:
                done = True
                break
            for group in opt.param_groups:
                group["lr"] = _lr_at(frac, lr)
            idx = order[b * batch:(b + 1) * batch]
            xs, hs, rs, ws = [], [], [], []
            for i in idx:
                x, bs = augment(samples[i][0], samples[i][1], rng)
                h, r, w = targets(bs, n_classes, oh, ow, STRIDE)
                xs.append(x)
                hs.append(h)
                rs.append(r)
                ws.append(w)
            x = torch.from_numpy(np.stack(xs))
            y = model.raw(x)
            loss = focal_loss(y[:, :n_classes], torch.from_numpy(np.stack(hs))) + \
                regression_loss(y[:, n_classes:], torch.from_numpy(np.stack(rs)), torch.from_numpy(np.stack(ws)))
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            run += float(loss.detach())
            n_run += 1
            if bar:
                bar.update(1, f"epoch {ep + 1}/{epochs} loss {run / n_run:.3f}")
        if n_run:
            losses.append(run / n_run)
        if done:
            break
    if bar:
        bar.close()
    model.eval()
    return TrainResult(model=model, losses=losses, seconds=time.monotonic() - t0, steps=step)


def export_onnx(model: RotatedBoxNet, path, classes: list[str], grid: RectifiedGrid, extra: dict | None = None) -> None:
    """The ONNX file (legacy exporter, opset 17) with its metadata: the classes, the grid's
    resolution and the stride (checked against the config at start)."""
    import onnx

    model.eval()
    dummy = torch.zeros(1, 3, grid.height_px, grid.width_px)
    torch.onnx.export(model, dummy, str(path), dynamo=False, opset_version=17, input_names=["image"],
                      output_names=["heads"])
    m = onnx.load(str(path))
    meta = {"format": MODEL_FORMAT, "classes": json.dumps(classes), "m_per_px": repr(grid.m_per_px),
            "stride": str(STRIDE), **{k: str(v) for k, v in (extra or {}).items()}}
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    m.producer_name = "pickcell train detector"
    onnx.save(m, str(path))
