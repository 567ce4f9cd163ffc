"""The bin cell's tray in `pickcell sim` (pure logic): for each delivery, 2–5 parts of the other
classes already lying in the tray (the markers' rectangle), some touching each other or the
delivered part, and where the mobile robot drops the delivered part.

Layouts are drawn in the workspace frame with the scene family's placement
(`agent.vision.camera.scene.place_parts`: inside the rectangle, 55 mm clear of the marker centres,
touching allowed, never overlapping) and mapped into the base frame by `handeye.T_base_workspace`
(the simulation takes the configured transform as the truth). Each part gets a random look
(colours at least 40 in one BGR channel from the table, rods a cap of another colour) that the
mock world stores and the simulated camera renders.

The delivered part is never boxed in: the region the gripper's fingers sweep when closing across
its narrow side (from its flank out to half the opening plus a finger's depth, a finger's width
along its length, plus `GRASP_MARGIN_M`) is kept clear of the other parts; a puck keeps a clear
ring of that radius. Neighbours may touch it elsewhere (a bar's or rod's ends).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from agent.vision.camera.parts import Part, polygons_overlap
from agent.vision.camera.scene import FAMILY, place_parts, sample_part
from schemas.config import CellConfig
from schemas.errors import ConfigError, PickcellError

GRASP_MARGIN_M = 0.002
CLUTTER_RANGE = (2, 5)


@dataclass(frozen=True)
class TrayPart:
    label: str
    pose: list[float]  # UR pose of the top centre in the base frame
    size_m: tuple[float, float, float]  # width (part x), depth (part y), thickness below the top
    look: dict
    part: Part  # the same part in the workspace frame (renderer terms)


@dataclass(frozen=True)
class TrayLayout:
    delivered: TrayPart
    clutter: tuple[TrayPart, ...]


def finger_regions(part: Part, cfg: CellConfig, margin_m: float = GRASP_MARGIN_M) -> list[np.ndarray]:
    """Polygons (workspace frame) the fingers sweep closing across the part's narrow side."""
    g = cfg.gripper
    reach = g.max_opening_m / 2 + g.finger_depth_m + margin_m
    if part.shape == "cylinder":
        n = 24
        r = reach / math.cos(math.pi / n)
        a = np.arange(n) * (2 * math.pi / n)
        return [np.stack([part.x_m + r * np.cos(a), part.y_m + r * np.sin(a)], axis=1)]
    half_w = part.width_m / 2
    half_f = g.finger_width_m / 2 + margin_m
    c, s = math.cos(part.yaw_rad), math.sin(part.yaw_rad)
    out = []
    for side in (1.0, -1.0):
        y0, y1 = sorted((side * half_w, side * reach))
        local = np.array([[-half_f, y0], [half_f, y0], [half_f, y1], [-half_f, y1]])
        out.append(local @ np.array([[c, s], [-s, c]]) + [part.x_m, part.y_m])
    return out


def _look(part: Part) -> dict:
    look = {"shape": part.shape, "body_bgr": list(part.body.bgr), "specular": part.body.specular,
            "shininess": part.body.shininess}
    if part.cap is not None:
        look["cap_bgr"] = list(part.cap.bgr)
        look["cap_fraction"] = part.cap_fraction
    return look


def _tray_part(part: Part, T_base_ws: np.ndarray) -> TrayPart:
    p = T_base_ws @ np.array([part.x_m, part.y_m, part.top_z_m, 1.0])
    yaw = part.yaw_rad + math.atan2(T_base_ws[1, 0], T_base_ws[0, 0])
    yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    size = (part.length_m, part.width_m, part.height_m)  # rod: length, diameter, diameter
    return TrayPart(part.label, [float(p[0]), float(p[1]), float(p[2]), 0.0, 0.0, yaw], size, _look(part), part)


class Tray:
    """Draws tray layouts for deliveries of `label` (see module docstring)."""

    def __init__(self, cfg: CellConfig, label: str) -> None:
        if cfg.workspace is None:
            raise ConfigError("the bin simulation needs a [workspace] (the tray's markers)")
        self.cfg = cfg
        self.label = label
        self.spec = cfg.object(label)
        self.others = [o for o in cfg.objects if o.name != label]
        self.T_base_ws = np.asarray(cfg.handeye.T_base_workspace, float)
        self.table_bgr = tuple(float(v) for v in cfg.synthetic.table_bgr)

    def clear_of_fingers(self, cand: Part, placed) -> bool:
        regions = finger_regions(cand, self.cfg)
        return not any(polygons_overlap(r, q.footprint_xy()) for r in regions for q in placed)

    def layout(self, rng: np.random.Generator, max_tries: int = 50) -> TrayLayout:
        for _ in range(max_tries):
            n = int(rng.integers(CLUTTER_RANGE[0], CLUTTER_RANGE[1] + 1)) if self.others else 0
            todo = [sample_part(self.cfg, self.others[int(rng.integers(len(self.others)))], rng, self.table_bgr)
                    for _ in range(n)]
            clutter = place_parts(self.cfg, rng, todo)
            if len(clutter) < min(n, CLUTTER_RANGE[0]):
                continue
            # the delivered part: dropped beside them (often against one), its grasp left free
            mine = sample_part(self.cfg, self.spec, rng, self.table_bgr)
            ranges = replace(FAMILY, touching_probability=0.6)
            got = place_parts(self.cfg, rng, [mine], clutter, ranges, extra_ok=self.clear_of_fingers)
            if got:
                return TrayLayout(_tray_part(got[0], self.T_base_ws),
                                  tuple(_tray_part(p, self.T_base_ws) for p in clutter))
        raise PickcellError(f"no tray layout with a free grasp of a {self.label!r} in {max_tries} tries")
