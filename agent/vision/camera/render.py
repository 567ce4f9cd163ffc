"""The scene renderer: several solids on a textured table, nearest surface wins, lit and shaded.

A `Scene` (`agent.vision.camera.parts`) is everything one image depends on: the camera pose, the parts (rods, boxes, standing
cylinders, each with its own material; a rod may carry a cap of another material over part of its
length), the table's look, the light and the sensor. `render(cfg, scene, rng)` ray-casts it
through `cfg.camera`'s intrinsics and distortion and returns the BGR image and its ground truth.

How (exact ray casting, adaptive anti-aliasing):

1. one ray per pixel centre (lens distortion inverted, so the image is distorted as
   `cv2.projectPoints` distorts). Each part is intersected only inside its projected bounding
   box; a depth buffer keeps the nearest surface; rays that hit no part land on the table plane,
   on a marker's white square or its black cells;
2. every pixel whose surface key (part, face; marker cell; table) differs from one of its eight
   neighbours is an edge pixel: it is cast again with `supersample`² sub-samples and their mean
   taken (so silhouettes, creases, cap lines and marker cells are anti-aliased exactly, at the cost
   of the edge pixels only);
3. shading: albedo × brightness × gradient × (ambient + diffuse·max(0, n·l) / l_z) + Blinn-Phong
   specular (a face-up surface gets exactly albedo × brightness × gradient, so the table/part
   contrast of face-up surfaces is the albedos'); the table's albedo carries a mild texture
   defined on the table plane;
4. optical blur (Gaussian σ `blur_px`), then Gaussian sensor noise (σ `noise_std` grey levels).

Frames as in `agent.vision.camera.synthetic`: the table frame has the table at z = 0, +z up;
with a `[workspace]` it is the workspace frame (the markers lie on it at their centres).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from agent.vision.camera import solids
from agent.vision.camera.lens import Lens, remap_flat
from agent.vision.camera.parts import (  # noqa: F401 - the renderer's API names them too
    Lighting,
    Material,
    Part,
    PartTruth,
    RenderTruth,
    Scene,
    TableLook,
    parts_overlap,
    polygons_overlap,
)
from schemas.config import CellConfig

MARKER_WHITE = 235.0
MARKER_BLACK = 25.0
KEY_TABLE, KEY_PAPER, KEY_INK = 0, 1, 2  # surface keys below the parts' (parts: 8 + 16·i + face [+ 4 cap])
KEY_SHADOW_TABLE, KEY_SHADOW_PART = 3, 8  # added to a key in a part's shadow
SHADOW_EPS_M = 1e-6


def marker_square_m(ws, cells: int) -> float:
    """The side of the white square a marker is printed on: `[workspace] marker_square_m`, else the
    marker with one cell of margin each side (`cells`: the marker's cells per side, border included)."""
    return ws.marker_square_m if ws.marker_square_m is not None else ws.marker_size_m * (1.0 + 2.0 / cells)


# ----------------------------------------------------------------------------- tracing


class _Rays:
    """Rays from the camera centre (table-frame directions, flat arrays) and how to pick those
    through a pixel box: by slicing (one ray per pixel centre, row-major over the image) or by
    position (sub-samples at sub-pixel (u, v))."""

    def __init__(self, dx, dy, dz, *, width: int | None = None, u=None, v=None) -> None:
        self.dx, self.dy, self.dz = dx, dy, dz
        self.width, self.u, self.v = width, u, v

    def select(self, box: tuple[int, int, int, int] | None) -> np.ndarray | None:
        if box is None:
            return None
        x0, y0, x1, y1 = box
        if self.width is not None:
            return (np.arange(y0, y1)[:, None] * self.width + np.arange(x0, x1)[None, :]).ravel()
        u, v = self.u, self.v
        return np.flatnonzero((u >= x0 - 0.5) & (u < x1 - 0.5) & (v >= y0 - 0.5) & (v < y1 - 0.5))


@dataclass
class _Hits:
    """The nearest surface of each ray (flat arrays)."""

    t: np.ndarray  # distance along the ray (inf: nothing)
    key: np.ndarray  # surface key: KEY_TABLE, KEY_PAPER, KEY_INK, parts 8 + 16·i + face (+ shadow offsets)
    mat: np.ndarray  # material index: 0 table, 1 paper, 2 ink, 3... the parts'
    part_idx: np.ndarray  # rays that hit a part ...
    part_n: np.ndarray  # ... and the normals there (table frame, (K, 3))
    shadowed: np.ndarray | None = None  # bool: the point hit lies in a part's shadow


class _Tracer:
    def __init__(self, cfg: CellConfig, scene: Scene) -> None:
        self.cfg, self.scene = cfg, scene
        self.lens = Lens(cfg)
        self.T_tc = np.asarray(scene.T_table_camera, float)
        self.T_ct = np.linalg.inv(self.T_tc)
        self.C = self.T_tc[:3, 3]
        self.R = self.T_tc[:3, :3]
        W, H = self.lens.width, self.lens.height
        # materials: 0 table, 1 marker paper, 2 marker ink, then per part its body (and cap)
        self.materials: list[Material] = [Material(scene.table.bgr, 0.0, 1.0),
                                          Material((MARKER_WHITE,) * 3, 0.0, 1.0),
                                          Material((MARKER_BLACK,) * 3, 0.0, 1.0)]
        self.part_mats: list[tuple[int, int]] = []
        self.boxes: list[tuple[int, int, int, int] | None] = []
        for p in scene.parts:
            body = len(self.materials)
            self.materials.append(p.body)
            cap = body
            if p.cap is not None and p.cap_fraction > 0:
                cap = len(self.materials)
                self.materials.append(p.cap)
            self.part_mats.append((body, cap))
            self.boxes.append(self._bbox(p, W, H))
        self.albedo = np.array([m.bgr for m in self.materials], np.float32)
        self.spec = np.array([m.specular for m in self.materials], np.float32)
        self.shin = np.array([m.shininess for m in self.materials], np.float32)
        self.markers = []
        ws = cfg.workspace
        if scene.markers and ws is not None:
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, ws.aruco_dict))
            n = dictionary.markerSize + 2
            for m in ws.markers:
                bits = cv2.aruco.generateImageMarker(dictionary, m.id, n) > 127
                self.markers.append((m, bits, n))
        self.marker_boxes = self._marker_boxes()
        self.shadow_boxes = self._shadow_boxes()

    def _box_of(self, pts: np.ndarray, margin_px: int) -> tuple[int, int, int, int] | None:
        p_cam = pts @ self.T_ct[:3, :3].T + self.T_ct[:3, 3]
        if np.any(p_cam[:, 2] <= 1e-6):
            return None
        px = self.lens.project(self.T_ct, pts)
        x0 = max(int(math.floor(px[:, 0].min())) - margin_px, 0)
        y0 = max(int(math.floor(px[:, 1].min())) - margin_px, 0)
        x1 = min(int(math.ceil(px[:, 0].max())) + margin_px + 1, self.lens.width)
        y1 = min(int(math.ceil(px[:, 1].max())) + margin_px + 1, self.lens.height)
        return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None

    def _bbox(self, p: Part, W: int, H: int, margin_px: int = 3) -> tuple[int, int, int, int] | None:
        hx, hy = p.length_m / 2, p.width_m / 2
        c, s = math.cos(p.yaw_rad), math.sin(p.yaw_rad)
        pts = np.array([[p.x_m + c * sx * hx - s * sy * hy, p.y_m + s * sx * hx + c * sy * hy, z]
                        for sx in (-1, 1) for sy in (-1, 1) for z in (p.base_z_m, p.top_z_m)])
        return self._box_of(pts, margin_px)

    def _marker_boxes(self) -> list[tuple[int, int, int, int] | None]:
        out = []
        for m, _bits, n in self.markers:
            q = marker_square_m(self.cfg.workspace, n) / 2
            pts = np.array([[m.x_m + sx * q, m.y_m + sy * q, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
            out.append(self._box_of(pts, 2))
        return out

    def dirs(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R = self.R.astype(xn.dtype)
        return (R[0, 0] * xn + R[0, 1] * yn + R[0, 2], R[1, 0] * xn + R[1, 1] * yn + R[1, 2],
                R[2, 0] * xn + R[2, 1] * yn + R[2, 2])

    def part_hits(self, i: int, dx, dy, dz, origin=None):
        """Intersect part i with rays (table-frame directions, float64) from the camera centre or
        from `origin` (x, y, z arrays)."""
        p = self.scene.parts[i]
        c, s = math.cos(p.yaw_rad), math.sin(p.yaw_rad)
        ox_t, oy_t, oz_t = (self.C[0], self.C[1], self.C[2]) if origin is None else origin
        ox0, oy0 = ox_t - p.x_m, oy_t - p.y_m
        ox, oy, oz = c * ox0 + s * oy0, -s * ox0 + c * oy0, oz_t - p.base_z_m
        ldx, ldy = c * dx + s * dy, -s * dx + c * dy
        if p.shape == "rod":
            t, nx, ny, nz, face = solids.rod(ox, oy, oz, ldx, ldy, dz, p.length_m / 2, p.height_m / 2)
        elif p.shape == "cylinder":
            t, nx, ny, nz, face = solids.standing_cylinder(ox, oy, oz, ldx, ldy, dz, p.length_m / 2, p.height_m)
        else:
            t, nx, ny, nz, face = solids.box(ox, oy, oz, ldx, ldy, dz, p.length_m / 2, p.width_m / 2, p.height_m)
        body, cap = self.part_mats[i]
        mat = np.full(dx.shape, body, np.int16)
        key = 8 + 16 * i + face.astype(np.int32)
        if cap != body:
            lx = ox + np.where(np.isfinite(t), t, 0.0) * ldx
            on_cap = lx > p.length_m / 2 * (1.0 - 2.0 * p.cap_fraction)
            mat = np.where(on_cap, np.int16(cap), mat)
            key = np.where(on_cap, key + 4, key)
        n = np.stack([c * nx - s * ny, s * nx + c * ny, nz], axis=1)
        return t, key, mat, n

    def trace(self, rays: _Rays) -> _Hits:
        """The nearest surface of every ray: the table plane, the markers on it, the parts."""
        C = self.C
        dx, dy, dz = rays.dx, rays.dy, rays.dz
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.float32(-C[2]) / dz.astype(np.float32, copy=False)  # float32: 0.05 um at 1 m
        t[~(t > 0)] = np.inf
        key = np.zeros(dx.shape, np.int32)  # KEY_TABLE
        ws = self.cfg.workspace
        for (m, bits, n), box in zip(self.markers, self.marker_boxes, strict=True):
            sel = rays.select(box)
            if sel is None or sel.size == 0:
                continue
            side = ws.marker_size_m
            cell = side / n
            quiet = marker_square_m(ws, n) / 2
            ts = t[sel].astype(np.float64)
            lx = C[0] + ts * dx[sel] - m.x_m
            ly = C[1] + ts * dy[sel] - m.y_m
            in_quiet = (np.abs(lx) <= quiet) & (np.abs(ly) <= quiet)
            col = np.floor((lx + side / 2) / cell).astype(np.intp)
            row = np.floor((side / 2 - ly) / cell).astype(np.intp)
            inside = (col >= 0) & (col < n) & (row >= 0) & (row < n)
            white = np.where(inside, bits[np.clip(row, 0, n - 1), np.clip(col, 0, n - 1)], True)
            key[sel] = np.where(in_quiet, np.where(white, KEY_PAPER, KEY_INK), key[sel])
        mat = key.astype(np.int16)  # table 0, paper 1, ink 2: the same indices
        normals = np.zeros((dx.size, 3), np.float32)
        hit_part = np.zeros(dx.size, bool)
        for i, box in enumerate(self.boxes):
            sel = rays.select(box)
            if sel is None or sel.size == 0:
                continue
            tp, kp, mp, nrm = self.part_hits(i, dx[sel].astype(np.float64), dy[sel].astype(np.float64),
                                             dz[sel].astype(np.float64))
            near = tp < t[sel]
            idx = sel[near]
            t[idx] = tp[near]
            key[idx] = kp[near]
            mat[idx] = mp[near]
            normals[idx] = nrm[near]
            hit_part[idx] = True
        part_idx = np.flatnonzero(hit_part)
        shadowed = self._shadows(rays, t, key) if self.scene.light.shadow > 0 else None
        if shadowed is not None:
            sh = np.flatnonzero(shadowed)
            key[sh] += np.where(key[sh] < 8, KEY_SHADOW_TABLE, KEY_SHADOW_PART).astype(np.int32)
        return _Hits(t, key, mat, part_idx, normals[part_idx], shadowed)

    def _shadows(self, rays: _Rays, t: np.ndarray, key: np.ndarray) -> np.ndarray:
        """Which hit points a part hides from the light (a ray towards it meets another part)."""
        lt = np.asarray(self.scene.light.direction, float)
        lt = lt / np.linalg.norm(lt)
        shadowed = np.zeros(t.shape, bool)
        if lt[2] <= 0.05:
            return shadowed
        for j, box in enumerate(self.shadow_boxes):
            sel = rays.select(box)
            if sel is None or sel.size == 0:
                continue
            k = key[sel]
            own = (k >= 8 + 16 * j) & (k < 8 + 16 * (j + 1))  # a convex solid shades itself by Lambert alone
            sel = sel[~own & np.isfinite(t[sel]) & ~shadowed[sel]]
            if sel.size == 0:
                continue
            ts = t[sel]
            origin = tuple(self.C[a] + ts * d[sel].astype(np.float64) + SHADOW_EPS_M * lt[a]
                           for a, d in enumerate((rays.dx, rays.dy, rays.dz)))
            ones = np.ones(sel.size)
            tj, *_ = self.part_hits(j, lt[0] * ones, lt[1] * ones, lt[2] * ones, origin=origin)
            shadowed[sel[np.isfinite(tj)]] = True
        return shadowed

    def _shadow_boxes(self) -> list[tuple[int, int, int, int] | None]:
        """Image boxes of each part's shadow volume (the part swept away from the light down to the table)."""
        lt = np.asarray(self.scene.light.direction, float)
        lt = lt / np.linalg.norm(lt)
        out = []
        for p in self.scene.parts:
            if self.scene.light.shadow <= 0 or lt[2] <= 0.05:
                out.append(None)
                continue
            hx, hy = p.length_m / 2, p.width_m / 2
            c, s = math.cos(p.yaw_rad), math.sin(p.yaw_rad)
            pts = np.array([[p.x_m + c * sx * hx - s * sy * hy, p.y_m + s * sx * hx + c * sy * hy, z]
                            for sx in (-1, 1) for sy in (-1, 1) for z in (p.base_z_m, p.top_z_m)])
            ground = pts - (pts[:, 2:3] / lt[2]) * lt[None, :]
            out.append(self._box_of(np.vstack([pts, ground]), 3))
        return out

    # ------------------------------------------------------------------ shading

    def shade(self, hits: _Hits, rays: _Rays) -> np.ndarray:
        """Colour (N, 3) float32 of the surfaces hit. Face-up surfaces (table, markers) get
        albedo × light level; parts get diffuse (Lambert over ambient) and Blinn-Phong specular."""
        sc = self.scene
        L = sc.light
        C = self.C
        t = hits.t.copy()
        t[~np.isfinite(t)] = 0.0
        px = np.float32(C[0]) + t * rays.dx
        py = np.float32(C[1]) + t * rays.dy
        gx, gy = math.cos(L.gradient_dir_rad), math.sin(L.gradient_dir_rad)
        k = np.float32(L.gradient / L.gradient_span_m)
        ramp = (px - np.float32(L.gradient_centre_xy[0])) * np.float32(gx) + (py - np.float32(L.gradient_centre_xy[1])) * np.float32(gy)
        lim = np.float32(0.5 * L.gradient_span_m)
        level = np.float32(L.brightness) * (1.0 + k * np.clip(ramp, -lim, lim))
        lit = None  # the direct light's share reaching each point (1, or 1 - shadow in a shadow)
        if hits.shadowed is not None:
            lit = np.where(hits.shadowed, np.float32(1.0 - L.shadow), np.float32(1.0))
            sh = np.flatnonzero(hits.shadowed)  # face up in a shadow: the ambient and what the shadow lets by
            level[sh] *= np.float32(L.ambient + (1.0 - L.ambient) * (1.0 - L.shadow))
        base = level
        if sc.table.texture_amplitude > 0:
            tex = _table_texture(sc.table.texture_seed, sc.table.texture_scale_m)
            f = tex.sample(px + np.float32(sc.table.texture_offset_m[0]), py + np.float32(sc.table.texture_offset_m[1]))
            base = level * np.maximum(1.0 + np.float32(sc.table.texture_amplitude) * f, 0.0)
        a0 = self.albedo[0]
        colour = cv2.merge([base * a0[0], base * a0[1], base * a0[2]]).reshape(-1, 3)  # 3x a numpy broadcast
        other = np.flatnonzero(hits.mat != 0)
        colour[other] = self.albedo[hits.mat[other]] * level[other, None]
        idx = hits.part_idx
        if idx.size:
            lt = np.asarray(L.direction, float)
            lt = (lt / np.linalg.norm(lt)).astype(np.float32)
            n = hits.part_n
            ndl = np.maximum(n @ lt, 0.0)
            direct = ndl / np.float32(max(lt[2], 0.2))
            if lit is not None:
                lit_i = lit[idx]
                direct = direct * lit_i
                # level[idx] already carries the face-up shadow factor: take it out again
                colour[idx] /= (np.float32(L.ambient) + np.float32(1.0 - L.ambient) * lit_i)[:, None]
            diffuse = np.float32(L.ambient) + np.float32(1.0 - L.ambient) * direct
            colour[idx] *= diffuse[:, None]
            pz = np.float32(C[2]) + t[idx] * rays.dz[idx]
            vx, vy, vz = np.float32(C[0]) - px[idx], np.float32(C[1]) - py[idx], np.float32(C[2]) - pz
            vn = np.maximum(np.sqrt(vx * vx + vy * vy + vz * vz), 1e-9)
            hx, hy, hz = vx / vn + lt[0], vy / vn + lt[1], vz / vn + lt[2]
            hn = np.maximum(np.sqrt(hx * hx + hy * hy + hz * hz), 1e-9)
            ndh = np.maximum((n[:, 0] * hx + n[:, 1] * hy + n[:, 2] * hz) / hn, 0.0)
            m = hits.mat[idx]
            highlight = self.spec[m] * np.power(ndh, self.shin[m]) * (ndl > 0) * np.float32(255.0 * L.brightness)
            if lit is not None:
                highlight = highlight * lit[idx]
            colour[idx] += highlight[:, None]
        return colour


class _Texture:
    """A smooth random field of unit spread on the table plane, 1 mm cells, tiled: blotches of
    about `scale_m` plus a fine grain."""

    SIZE = 1024  # cells per side

    def __init__(self, seed: int, scale_m: float) -> None:
        rng = np.random.default_rng(seed)
        field = _wrapped_blur(rng.standard_normal((self.SIZE, self.SIZE)).astype(np.float32), scale_m / 0.001)
        grain = _wrapped_blur(rng.standard_normal((self.SIZE, self.SIZE)).astype(np.float32), 0.7)
        self.map = (0.85 * field + 0.4 * grain).astype(np.float32)

    def sample(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        return remap_flat(self.map, x_m * np.float32(1000.0), y_m * np.float32(1000.0), cv2.BORDER_WRAP)


def _wrapped_blur(a: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a tiling field (wrapped at its borders), scaled to unit spread."""
    sigma = max(sigma, 0.5)
    pad = int(math.ceil(4 * sigma))
    big = cv2.GaussianBlur(np.pad(a, pad, mode="wrap"), (0, 0), sigma)[pad:-pad, pad:-pad]
    return big / max(float(big.std()), 1e-9)


@functools.lru_cache(maxsize=16)
def _table_texture(seed: int, scale_m: float) -> _Texture:
    return _Texture(seed, scale_m)


def _edge_pixels(key: np.ndarray) -> np.ndarray:
    """Pixels whose surface key differs from one of their eight neighbours ((H, W) bool)."""
    e = np.zeros(key.shape, bool)
    for a, b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                 ((slice(1, None), slice(None)), (slice(None, -1), slice(None))),
                 ((slice(1, None), slice(1, None)), (slice(None, -1), slice(None, -1))),
                 ((slice(1, None), slice(None, -1)), (slice(None, -1), slice(1, None)))):
        d = key[a] != key[b]
        e[a] |= d
        e[b] |= d
    return e


# ----------------------------------------------------------------------------- render


_NOISE_SPARE = 128


@functools.lru_cache(maxsize=2)
def _noise_field(shape: tuple[int, ...]) -> np.ndarray:
    h, w, c = shape
    field = np.random.default_rng(0x5EED).standard_normal((h + _NOISE_SPARE, w + _NOISE_SPARE, c), dtype=np.float32)
    field.setflags(write=False)
    return field


def sensor_noise(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Unit Gaussian white noise of `shape` (H, W, 3): a random window of a field drawn once
    (fresh Gaussian noise for 1280x720x3 costs ~30 ms, more than the rest of a simple render),
    with a random sign and channel order: 2·128²·6 different draws, each white and Gaussian."""
    field = _noise_field(tuple(shape))
    h, w = shape[0], shape[1]
    oy, ox = (int(v) for v in rng.integers(0, _NOISE_SPARE, size=2))
    win = field[oy:oy + h, ox:ox + w][..., rng.permutation(shape[2])]
    return win if rng.integers(2) else -win


def render(cfg: CellConfig, scene: Scene, rng: np.random.Generator | None = None, *, supersample: int = 4,
           noise: bool = True) -> tuple[np.ndarray, RenderTruth]:
    """The BGR uint8 image (`camera.height` × `camera.width`) of `scene` and its ground truth.
    `rng` draws the sensor noise (none when `noise` is false or `scene.noise_std` is 0).
    `supersample`² sub-samples anti-alias each edge pixel."""
    img, lens = render_radiance(cfg, scene, supersample=supersample)
    return sensor(img, scene.blur_px, scene.noise_std if noise else 0.0, rng), truth_of(cfg, scene, lens)


def render_radiance(cfg: CellConfig, scene: Scene, *, supersample: int = 4) -> tuple[np.ndarray, Lens]:
    """The scene's light reaching each pixel (float32 (H, W, 3), 0..255 scale), before the sensor."""
    tr = _Tracer(cfg, scene)
    W, H = tr.lens.width, tr.lens.height
    pix = tr.lens.pixels32
    dx, dy, dz = (a.ravel() for a in tr.dirs(pix[..., 0], pix[..., 1]))
    rays = _Rays(dx, dy, dz, width=W)
    hits = tr.trace(rays)
    colour = tr.shade(hits, rays)
    edges = np.flatnonzero(_edge_pixels(hits.key.reshape(H, W)))
    if edges.size and supersample > 1:
        S = supersample
        offs = (np.arange(S) + 0.5) / S - 0.5
        ou, ov = np.meshgrid(offs, offs)
        u = ((edges % W)[:, None] + ou.ravel()[None, :]).ravel()
        v = ((edges // W)[:, None] + ov.ravel()[None, :]).ravel()
        xn, yn = tr.lens.normalized(u, v)
        sub_rays = _Rays(*tr.dirs(xn, yn), u=u, v=v)
        sub = tr.shade(tr.trace(sub_rays), sub_rays)
        colour[edges] = sub.reshape(edges.size, S * S, 3).mean(axis=1)
    return colour.reshape(H, W, 3), tr.lens


def sensor(img: np.ndarray, blur_px: float, noise_std: float, rng: np.random.Generator | None) -> np.ndarray:
    """Optical blur (Gaussian σ px), sensor noise (σ grey levels), rounding to uint8."""
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    if noise_std > 0:
        rng = rng if rng is not None else np.random.default_rng(0)
        img = img + sensor_noise(img.shape, rng) * np.float32(noise_std)
    img = img + np.float32(0.5)
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8, order="C")  # C order like a camera's frame (the ray grid is column-major)


def _wrap_pi(a: float) -> float:
    a = math.atan2(math.sin(a), math.cos(a))
    return math.pi if a == -math.pi else a


def truth_of(cfg: CellConfig, scene: Scene, lens: Lens | None = None) -> RenderTruth:
    lens = lens or Lens(cfg)
    T_tc = np.asarray(scene.T_table_camera, float)
    T_ct = np.linalg.inv(T_tc)
    W, H = lens.width, lens.height
    objs = []
    for p in scene.parts:
        top = np.array([p.x_m, p.y_m, p.top_z_m])
        p_cam = T_ct[:3, :3] @ top + T_ct[:3, 3]
        uv = lens.project(T_ct, top[None])[0]
        hx, hy = p.length_m / 2, p.width_m / 2
        c, s = math.cos(p.yaw_rad), math.sin(p.yaw_rad)
        box3 = np.array([[p.x_m + c * sx * hx - s * sy * hy, p.y_m + s * sx * hx + c * sy * hy, z]
                         for sx in (-1, 1) for sy in (-1, 1) for z in (p.base_z_m, p.top_z_m)])
        cam3 = box3 @ T_ct[:3, :3].T + T_ct[:3, 3]
        full = lens.project(T_ct, box3)
        visible = bool(np.all(cam3[:, 2] > 0) and full[:, 0].min() >= 0 and full[:, 1].min() >= 0
                       and full[:, 0].max() <= W - 1 and full[:, 1].max() <= H - 1)
        d_cam = T_ct[:3, :3] @ np.array([c, s, 0.0])
        length, width, yaw = p.length_m, p.width_m, p.yaw_rad
        if width > length:  # the long axis is the part's y
            length, width, yaw = width, length, yaw + math.pi / 2
            d_cam = T_ct[:3, :3] @ np.array([math.cos(yaw), math.sin(yaw), 0.0])
        objs.append(PartTruth(
            label=p.label, shape=p.shape, position_table_m=(float(p.x_m), float(p.y_m), float(p.top_z_m)),
            yaw_table_rad=_wrap_pi(yaw), length_m=float(length), width_m=float(width),
            position_camera_m=(float(p_cam[0]), float(p_cam[1]), float(p_cam[2])),
            yaw_camera_rad=math.atan2(d_cam[1], d_cam[0]), pixel_uv=(float(uv[0]), float(uv[1])), visible=visible))
    markers_px = {}
    if scene.markers and cfg.workspace is not None:
        for m in cfg.workspace.markers:
            markers_px[m.id] = tuple(float(x) for x in lens.project(T_ct, np.array([[m.x_m, m.y_m, 0.0]]))[0])
    return RenderTruth(T_table_camera=T_tc, objects=tuple(objs), markers_px=markers_px)
