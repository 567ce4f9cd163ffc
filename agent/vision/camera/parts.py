"""What a rendered scene is made of (pure data): materials, parts lying on the table, the table's
look, the light, the scene, and the ground truth a render returns. `agent.vision.camera.render`
ray-casts a `Scene`; `agent.vision.camera.scene` draws them at random."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Material:
    """A surface: `bgr` its colour (0..255) as a face-up surface looks under nominal light,
    `specular` the strength of its highlight (0..1 of full white), `shininess` its Blinn-Phong exponent."""

    bgr: tuple[float, float, float]
    specular: float = 0.05
    shininess: float = 20.0


@dataclass(frozen=True)
class Part:
    """One solid lying on the table, in the table frame.

    `x_m, y_m`: footprint centre; `yaw_rad`: direction of its length (local +x) from table +x.
    `length_m` × `width_m`: the footprint (rod: length × diameter, puck: diameter × diameter);
    `height_m`: its height above `base_z_m` (rod: the diameter). `cap`/`cap_fraction`: a rod's cap
    covers that fraction of its length at its +x end.
    """

    label: str
    shape: str  # "rod" | "box" | "cylinder"
    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    height_m: float
    body: Material
    cap: Material | None = None
    cap_fraction: float = 0.0
    base_z_m: float = 0.0

    @property
    def top_z_m(self) -> float:
        return self.base_z_m + self.height_m

    def footprint_xy(self, n_circle: int = 24) -> np.ndarray:
        """The footprint polygon (table frame, (K, 2), counter-clockwise); a circle is the
        circumscribed `n_circle`-gon (so a gap measured on polygons is never too small)."""
        if self.shape == "cylinder":
            r = self.length_m / 2 / math.cos(math.pi / n_circle)
            a = np.arange(n_circle) * (2 * math.pi / n_circle)
            pts = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        else:
            hx, hy = self.length_m / 2, self.width_m / 2
            pts = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return pts @ np.array([[c, s], [-s, c]]) + [self.x_m, self.y_m]


@dataclass(frozen=True)
class TableLook:
    """The table (tray) surface: a colour with a mild texture (relative amplitude, feature size)."""

    bgr: tuple[float, float, float] = (170.0, 170.0, 170.0)
    texture_amplitude: float = 0.0  # relative albedo variation (std), e.g. 0.03
    texture_scale_m: float = 0.004  # size of the texture's blotches
    texture_seed: int = 0  # which texture (a few are cached: keep to small integers)
    texture_offset_m: tuple[float, float] = (0.0, 0.0)  # where on the tiled texture the table origin lies


@dataclass(frozen=True)
class Lighting:
    """Directional light plus ambient. `direction` points from the table towards the light (unit,
    table frame). `brightness` scales everything; `gradient` is the relative change of the light
    over `gradient_span_m` along `gradient_dir_rad` (about `gradient_centre_xy`)."""

    brightness: float = 1.0
    ambient: float = 0.5
    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    gradient: float = 0.0
    gradient_dir_rad: float = 0.0
    gradient_centre_xy: tuple[float, float] = (0.0, 0.0)
    gradient_span_m: float = 0.5
    shadow: float = 0.0  # parts cast shadows: this share of the direct light is blocked in them (0: none)


@dataclass(frozen=True)
class Scene:
    T_table_camera: np.ndarray
    parts: tuple[Part, ...] = ()
    table: TableLook = TableLook()
    light: Lighting = Lighting()
    noise_std: float = 2.0
    blur_px: float = 0.5
    markers: bool = True


@dataclass(frozen=True)
class PartTruth:
    """Ground truth of one rendered part.

    `position_table_m`: the centre of its top (rod: the middle of its top line, z = diameter; box,
    puck: the top face's centre) in the table (= workspace) frame; `yaw_table_rad`: direction of the
    long axis, in (-pi, pi]; `length_m` >= `width_m`: the footprint. `pixel_uv`: that centre
    projected into the (distorted) image; `visible`: the part lies wholly inside the image.
    Field names shared with `synthetic.ObjectTruth` (label, shape, position_*, yaw_*, pixel_uv,
    visible), so code written for that reads these too."""

    label: str
    shape: str
    position_table_m: tuple[float, float, float]
    yaw_table_rad: float
    length_m: float
    width_m: float
    position_camera_m: tuple[float, float, float]
    yaw_camera_rad: float
    pixel_uv: tuple[float, float]
    visible: bool


@dataclass(frozen=True)
class RenderTruth:
    T_table_camera: np.ndarray
    objects: tuple[PartTruth, ...] = ()
    markers_px: dict[int, tuple[float, float]] = field(default_factory=dict)


def parts_overlap(a: Part, b: Part) -> bool:
    """Do two footprints overlap (touching, gap 0, is not overlap)? Separating-axis test of convex polygons."""
    pa, pb = a.footprint_xy(), b.footprint_xy()
    return polygons_overlap(pa, pb)


def polygons_overlap(pa: np.ndarray, pb: np.ndarray, eps: float = 1e-9) -> bool:
    for poly in (pa, pb):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        for nrm in normals:
            a, b = pa @ nrm, pb @ nrm
            if a.max() <= b.min() + eps or b.max() <= a.min() + eps:
                return False
    return True
