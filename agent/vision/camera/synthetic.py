"""The synthetic camera: renders a table with pucks, bars and ArUco markers through a known camera
pose and lens, and knows the ground truth of every object it renders.

Rendering is exact ray casting, not a drawing tuned to the detector (`agent.vision.camera.render`):
each pixel's ray (lens distortion inverted, so the image is distorted exactly as
`cv2.projectPoints` distorts) is intersected with the table plane, the markers and every object's
solid (a cylinder or a box standing on the table, a rod lying on it) together, the nearest surface
winning; pixels on an edge are cast again with `SUPERSAMPLE`² sub-samples and averaged
(anti-aliasing), then lighting gradient, optical blur and sensor noise.

Frames: the **table frame** has the table surface at z = 0 and +z up towards the camera; in the
simulated cell it is the robot base frame. `T_table_camera` maps camera-frame points into it.
ArUco markers lie on the table (z = 0) at their configured centres, axis-aligned (a marker's top
edge towards table +y), so with a `[workspace]` table the workspace frame *is* the table frame.
Objects rest on the table: the seen (top) face is at z = `thickness_m`; set the workspace's
`surface_offset_m` to that height for the parallax correction to match.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from agent.vision.camera.base import Frame
from schemas.base import now_ns
from schemas.config import CellConfig, ObjectSpec, SyntheticObject
from schemas.errors import CameraError

SUPERSAMPLE = 8  # sub-samples per side of each edge pixel (64 per pixel)
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)


@dataclass(frozen=True)
class SceneObject:
    """An object in the table frame: its spec, the centre of its footprint (x_m, y_m) and its yaw
    (rad, about table +z from +x to the width direction). `base_z_m` lifts it off the table."""

    spec: ObjectSpec
    x_m: float
    y_m: float
    yaw_rad: float = 0.0
    base_z_m: float = 0.0

    @property
    def top_z_m(self) -> float:
        return self.base_z_m + self.spec.thickness_m


@dataclass(frozen=True)
class ObjectTruth:
    """Ground truth of one rendered object. Positions are the centre of the seen (top) face."""

    label: str
    shape: str
    position_table_m: tuple[float, float, float]
    yaw_table_rad: float
    position_camera_m: tuple[float, float, float]
    yaw_camera_rad: float  # yaw of the width direction projected onto the camera's x-y plane
    pixel_uv: tuple[float, float]  # projected face centre in the (distorted) image
    visible: bool  # the whole object lies inside the image


@dataclass(frozen=True)
class SceneTruth:
    T_table_camera: np.ndarray
    objects: tuple[ObjectTruth, ...] = ()
    markers_px: dict[int, tuple[float, float]] = field(default_factory=dict)  # projected centres


# ----------------------------------------------------------------------------- helpers


def default_color_bgr(spec: ObjectSpec) -> tuple[int, int, int]:
    """The render colour of an object: `color_bgr`, else the middle of its first HSV range."""
    if spec.color_bgr is not None:
        return spec.color_bgr
    h_lo, s_lo, v_lo, h_hi, s_hi, v_hi = spec.hsv[0]
    hsv = np.array([[[(h_lo + h_hi) // 2, (s_lo + 2 * s_hi) // 3, (v_lo + 2 * v_hi) // 3]]], np.uint8)
    b, g, r = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


def yaw_in_camera(T_table_camera: np.ndarray, yaw_table_rad: float) -> float:
    """Yaw of a table-plane direction seen in the camera frame (a direction: rotated, not added)."""
    d_table = np.array([math.cos(yaw_table_rad), math.sin(yaw_table_rad), 0.0])
    d_cam = T_table_camera[:3, :3].T @ d_table
    return math.atan2(d_cam[1], d_cam[0])


@functools.lru_cache(maxsize=8)
def _normalized_grid(K_key: tuple[float, ...], dist_key: tuple[float, ...], width: int, height: int,
                     ) -> np.ndarray:
    """Undistorted normalized coordinates of every pixel centre, over [-2, W+2) x [-2, H+2).
    Shape (H+4, W+4, 2) float64; index [v + 2, u + 2]."""
    K = np.array(K_key, dtype=float).reshape(3, 3)
    us, vs = np.meshgrid(np.arange(-2, width + 2, dtype=np.float64), np.arange(-2, height + 2, dtype=np.float64))
    pts = np.stack([us.ravel(), vs.ravel()], axis=1).reshape(-1, 1, 2)
    norm = cv2.undistortPoints(pts, K, np.array(dist_key), criteria=_UNDISTORT_CRITERIA)
    return norm.reshape(height + 4, width + 4, 2).astype(np.float32)


class _Lens:
    """Maps sub-sample pixel coordinates of the distorted image to undistorted normalized ones."""

    def __init__(self, cfg: CellConfig) -> None:
        cam = cfg.camera
        self.K = cam.camera_matrix()
        self.dist = cam.dist_coeffs()
        self.width, self.height = cam.width, cam.height
        self._grid = None if not np.any(self.dist) else _normalized_grid(
            tuple(self.K.ravel()), tuple(self.dist), cam.width, cam.height)

    def normalized(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        if self._grid is None:
            return (u - cx) / fx, (v - cy) / fy
        # bilinear interpolation of the (smooth) undistortion map at pixel centres. cv2.remap
        # quantizes positions to 1/32 px: the renderer's sub-sample offsets are multiples of 1/16,
        # so they are exact; other callers get < 1/64 px of position error.
        shape = np.shape(u)
        mx = (np.asarray(u, np.float64) + 2.0).astype(np.float32).reshape(-1, shape[-1] if shape else 1)
        my = (np.asarray(v, np.float64) + 2.0).astype(np.float32).reshape(mx.shape)
        out = cv2.remap(self._grid, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out[..., 0].astype(np.float64).reshape(shape), out[..., 1].astype(np.float64).reshape(shape)

    def project(self, T_camera_table: np.ndarray, pts_table: np.ndarray) -> np.ndarray:
        """Table-frame points (N, 3) -> distorted pixels (N, 2) via cv2.projectPoints."""
        rvec, _ = cv2.Rodrigues(T_camera_table[:3, :3])
        px, _ = cv2.projectPoints(np.asarray(pts_table, float).reshape(-1, 1, 3), rvec,
                                  T_camera_table[:3, 3].astype(float), self.K, self.dist)
        return px.reshape(-1, 2)


# ----------------------------------------------------------------------------- rendering


def render_scene(cfg: CellConfig, objects: Sequence[SceneObject | SyntheticObject],
                 T_table_camera: np.ndarray | None = None, rng: np.random.Generator | None = None,
                 *, noise: bool = True, markers: bool = True) -> tuple[np.ndarray, SceneTruth]:
    """Render `objects` (table frame) as seen by the camera at `T_table_camera` (default: the
    configured `synthetic.T_table_camera`) with `cfg.camera` intrinsics and distortion.

    Returns the BGR uint8 image (`camera.height` x `camera.width`) and its ground truth. Markers
    of `cfg.workspace` are drawn when `markers` is true. `rng` draws the sensor noise.

    The objects are ray-cast together by `agent.vision.camera.render` (the nearest surface wins:
    a taller object hides what is behind it), each in its configured colour, lit from straight
    above (top faces show the colour, side walls `wall_shade` of it), on the flat `table_bgr`.
    """
    from agent.vision.camera.render import (
        Lighting,
        Material,
        Part,
        Scene,
        TableLook,
        render_radiance,
        sensor,
    )

    syn = cfg.synthetic
    T_tc = np.asarray(syn.T_table_camera if T_table_camera is None else T_table_camera, dtype=float)
    lens = _Lens(cfg)
    W, H = cfg.camera.width, cfg.camera.height
    if rng is None:
        rng = np.random.default_rng(syn.seed)
    scene = [_as_scene_object(cfg, o) for o in objects]
    parts = tuple(_as_part(o, Material(tuple(float(c) for c in default_color_bgr(o.spec)), 0.0), Part) for o in scene)
    look = Scene(T_table_camera=T_tc, parts=parts, table=TableLook(tuple(float(c) for c in syn.table_bgr)),
                 light=Lighting(brightness=1.0, ambient=syn.wall_shade, direction=(0.0, 0.0, 1.0)),
                 noise_std=0.0, blur_px=0.0, markers=markers)
    img, _ = render_radiance(cfg, look, supersample=SUPERSAMPLE)

    markers_px: dict[int, tuple[float, float]] = {}
    if markers and cfg.workspace is not None:
        T_ct = np.linalg.inv(T_tc)
        for m in cfg.workspace.markers:
            markers_px[m.id] = tuple(float(v) for v in lens.project(T_ct, np.array([[m.x_m, m.y_m, 0.0]]))[0])
    truths = [_object_truth(lens, T_tc, obj) for obj in scene]

    # lighting: a linear gradient across the image (multiplicative)
    g = syn.light_gradient
    if g > 0:
        ramp_u = np.linspace(-0.5, 0.5, W, dtype=np.float32) * math.cos(0.5)
        ramp_v = np.linspace(-0.5, 0.5, H, dtype=np.float32) * math.sin(0.5)
        img *= (1.0 + g * (ramp_v[:, None] + ramp_u[None, :]))[..., None]
    if syn.blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), syn.blur_px)
    if noise and syn.noise_std > 0:
        img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(syn.noise_std)
    out = sensor(img, 0.0, 0.0, None)
    return out, SceneTruth(T_table_camera=T_tc, objects=tuple(truths), markers_px=markers_px)


def _as_part(obj: SceneObject, material, part_cls):
    """The renderer's solid of a configured object (its x along `width_m`, as `SceneObject.yaw_rad`)."""
    spec = obj.spec
    shape = spec.resolved_shape
    if shape == "cylinder":
        dims = (spec.width_m, spec.width_m, spec.thickness_m)
    elif shape == "rod":
        dims = (spec.width_m, spec.height_m, spec.height_m)
    else:
        dims = (spec.width_m, spec.height_m, spec.thickness_m)
    return part_cls(spec.name, shape, obj.x_m, obj.y_m, obj.yaw_rad, *dims, material, base_z_m=obj.base_z_m)


def _as_scene_object(cfg: CellConfig, o: SceneObject | SyntheticObject) -> SceneObject:
    if isinstance(o, SceneObject):
        return o
    try:
        spec = cfg.object(o.name)
    except KeyError:
        raise CameraError(f"synthetic scene: unknown object {o.name!r}") from None
    return SceneObject(spec=spec, x_m=o.x_m, y_m=o.y_m, yaw_rad=o.yaw_rad)


def _object_truth(lens: _Lens, T_tc: np.ndarray, obj: SceneObject) -> ObjectTruth:
    T_ct = np.linalg.inv(T_tc)
    spec = obj.spec
    hx, hy = spec.width_m / 2, spec.height_m / 2
    z_top, z_bot = obj.top_z_m, obj.base_z_m
    c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
    corners = np.array([[sx * hx, sy * hy] for sx in (-1, 1) for sy in (-1, 1)])
    xy = corners @ np.array([[c, s], [-s, c]]) + [obj.x_m, obj.y_m]
    box3 = np.array([[x, y, z] for x, y in xy for z in (z_bot, z_top)])
    centre_top = np.array([obj.x_m, obj.y_m, z_top])
    p_cam = T_ct[:3, :3] @ centre_top + T_ct[:3, 3]
    uv = lens.project(T_ct, centre_top[None])[0]
    box_cam = box3 @ T_ct[:3, :3].T + T_ct[:3, 3]
    full = lens.project(T_ct, box3)
    visible = bool(np.all(box_cam[:, 2] > 0) and full[:, 0].min() >= 0 and full[:, 1].min() >= 0
                   and full[:, 0].max() <= lens.width - 1 and full[:, 1].max() <= lens.height - 1)
    return ObjectTruth(
        label=spec.name, shape=spec.resolved_shape,
        position_table_m=(float(obj.x_m), float(obj.y_m), float(z_top)), yaw_table_rad=float(obj.yaw_rad),
        position_camera_m=(float(p_cam[0]), float(p_cam[1]), float(p_cam[2])),
        yaw_camera_rad=yaw_in_camera(T_tc, obj.yaw_rad), pixel_uv=(float(uv[0]), float(uv[1])),
        visible=visible)


# ----------------------------------------------------------------------------- scenes


def visible_table_region(cfg: CellConfig, T_table_camera: np.ndarray, z_m: float = 0.0
                         ) -> tuple[float, float, float, float]:
    """Bounding box (x_min, y_min, x_max, y_max) of the table plane z = z_m seen by the camera."""
    lens = _Lens(cfg)
    W, H = cfg.camera.width, cfg.camera.height
    u = np.array([0.0, W - 1, W - 1, 0.0])
    v = np.array([0.0, 0.0, H - 1, H - 1])
    xn, yn = lens.normalized(u, v)
    R, C = T_table_camera[:3, :3], T_table_camera[:3, 3]
    d = R @ np.stack([xn, yn, np.ones_like(xn)])
    lam = (z_m - C[2]) / d[2]
    if np.any(lam <= 0):
        raise CameraError("the camera does not see the whole table plane (horizon in view)")
    p = C[:, None] + lam * d
    return float(p[0].min()), float(p[1].min()), float(p[0].max()), float(p[1].max())


def markers_in_view(cfg: CellConfig, T_table_camera: np.ndarray, margin_px: float = 10.0) -> bool:
    """Are all configured markers (with their white margin) wholly inside the image?"""
    if cfg.workspace is None:
        return True
    lens = _Lens(cfg)
    T_ct = np.linalg.inv(np.asarray(T_table_camera, float))
    half = max(cfg.workspace.marker_size_m * 0.75, (cfg.workspace.marker_square_m or 0.0) / 2)
    pts = np.array([[m.x_m + sx * half, m.y_m + sy * half, 0.0] for m in cfg.workspace.markers
                    for sx in (-1, 1) for sy in (-1, 1)])
    p_cam = pts @ T_ct[:3, :3].T + T_ct[:3, 3]
    if np.any(p_cam[:, 2] <= 0):
        return False
    px = lens.project(T_ct, pts)
    return bool(px[:, 0].min() >= margin_px and px[:, 1].min() >= margin_px
                and px[:, 0].max() <= cfg.camera.width - 1 - margin_px
                and px[:, 1].max() <= cfg.camera.height - 1 - margin_px)


def random_scene(cfg: CellConfig, rng: np.random.Generator, count: int,
                 T_table_camera: np.ndarray | None = None, specs: Sequence[ObjectSpec] | None = None,
                 margin_px: float = 12.0, gap_m: float = 0.01, max_tries: int = 2000) -> list[SceneObject]:
    """`count` objects (drawn from `specs`, default all configured objects) at random positions
    inside the field of view (whole object in the image, `margin_px` from the border), random
    yaw, not overlapping each other nor the markers (plus `gap_m`)."""
    T_tc = np.asarray(cfg.synthetic.T_table_camera if T_table_camera is None else T_table_camera, float)
    T_ct = np.linalg.inv(T_tc)
    specs = list(specs if specs is not None else cfg.objects)
    if not specs:
        raise CameraError("random scene: no objects configured")
    lens = _Lens(cfg)
    x_lo, y_lo, x_hi, y_hi = visible_table_region(cfg, T_tc)
    keep_out = []  # (x, y, radius)
    if cfg.workspace is not None:
        from agent.vision.camera.render import marker_square_m

        n = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, cfg.workspace.aruco_dict)).markerSize + 2
        r_m = marker_square_m(cfg.workspace, n) / 2 * math.sqrt(2)  # the white square's corner
        keep_out = [(m.x_m, m.y_m, r_m) for m in cfg.workspace.markers]
    placed: list[SceneObject] = []
    for i in range(count):
        spec = specs[i % len(specs)] if len(specs) > 1 else specs[0]
        r_obj = math.hypot(spec.width_m, spec.height_m) / 2
        for _ in range(max_tries):
            x, y = rng.uniform(x_lo, x_hi), rng.uniform(y_lo, y_hi)
            yaw = float(rng.uniform(-math.pi, math.pi))
            if any(math.hypot(x - kx, y - ky) < r_obj + kr + gap_m for kx, ky, kr in keep_out):
                continue
            if any(math.hypot(x - p.x_m, y - p.y_m) < r_obj + math.hypot(p.spec.width_m, p.spec.height_m) / 2 + gap_m
                   for p in placed):
                continue
            c, s = math.cos(yaw), math.sin(yaw)
            pts = np.array([[x + c * sx * r_obj - s * sy * r_obj, y + s * sx * r_obj + c * sy * r_obj, z]
                            for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, spec.thickness_m)])
            px = lens.project(T_ct, pts)
            if (px[:, 0].min() < margin_px or px[:, 1].min() < margin_px
                    or px[:, 0].max() > cfg.camera.width - 1 - margin_px
                    or px[:, 1].max() > cfg.camera.height - 1 - margin_px):
                continue
            placed.append(SceneObject(spec=spec, x_m=float(x), y_m=float(y), yaw_rad=yaw))
            break
        else:
            raise CameraError(f"random scene: could not place object {i + 1} of {count} (too crowded)")
    return placed


# ----------------------------------------------------------------------------- the camera


class NoiseBank:
    """Per-frame sensor noise for a live synthetic stream at < 1 ms a frame (drawing fresh
    Gaussian noise for 1280x720x3 costs ~35 ms, more than a frame period at 30 Hz).

    A few noise fields are drawn once, a little taller than the image; each frame takes one at a
    random row offset (a view, no copy) and applies it with saturating uint8 add and subtract.
    `render_scene(noise=True)` still draws fresh noise, for evaluations.
    """

    FIELDS = 8
    SPARE_ROWS = 64

    def __init__(self, std: float, rng: np.random.Generator) -> None:
        self.std, self._rng = std, rng
        self._shape: tuple[int, ...] | None = None
        self._fields: list[tuple[np.ndarray, np.ndarray]] = []

    def apply(self, img: np.ndarray) -> np.ndarray:
        if self.std <= 0:
            return img
        if self._shape != img.shape:
            h, w, c = img.shape
            self._fields = []
            for _ in range(self.FIELDS):
                n = np.rint(self._rng.standard_normal((h + self.SPARE_ROWS, w, c), dtype=np.float32)
                            * np.float32(self.std)).astype(np.int16)
                self._fields.append((np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8)))
            self._shape = img.shape
        pos, neg = self._fields[int(self._rng.integers(self.FIELDS))]
        off = int(self._rng.integers(self.SPARE_ROWS))
        h = img.shape[0]
        return cv2.subtract(cv2.add(img, pos[off:off + h]), neg[off:off + h])



class SyntheticCamera:
    """A `FrameSource` rendering the configured scene (`cfg.synthetic.scene`) or one given in code.

    The noise-free image is rendered once per scene; each `read()` adds fresh sensor noise. With
    `pace=True` frames come at `synthetic.rate_hz` (wall clock). `set_scene()` moves the parts
    (the simulation's world changes); `set_pose()` moves the camera. `max_frames` makes the source
    finite (`StopIteration` after that many frames).
    """

    def __init__(self, cfg: CellConfig, scene: Sequence[SceneObject | SyntheticObject] | None = None,
                 T_table_camera: np.ndarray | None = None, *, seed: int | None = None, pace: bool = False,
                 max_frames: int | None = None) -> None:
        self.cfg = cfg
        self._rng = np.random.default_rng(cfg.synthetic.seed if seed is None else seed)
        self._noise = NoiseBank(cfg.synthetic.noise_std, self._rng)
        self._scene = list(cfg.synthetic.scene if scene is None else scene)
        self._T = np.asarray(cfg.synthetic.T_table_camera if T_table_camera is None else T_table_camera, float)
        self._pace = pace
        self._max_frames = max_frames
        self._seq = 0
        self._next_t = time.monotonic()
        self._closed = False
        self._base: tuple[np.ndarray, SceneTruth] | None = None

    def set_scene(self, scene: Sequence[SceneObject | SyntheticObject]) -> None:
        self._scene = list(scene)
        self._base = None

    def set_pose(self, T_table_camera: np.ndarray) -> None:
        self._T = np.asarray(T_table_camera, float)
        self._base = None

    def read(self) -> Frame:
        if self._closed:
            raise CameraError("synthetic camera is closed")
        if self._max_frames is not None and self._seq >= self._max_frames:
            raise StopIteration
        if self._pace:
            delay = self._next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # pacing a simulated sensor, not test synchronisation
            self._next_t = max(self._next_t, time.monotonic()) + 1.0 / self.cfg.synthetic.rate_hz
        if self._base is None:
            self._base = render_scene(self.cfg, self._scene, self._T, self._rng, noise=False)
        base, truth = self._base
        img = self._noise.apply(base)
        frame = Frame(image_bgr=img, seq=self._seq, stamp_ns=now_ns(), source="synthetic", truth=truth)
        self._seq += 1
        return frame

    def close(self) -> None:
        self._closed = True

    def __enter__(self) -> SyntheticCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
