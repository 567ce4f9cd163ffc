"""Grasp selection among several parts in one frame (pure: a frame and the config in, a choice out).

A parallel gripper closes **across a part's narrow side**: for a bar or a rod the closing axis is
perpendicular to the long axis; for a puck (a cylinder standing on its face) any direction is
across its diameter. Footprints are taken in the x-y plane of the detection's frame (the table for
the workspace frame; about the table for a camera looking down): the size along `yaw_rad` is the
detection's `width_m` (the configured `width_m` when the detector does not measure it), the size
across it the detection's `height_m` (else the configured `height_m`).

The gripper's footprint at the grasp (`[gripper]`): with the jaws open to `max_opening_m`, each
finger (`finger_depth_m` along the closing axis, `finger_width_m` across it) comes down outside
the part and closes onto it, so the **finger region** on each side is the strip it sweeps, from the
part's side (narrow/2 from the centre) to the finger's outer face (max_opening/2 + finger_depth),
`finger_width_m` wide. A part is pickable when it is narrower than the opening and every other
detection's footprint stays at least `MIN_CLEARANCE_M` outside both finger regions.

`choose_grasp` keeps the detections of the delivery's label, drops those that are not pickable,
and takes the settled, then the most confident, of the rest. For a puck the wrist's current yaw is
tried first (no wrist turn); when a neighbour is in the way, the clear direction with the most room
(in `PUCK_YAW_STEP_RAD` steps) is taken. When none is pickable it says why, for the best candidate:
"no clear grasp: nearest neighbour 4 mm inside the finger region".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from robot.planner import T_base_frame, wrist_yaw_rad
from schemas import frames
from schemas.config import CellConfig, GripperConfig, ObjectSpec
from schemas.vision import Detection, DetectionFrame

MIN_CLEARANCE_M = 0.001  # between a neighbour and the finger region (detection noise, finger play)
PUCK_YAW_STEP_RAD = math.radians(15.0)


@dataclass(frozen=True)
class PartFootprint:
    """A detection's outline in its frame's x-y plane: a rectangle `along_m` long in the direction
    `yaw_rad` and `across_m` wide, or a circle of diameter `along_m`."""

    x_m: float
    y_m: float
    yaw_rad: float
    along_m: float
    across_m: float
    round: bool

    @property
    def narrow_m(self) -> float:
        return min(self.along_m, self.across_m)

    @property
    def narrow_axis_rad(self) -> float:
        """The direction across the narrow side (the closing direction) in the frame."""
        return self.yaw_rad if self.along_m <= self.across_m else self.yaw_rad + math.pi / 2


@dataclass(frozen=True)
class GraspChoice:
    """The detection to pick and the closing direction in the detection's frame (None: any — a
    puck with the wrist's current yaw clear; the planner keeps the wrist)."""

    detection: Detection
    closing_yaw_rad: float | None
    clearance_m: float  # the nearest neighbour's distance outside the finger region (inf: none near)


@dataclass(frozen=True)
class NoGrasp:
    reason: str
    final: bool  # every detection involved is settled: a newer frame will say the same


def footprint(det: Detection, spec: ObjectSpec | None) -> PartFootprint:
    along = det.width_m if det.width_m is not None else (spec.width_m if spec is not None else 0.0)
    across = det.height_m if det.height_m is not None else (spec.height_m if spec is not None else along)
    round_ = spec is not None and spec.resolved_shape == "cylinder"
    if round_:
        along = across = (along + across) / 2 if det.height_m is not None else along
    return PartFootprint(float(det.position_m[0]), float(det.position_m[1]), float(det.yaw_rad),
                         float(along), float(across), round_)


# ----------------------------------------------------------------------------- geometry


def _rect_corners(cx: float, cy: float, yaw: float, half_u: float, half_v: float,
                  u0: float = 0.0) -> np.ndarray:
    """Corners of a rectangle centred at (cx, cy) + u0 along `yaw`, half-sizes along/across `yaw`."""
    c, s = math.cos(yaw), math.sin(yaw)
    u = np.array([c, s])
    v = np.array([-s, c])
    centre = np.array([cx, cy]) + u0 * u
    return np.array([centre + a * half_u * u + b * half_v * v for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))])


def finger_regions(part: PartFootprint, closing_yaw_rad: float, g: GripperConfig) -> list[np.ndarray]:
    """The two strips the fingers sweep (corner arrays, frame x-y), one each side of the part."""
    inner = part.narrow_m / 2
    outer = g.max_opening_m / 2 + g.finger_depth_m
    half_u, mid = (outer - inner) / 2, (outer + inner) / 2
    return [_rect_corners(part.x_m, part.y_m, closing_yaw_rad, half_u, g.finger_width_m / 2, sign * mid)
            for sign in (1.0, -1.0)]


def _axes(poly: np.ndarray) -> list[np.ndarray]:
    out = []
    for i in range(len(poly)):
        e = poly[(i + 1) % len(poly)] - poly[i]
        n = np.array([-e[1], e[0]])
        norm = float(np.linalg.norm(n))
        if norm > 0:
            out.append(n / norm)
    return out


def signed_distance_polygons(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between two convex polygons; negative when they overlap: minus the depth of the
    overlap (the shortest translation that separates them, by the separating axes)."""
    depth = math.inf
    separated = False
    for axis in _axes(a) + _axes(b):
        pa, pb = a @ axis, b @ axis
        overlap = min(pa.max() - pb.min(), pb.max() - pa.min())
        if overlap <= 0:
            separated = True
            break
        depth = min(depth, overlap)
    if not separated:
        return -depth
    return min(_points_to_edges(a, b), _points_to_edges(b, a))


def _points_to_edges(pts: np.ndarray, poly: np.ndarray) -> float:
    """The smallest distance from any of `pts` (N, 2) to any edge of `poly` (M, 2), vectorized."""
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a  # (M, 2)
    ap = pts[:, None, :] - a[None, :, :]  # (N, M, 2)
    t = np.clip(np.einsum("nmk,mk->nm", ap, ab) / np.maximum(np.einsum("mk,mk->m", ab, ab), 1e-30), 0.0, 1.0)
    d = ap - t[:, :, None] * ab[None, :, :]
    return float(np.sqrt(np.min(np.einsum("nmk,nmk->nm", d, d))))


def signed_distance_point_polygon(p: np.ndarray, poly: np.ndarray) -> float:
    """Distance from a point to a convex polygon (either winding); negative inside."""
    d = _points_to_edges(np.asarray(p, float).reshape(1, 2), poly)
    inside = all(np.dot(p - poly[i], n) <= 0 for i, n in enumerate(_outward_normals(poly)))
    return -d if inside else d


def _outward_normals(poly: np.ndarray) -> list[np.ndarray]:
    c = poly.mean(axis=0)
    out = []
    for i in range(len(poly)):
        e = poly[(i + 1) % len(poly)] - poly[i]
        n = np.array([e[1], -e[0]])
        if np.dot(n, poly[i] - c) < 0:
            n = -n
        out.append(n / max(float(np.linalg.norm(n)), 1e-30))
    return out


def distance_to_region(other: PartFootprint, region: np.ndarray) -> float:
    """How far a neighbour's footprint is outside a finger region (negative: that deep inside)."""
    if other.round:
        return signed_distance_point_polygon(np.array([other.x_m, other.y_m]), region) - other.along_m / 2
    poly = _rect_corners(other.x_m, other.y_m, other.yaw_rad, other.along_m / 2, other.across_m / 2)
    return signed_distance_polygons(poly, region)


def clearance_m(part: PartFootprint, closing_yaw_rad: float, neighbours: Sequence[PartFootprint],
                g: GripperConfig) -> float:
    """The nearest neighbour's distance outside the finger regions (inf with no neighbour)."""
    regions = finger_regions(part, closing_yaw_rad, g)
    reach = math.hypot(g.max_opening_m / 2 + g.finger_depth_m, g.finger_width_m / 2)  # regions within this of the centre
    best = math.inf
    for other in sorted(neighbours, key=lambda o: math.hypot(o.x_m - part.x_m, o.y_m - part.y_m)):  # near first
        # a cheap lower bound first: centre distance less both bounding radii
        r_other = other.along_m / 2 if other.round else math.hypot(other.along_m, other.across_m) / 2
        if math.hypot(other.x_m - part.x_m, other.y_m - part.y_m) - reach - r_other >= best:
            continue
        for r in regions:
            best = min(best, distance_to_region(other, r))
    return best


# ----------------------------------------------------------------------------- the choice


def _wrist_yaw_in_frame(frame_id: str, cfg: CellConfig, tcp_pose: Sequence[float]) -> float | None:
    """The wrist's closing direction (tool +x) as a yaw in the detection frame's x-y plane."""
    try:
        T = T_base_frame(frame_id, cfg.handeye)
    except ValueError:
        return None
    yaw_base = wrist_yaw_rad(tcp_pose)
    d_frame = np.linalg.inv(T)[:3, :3] @ frames.yaw_to_direction(yaw_base)
    if math.hypot(d_frame[0], d_frame[1]) < 1e-6:
        return None
    return math.atan2(d_frame[1], d_frame[0])


def _best_closing(part: PartFootprint, neighbours: Sequence[PartFootprint], g: GripperConfig,
                  wrist_yaw: float | None) -> tuple[float | None, float]:
    """(closing yaw or None for "keep the wrist", clearance) of the best direction for this part."""
    if not part.round:
        yaw = part.narrow_axis_rad
        return yaw, clearance_m(part, yaw, neighbours, g)
    if wrist_yaw is not None:
        c = clearance_m(part, wrist_yaw, neighbours, g)
        if c >= MIN_CLEARANCE_M:
            return None, c
    best: tuple[float | None, float] = (None, -math.inf)
    n = int(round(math.pi / PUCK_YAW_STEP_RAD))
    for k in range(n):  # a half turn covers every closing line
        yaw = k * PUCK_YAW_STEP_RAD
        c = clearance_m(part, yaw, neighbours, g)
        if c > best[1]:
            best = (yaw, c)
    return best


def _mm(x_m: float) -> str:
    v = abs(x_m) * 1e3
    return f"{v:.0f}" if v >= 1.5 else f"{v:.1f}"


def choose_grasp(frame: DetectionFrame, label: str | None, cfg: CellConfig,
                 tcp_pose: Sequence[float]) -> GraspChoice | NoGrasp | None:
    """The part of `label` (None: any) to pick in this frame and how to close on it, why none can
    be picked (`NoGrasp`), or None when the frame holds no detection of `label`."""
    dets = list(frame.detections)
    cands = [i for i, d in enumerate(dets) if label is None or d.label == label]
    if not cands:
        return None
    specs: dict[str, ObjectSpec | None] = {}
    for d in dets:
        if d.label not in specs:
            try:
                specs[d.label] = cfg.object(d.label)
            except KeyError:
                specs[d.label] = None
    prints = [footprint(d, specs[d.label]) for d in dets]
    finite = [all(math.isfinite(v) for v in (p.x_m, p.y_m, p.yaw_rad, p.along_m, p.across_m)) for p in prints]
    g = cfg.gripper
    wrist_yaw = _wrist_yaw_in_frame(frame.frame_id, cfg, tcp_pose)
    ok: list[GraspChoice] = []
    blocked: list[tuple[int, str, float]] = []  # (index, reason, clearance) of the unpickable ones
    for i in cands:
        d = dets[i]
        if specs[d.label] is None or not finite[i]:
            ok.append(GraspChoice(d, None, math.inf))  # the planner refuses it (unknown, non-finite), saying why
            continue
        part = prints[i]
        if part.narrow_m >= g.max_opening_m:
            blocked.append((i, f"{d.label} is {_mm(part.narrow_m)} mm across its narrow side, not narrower than "
                               f"[gripper] max_opening_m {_mm(g.max_opening_m)} mm", -math.inf))
            continue
        neighbours = [prints[j] for j in range(len(dets)) if j != i and finite[j]]
        yaw, c = _best_closing(part, neighbours, g, wrist_yaw)
        if c >= MIN_CLEARANCE_M:
            ok.append(GraspChoice(d, yaw, c))
        elif c < 0:
            blocked.append((i, f"nearest neighbour {_mm(c)} mm inside the finger region", c))
        else:
            blocked.append((i, f"nearest neighbour {_mm(c)} mm from the finger region "
                               f"(needs {_mm(MIN_CLEARANCE_M)} mm)", c))
    if ok:
        return max(ok, key=lambda ch: (ch.detection.settled, ch.detection.confidence))
    i, why, _ = max(blocked, key=lambda b: (b[2], dets[b[0]].confidence))
    d = dets[i]
    where = f"{d.label} at ({d.position_m[0]:.3f}, {d.position_m[1]:.3f}) m in the {frame.frame_id} frame"
    others = f"; {len(cands) - 1} other {label or 'part'}{'s' if len(cands) > 2 else ''} blocked too" \
        if len(cands) > 1 else ""
    return NoGrasp(f"no clear grasp: {why} ({where}{others})", final=all(x.settled for x in dets))
