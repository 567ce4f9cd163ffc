"""The network's output -> rotated boxes in the workspace plane, and rotated NMS. Pure numpy.

The network's one output is (1, C + 6, h, w) at stride `stride` px of the rectified image:
C class heatmaps (after a sigmoid), then per cell the offset (dx, dy) from the cell's centre to
the part's centre in cells (rectified image axes: columns, rows), the footprint's log length and
log width in cells, and (cos 2θ, sin 2θ) of the long axis' yaw θ in the workspace frame. A part
is a local maximum of its class heatmap (3 × 3); overlapping boxes (rotated IoU above `nms_iou`)
keep only the best scoring one, across classes (parts are never stacked).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from agent.vision.learned.rectify import RectifiedGrid

HEAD_CHANNELS = 6  # dx, dy, log length, log width, cos 2θ, sin 2θ
MAX_CANDIDATES = 64


@dataclass(frozen=True)
class Box:
    """A rotated footprint in the workspace plane z = 0 of the rectified image."""

    class_index: int
    score: float
    x_m: float
    y_m: float
    length_m: float  # along yaw_rad (the long axis)
    width_m: float
    yaw_rad: float  # in (−π/2, π/2]

    def corners_m(self) -> np.ndarray:
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        u, v = np.array([c, s]) * self.length_m / 2, np.array([-s, c]) * self.width_m / 2
        p = np.array([self.x_m, self.y_m])
        return np.array([p + u + v, p - u + v, p - u - v, p + u - v])


def wrap_half(theta: float) -> float:
    """An angle of a line (π-periodic) into (−π/2, π/2]."""
    t = math.fmod(theta, math.pi)
    if t <= -math.pi / 2:
        t += math.pi
    elif t > math.pi / 2:
        t -= math.pi
    return t


def decode(out: np.ndarray, grid: RectifiedGrid, stride: int, n_classes: int, min_score: float,
           max_candidates: int = MAX_CANDIDATES) -> list[Box]:
    """Local maxima of the heatmaps scoring at least `min_score` -> boxes, best first (no NMS)."""
    o = out[0] if out.ndim == 4 else out
    heat = o[:n_classes]
    boxes: list[Box] = []
    kernel = np.ones((3, 3), np.uint8)
    cands = []
    for c in range(n_classes):
        h = np.ascontiguousarray(heat[c], np.float32)
        peak = (h >= cv2.dilate(h, kernel)) & (h >= min_score)
        rows, cols = np.nonzero(peak)
        cands += [(float(h[r, q]), c, r, q) for r, q in zip(rows, cols, strict=True)]
    cands.sort(reverse=True)
    cell_m = grid.m_per_px * stride
    for score, c, r, q in cands[:max_candidates]:
        dx, dy, ll, lw, c2, s2 = (float(v) for v in o[n_classes:n_classes + HEAD_CHANNELS, r, q])
        col = (q + 0.5 + dx) * stride - 0.5
        row = (r + 0.5 + dy) * stride - 0.5
        x, y = grid.to_workspace(col, row)
        length, width = math.exp(min(ll, 6.0)) * cell_m, math.exp(min(lw, 6.0)) * cell_m
        yaw = 0.5 * math.atan2(s2, c2)
        if width > length:
            length, width, yaw = width, length, yaw + math.pi / 2
        boxes.append(Box(class_index=c, score=score, x_m=float(x), y_m=float(y), length_m=length,
                         width_m=width, yaw_rad=wrap_half(yaw)))
    return boxes


def rotated_iou(a: Box, b: Box) -> float:
    """Intersection over union of two rotated footprints."""
    if math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) > (math.hypot(a.length_m, a.width_m)
                                                    + math.hypot(b.length_m, b.width_m)) / 2:
        return 0.0
    ra = ((a.x_m, a.y_m), (a.length_m, a.width_m), math.degrees(a.yaw_rad))
    rb = ((b.x_m, b.y_m), (b.length_m, b.width_m), math.degrees(b.yaw_rad))
    # in mm: cv2's intersection works in float32 and has an absolute tolerance
    scale = 1000.0
    ra = ((ra[0][0] * scale, ra[0][1] * scale), (ra[1][0] * scale, ra[1][1] * scale), ra[2])
    rb = ((rb[0][0] * scale, rb[0][1] * scale), (rb[1][0] * scale, rb[1][1] * scale), rb[2])
    kind, pts = cv2.rotatedRectangleIntersection(ra, rb)
    if kind == cv2.INTERSECT_NONE or pts is None or len(pts) < 3:
        return 0.0
    inter = float(cv2.contourArea(cv2.convexHull(pts)))
    union = ra[1][0] * ra[1][1] + rb[1][0] * rb[1][1] - inter
    return inter / union if union > 0 else 0.0


def nms(boxes: list[Box], iou_threshold: float) -> list[Box]:
    """Greedy rotated non-maximum suppression (best score first), across classes."""
    kept: list[Box] = []
    for b in sorted(boxes, key=lambda b: -b.score):
        if all(rotated_iou(b, k) <= iou_threshold for k in kept):
            kept.append(b)
    return kept
