"""Random scenes of the bin-picking family (issue: parts of any colour in a tray, learned detector).

`sample_scene(cfg, rng)` draws one `render.Scene`: the camera pose (0.55–0.85 m from the workspace
centre along its optical axis, the axis up to 20° from the table normal, any roll, all four markers
in view), the table's colour and texture, the light (brightness 0.6–1.4, gradient up to 30 %
across the workspace, directional + ambient, mild specular), shadows cast by the parts in most scenes, the sensor (noise σ 0.5–3 grey
levels, blur σ 0.2–1 px) and 1–8 parts of the configured classes (`[[objects]]`), each within
±5 % of its nominal size, of random colour (white, black, grey aluminium, saturated, …; every
part at least 40 in one BGR channel from the table), at random positions and yaws inside the
markers' rectangle, at least 55 mm from every marker centre, touching allowed, never overlapping.

`render_random(cfg, rng)` = `render(cfg, sample_scene(cfg, rng), rng)`: the image and its truth.

Classes map onto solids through `ObjectSpec.resolved_shape`: "rod" (`width_m` = length,
`height_m` = diameter; a cap of another colour over 20–35 % of its length), "box" (`width_m` ×
`height_m` footprint, `thickness_m` high), "cylinder" (`width_m` diameter, `thickness_m` high).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from agent.vision.camera.parts import (
    Lighting,
    Material,
    Part,
    RenderTruth,
    Scene,
    TableLook,
    polygons_overlap,
)
from agent.vision.camera.render import render
from agent.vision.camera.synthetic import markers_in_view
from schemas.config import CellConfig, ObjectSpec
from schemas.errors import CameraError

MIN_CONTRAST = 40.0  # a part differs from the table by at least this in one BGR channel


@dataclass(frozen=True)
class FamilyRanges:
    """The ranges the scene family is drawn from (the issue's numbers)."""

    distance_m: tuple[float, float] = (0.55, 0.85)
    max_tilt_rad: float = math.radians(20.0)
    target_jitter_m: float = 0.01
    parts: tuple[int, int] = (1, 8)
    size_tolerance: float = 0.05
    cap_fraction: tuple[float, float] = (0.20, 0.35)
    marker_clearance_m: float = 0.055
    touching_probability: float = 0.35
    brightness: tuple[float, float] = (0.6, 1.4)
    max_gradient: float = 0.30
    ambient: tuple[float, float] = (0.35, 0.7)
    light_elevation_rad: tuple[float, float] = (math.radians(35.0), math.radians(88.0))
    noise_std: tuple[float, float] = (0.5, 3.0)
    blur_px: tuple[float, float] = (0.2, 1.0)
    texture_amplitude: tuple[float, float] = (0.01, 0.05)
    shadow_probability: float = 0.7  # scenes whose parts cast shadows (the rest: none, as a simple renderer)
    shadow: tuple[float, float] = (0.4, 1.0)  # the share of the direct light a shadow blocks


FAMILY = FamilyRanges()


# ----------------------------------------------------------------------------- workspace


def workspace_rect(cfg: CellConfig) -> tuple[float, float, float, float]:
    """(x_min, y_min, x_max, y_max) of the marker centres: the region parts lie in."""
    if cfg.workspace is None:
        raise CameraError("bin scenes need a [workspace] (the markers bound the tray)")
    xs = [m.x_m for m in cfg.workspace.markers]
    ys = [m.y_m for m in cfg.workspace.markers]
    return min(xs), min(ys), max(xs), max(ys)


def look_at_pose(target_xyz: Sequence[float], distance_m: float, tilt_rad: float, tilt_dir_rad: float,
                 roll_rad: float) -> np.ndarray:
    """T_table_camera of a camera `distance_m` from `target_xyz` along its optical axis, the axis
    `tilt_rad` from the table normal (the camera displaced towards `tilt_dir_rad`), rolled by `roll_rad`."""
    back = np.array([math.sin(tilt_rad) * math.cos(tilt_dir_rad), math.sin(tilt_rad) * math.sin(tilt_dir_rad),
                     math.cos(tilt_rad)])
    z = -back
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x0 = ref - (ref @ z) * z
    x0 /= np.linalg.norm(x0)
    y0 = np.cross(z, x0)
    x = math.cos(roll_rad) * x0 + math.sin(roll_rad) * y0
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, y, z
    T[:3, 3] = np.asarray(target_xyz, float) + distance_m * back
    return T


def sample_camera_pose(cfg: CellConfig, rng: np.random.Generator, ranges: FamilyRanges = FAMILY,
                       max_tries: int = 2000) -> np.ndarray:
    """A camera pose of the family with all markers in view (rejection sampling)."""
    x0, y0, x1, y1 = workspace_rect(cfg)
    for _ in range(max_tries):
        d = float(rng.uniform(*ranges.distance_m))
        tilt = ranges.max_tilt_rad * math.sqrt(float(rng.uniform()))  # uniform over the cone's cap
        j = ranges.target_jitter_m
        target = ((x0 + x1) / 2 + rng.uniform(-j, j), (y0 + y1) / 2 + rng.uniform(-j, j), 0.0)
        T = look_at_pose(target, d, tilt, float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(-math.pi, math.pi)))
        if markers_in_view(cfg, T):
            return T
    raise CameraError(f"no camera pose in {max_tries} tries sees all markers (workspace too large for the lens?)")


# ----------------------------------------------------------------------------- materials


def _hsv_to_bgr(h: float, s: float, v: float) -> tuple[float, float, float]:
    px = np.array([[[h % 180, np.clip(s, 0, 255), np.clip(v, 0, 255)]]], np.uint8)
    b, g, r = cv2.cvtColor(px, cv2.COLOR_HSV2BGR)[0, 0]
    return float(b), float(g), float(r)


def sample_table(rng: np.random.Generator, ranges: FamilyRanges = FAMILY) -> TableLook:
    kind = rng.choice(["grey", "black", "colour", "beige", "light"], p=[0.3, 0.15, 0.3, 0.15, 0.1])
    if kind == "grey":
        bgr = _hsv_to_bgr(rng.uniform(0, 180), rng.uniform(0, 25), rng.uniform(60, 190))
    elif kind == "black":
        bgr = _hsv_to_bgr(rng.uniform(0, 180), rng.uniform(0, 40), rng.uniform(15, 50))
    elif kind == "colour":
        bgr = _hsv_to_bgr(rng.uniform(0, 180), rng.uniform(70, 220), rng.uniform(50, 200))
    elif kind == "beige":
        bgr = _hsv_to_bgr(rng.uniform(12, 28), rng.uniform(30, 100), rng.uniform(150, 225))
    else:
        bgr = _hsv_to_bgr(rng.uniform(0, 180), rng.uniform(0, 30), rng.uniform(190, 225))
    return TableLook(bgr=bgr, texture_amplitude=float(rng.uniform(*ranges.texture_amplitude)),
                     texture_scale_m=float(rng.choice([0.002, 0.004, 0.008])), texture_seed=int(rng.integers(4)),
                     texture_offset_m=(float(rng.uniform(0, 1.0)), float(rng.uniform(0, 1.0))))


def sample_material(rng: np.random.Generator) -> Material:
    """A part's surface: saturated plastic, white, black, bare aluminium grey or a muted colour."""
    kind = rng.choice(["saturated", "white", "black", "aluminium", "muted"], p=[0.4, 0.13, 0.15, 0.2, 0.12])
    if kind == "saturated":
        bgr = _hsv_to_bgr(rng.uniform(0, 180), rng.uniform(150, 255), rng.uniform(110, 240))
        return Material(bgr, float(rng.uniform(0.03, 0.12)), float(rng.uniform(15, 40)))
    if kind == "white":
        bgr = _hsv_to_bgr(rng.uniform(0, 180), rng.uniform(0, 20), rng.uniform(205, 245))
        return Material(bgr, float(rng.uniform(0.03, 0.10)), float(rng.uniform(10, 30)))
    if kind == "black":
        bgr = _hsv_to_bgr(rng.uniform(0, 180), rng.uniform(0, 30), rng.uniform(12, 45))
        return Material(bgr, float(rng.uniform(0.05, 0.15)), float(rng.uniform(15, 40)))
    if kind == "aluminium":
        bgr = _hsv_to_bgr(rng.uniform(95, 115), rng.uniform(0, 25), rng.uniform(140, 200))
        return Material(bgr, float(rng.uniform(0.15, 0.35)), float(rng.uniform(20, 60)))
    bgr = _hsv_to_bgr(rng.uniform(0, 180), rng.uniform(40, 140), rng.uniform(60, 200))
    return Material(bgr, float(rng.uniform(0.03, 0.12)), float(rng.uniform(10, 30)))


def contrast(a: Sequence[float], b: Sequence[float]) -> float:
    """The largest per-channel BGR difference."""
    return float(np.max(np.abs(np.asarray(a, float) - np.asarray(b, float))))


def sample_contrasting(rng: np.random.Generator, *others: Sequence[float], max_tries: int = 200) -> Material:
    """A material at least `MIN_CONTRAST` from every colour in `others`."""
    for _ in range(max_tries):
        m = sample_material(rng)
        if all(contrast(m.bgr, o) >= MIN_CONTRAST for o in others):
            return m
    raise CameraError("could not draw a part colour that contrasts with the table")


def sample_light(cfg: CellConfig, rng: np.random.Generator, ranges: FamilyRanges = FAMILY) -> Lighting:
    x0, y0, x1, y1 = workspace_rect(cfg)
    el = float(rng.uniform(*ranges.light_elevation_rad))
    az = float(rng.uniform(-math.pi, math.pi))
    gdir = float(rng.uniform(-math.pi, math.pi))
    span = abs((x1 - x0) * math.cos(gdir)) + abs((y1 - y0) * math.sin(gdir))
    return Lighting(brightness=float(rng.uniform(*ranges.brightness)), ambient=float(rng.uniform(*ranges.ambient)),
                    direction=(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)),
                    gradient=float(rng.uniform(0.0, ranges.max_gradient)), gradient_dir_rad=gdir,
                    gradient_centre_xy=((x0 + x1) / 2, (y0 + y1) / 2), gradient_span_m=max(span, 1e-3),
                    shadow=float(rng.uniform(*ranges.shadow)) if rng.uniform() < ranges.shadow_probability else 0.0)


# ----------------------------------------------------------------------------- parts


def part_of(spec: ObjectSpec, x_m: float, y_m: float, yaw_rad: float, body: Material, *, scale=(1.0, 1.0, 1.0),
            cap: Material | None = None, cap_fraction: float = 0.0, base_z_m: float = 0.0) -> Part:
    """The solid of a configured class, `scale` (length, width, height) applied to its nominal size."""
    shape = spec.resolved_shape
    sl, sw, sh = scale
    if shape == "rod":
        d = spec.height_m * sw
        return Part(spec.name, "rod", x_m, y_m, yaw_rad, spec.width_m * sl, d, d, body, cap, cap_fraction, base_z_m)
    if shape == "cylinder":
        d = spec.width_m * sl
        return Part(spec.name, "cylinder", x_m, y_m, yaw_rad, d, d, spec.thickness_m * sh, body, None, 0.0, base_z_m)
    return Part(spec.name, "box", x_m, y_m, yaw_rad, spec.width_m * sl, spec.height_m * sw, spec.thickness_m * sh,
                body, None, 0.0, base_z_m)


def _point_polygon_distance(pt: np.ndarray, poly: np.ndarray) -> float:
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", pt - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0, 1)
    closest = a + t[:, None] * ab
    d = float(np.min(np.linalg.norm(closest - pt, axis=1)))
    # inside a convex CCW polygon: every cross product >= 0
    cross = ab[:, 0] * (pt[1] - a[:, 1]) - ab[:, 1] * (pt[0] - a[:, 0])
    return 0.0 if np.all(cross >= 0) else d


def placement_ok(cfg: CellConfig, part: Part, placed: Sequence[Part], ranges: FamilyRanges = FAMILY) -> bool:
    """Inside the markers' rectangle, clear of every marker centre by `marker_clearance_m`, not
    overlapping a placed part (touching is fine)."""
    x0, y0, x1, y1 = workspace_rect(cfg)
    poly = part.footprint_xy()
    if poly[:, 0].min() < x0 or poly[:, 0].max() > x1 or poly[:, 1].min() < y0 or poly[:, 1].max() > y1:
        return False
    for m in cfg.workspace.markers:
        if _point_polygon_distance(np.array([m.x_m, m.y_m]), poly) < ranges.marker_clearance_m:
            return False
    return not any(polygons_overlap(poly, q.footprint_xy()) for q in placed)


def _touching(part: Part, other: Part, direction_rad: float) -> Part:
    """`part` moved along `direction_rad` from `other`'s centre to the nearest non-overlapping
    distance (a gap of < 0.05 mm: touching)."""
    ux, uy = math.cos(direction_rad), math.sin(direction_rad)
    lo, hi = 0.0, (math.hypot(part.length_m, part.width_m) + math.hypot(other.length_m, other.width_m)) / 2 + 1e-3
    for _ in range(20):
        mid = (lo + hi) / 2
        cand = replace(part, x_m=other.x_m + mid * ux, y_m=other.y_m + mid * uy)
        if polygons_overlap(cand.footprint_xy(), other.footprint_xy()):
            lo = mid
        else:
            hi = mid
    return replace(part, x_m=other.x_m + hi * ux, y_m=other.y_m + hi * uy)


def place_parts(cfg: CellConfig, rng: np.random.Generator, parts: Sequence[Part], placed: Sequence[Part] = (),
                ranges: FamilyRanges = FAMILY, max_tries: int = 300,
                extra_ok: Callable[[Part, Sequence[Part]], bool] | None = None) -> list[Part]:
    """Give each part of `parts` a random position and yaw among `placed` (those keep theirs):
    inside the workspace, clear of the markers, some touching a neighbour, none overlapping (and
    `extra_ok(candidate, placed)` where given). Parts that find no room in `max_tries` are left out."""
    x0, y0, x1, y1 = workspace_rect(cfg)
    out = list(placed)
    for p in parts:
        for _ in range(max_tries):
            cand = replace(p, yaw_rad=float(rng.uniform(-math.pi, math.pi)),
                           x_m=float(rng.uniform(x0, x1)), y_m=float(rng.uniform(y0, y1)))
            if out and rng.uniform() < ranges.touching_probability:
                other = out[int(rng.integers(len(out)))]
                cand = _touching(cand, other, float(rng.uniform(-math.pi, math.pi)))
            if placement_ok(cfg, cand, out, ranges) and (extra_ok is None or extra_ok(cand, out)):
                out.append(cand)
                break
    return out[len(placed):]


def sample_part(cfg: CellConfig, spec: ObjectSpec, rng: np.random.Generator, table_bgr: Sequence[float],
                ranges: FamilyRanges = FAMILY) -> Part:
    """A part of class `spec` (at the origin, yaw 0): its size within tolerance, its colours."""
    tol = ranges.size_tolerance
    scale = tuple(float(s) for s in rng.uniform(1 - tol, 1 + tol, size=3))
    body = sample_contrasting(rng, table_bgr)
    cap, frac = None, 0.0
    if spec.resolved_shape == "rod":
        cap = sample_contrasting(rng, table_bgr, body.bgr)
        frac = float(rng.uniform(*ranges.cap_fraction))
    return part_of(spec, 0.0, 0.0, 0.0, body, scale=scale, cap=cap, cap_fraction=frac)


def sample_scene(cfg: CellConfig, rng: np.random.Generator, n_parts: int | None = None,
                 labels: Sequence[str] | None = None, ranges: FamilyRanges = FAMILY) -> Scene:
    """One random scene of the family. `n_parts` (default 1–8 at random) parts of classes drawn
    from `labels` (default: every configured object). A crowded draw may hold fewer parts than asked."""
    specs = [cfg.object(n) for n in labels] if labels is not None else list(cfg.objects)
    if not specs:
        raise CameraError("bin scene: no objects configured")
    T = sample_camera_pose(cfg, rng, ranges)
    table = sample_table(rng, ranges)
    light = sample_light(cfg, rng, ranges)
    n = int(rng.integers(ranges.parts[0], ranges.parts[1] + 1)) if n_parts is None else n_parts
    todo = [sample_part(cfg, specs[int(rng.integers(len(specs)))], rng, table.bgr, ranges) for _ in range(n)]
    parts = place_parts(cfg, rng, todo, (), ranges)
    return Scene(T_table_camera=T, parts=tuple(parts), table=table, light=light,
                 noise_std=float(rng.uniform(*ranges.noise_std)), blur_px=float(rng.uniform(*ranges.blur_px)))


def render_random(cfg: CellConfig, rng: np.random.Generator, n_parts: int | None = None,
                  labels: Sequence[str] | None = None) -> tuple[np.ndarray, RenderTruth]:
    """One random scene of the family, rendered: (BGR uint8 image, truth)."""
    scene = sample_scene(cfg, rng, n_parts, labels)
    return render(cfg, scene, rng)
