"""The rectified workspace image: the marker plane seen from straight above, isotropic.

The network sees the workspace (the bounding box of the marker centres plus `MARGIN_M`) resampled
at `m_per_px` on the plane z = 0 of the workspace frame. Pixel (col, row) of the rectified image
has its centre at x = x0 + (col + 0.5)·m_per_px, y = y1 − (row + 0.5)·m_per_px (rows run towards
−y, so the image looks like the table from above: x to the right, y up). Sizes are rounded up to
a multiple of `ALIGN_PX` (the network's total stride), the region grown evenly.

The map from rectified pixels to camera pixels (lens distortion included) is computed from the
workspace pose once and reused while the pose is unchanged (a fixed camera).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from schemas.config import CellConfig

MARGIN_M = 0.024
ALIGN_PX = 16
OVERSAMPLE = 2  # the map is sampled this much finer, then area-averaged (no aliasing)
REUSE_PX = 0.05  # the network's input (2 mm/px) does not change visibly below this


@dataclass(frozen=True)
class RectifiedGrid:
    """Where the rectified image lies in the workspace plane."""

    x0_m: float  # left edge of column 0
    y1_m: float  # top edge of row 0 (the largest y)
    m_per_px: float
    width_px: int
    height_px: int

    @classmethod
    def for_config(cls, cfg: CellConfig, m_per_px: float) -> RectifiedGrid:
        if cfg.workspace is None:
            raise ValueError("the rectified grid needs a [workspace] table")
        xs = [m.x_m for m in cfg.workspace.markers]
        ys = [m.y_m for m in cfg.workspace.markers]
        w_m = max(xs) - min(xs) + 2 * MARGIN_M
        h_m = max(ys) - min(ys) + 2 * MARGIN_M
        w_px = int(math.ceil(w_m / m_per_px / ALIGN_PX - 1e-9)) * ALIGN_PX
        h_px = int(math.ceil(h_m / m_per_px / ALIGN_PX - 1e-9)) * ALIGN_PX
        cx, cy = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
        return cls(x0_m=cx - w_px * m_per_px / 2, y1_m=cy + h_px * m_per_px / 2, m_per_px=m_per_px,
                   width_px=w_px, height_px=h_px)

    def to_workspace(self, col: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous pixel coordinates (centre of pixel 0 at 0.0) -> workspace x, y (m)."""
        return self.x0_m + (np.asarray(col) + 0.5) * self.m_per_px, self.y1_m - (np.asarray(row) + 0.5) * self.m_per_px

    def to_pixel(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.asarray(x_m) - self.x0_m) / self.m_per_px - 0.5, (self.y1_m - np.asarray(y_m)) / self.m_per_px - 0.5


def project_workspace(points_ws: np.ndarray, T_camera_workspace: np.ndarray, K: np.ndarray,
                      dist: np.ndarray) -> np.ndarray:
    """Workspace points (..., 3) -> distorted camera pixels (..., 2). The 4/5-coefficient model
    (k1 k2 p1 p2 [k3]) in numpy (fast, vectorized); longer models through cv2.projectPoints."""
    shape = points_ws.shape[:-1]
    p = points_ws.reshape(-1, 3) @ T_camera_workspace[:3, :3].T + T_camera_workspace[:3, 3]
    d = np.zeros(5) if dist is None else np.asarray(dist, float).ravel()
    if d.size > 5:
        px, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, d)
        return px.reshape(*shape, 2)
    d = np.pad(d, (0, 5 - d.size))
    k1, k2, p1, p2, k3 = d
    z = np.where(p[:, 2] > 1e-9, p[:, 2], 1e-9)
    x, y = p[:, 0] / z, p[:, 1] / z
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return np.stack([u, v], axis=-1).reshape(*shape, 2)


class Rectifier:
    """`rectify(image, T_camera_workspace) -> rectified BGR image` on the grid."""

    def __init__(self, cfg: CellConfig, grid: RectifiedGrid) -> None:
        self.grid = grid
        self.K = cfg.camera.camera_matrix()
        self.dist = cfg.camera.dist_coeffs()
        self._key: np.ndarray | None = None
        self._maps: tuple[np.ndarray, np.ndarray] | None = None

    def _probe(self, T_camera_workspace: np.ndarray) -> np.ndarray:
        """Where the grid's corners and centre fall in the image under this pose (px)."""
        g = self.grid
        x, y = g.to_workspace(np.array([0.0, g.width_px - 1, g.width_px - 1, 0.0, g.width_px / 2]),
                              np.array([0.0, 0.0, g.height_px - 1, g.height_px - 1, g.height_px / 2]))
        return project_workspace(np.column_stack([x, y, np.zeros(5)]), np.asarray(T_camera_workspace, float),
                                 self.K, self.dist)

    def maps(self, T_camera_workspace: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The remap tables; reused while the pose moves the grid by less than `REUSE_PX` in the
        image (a fixed camera's pose from the markers jitters by a few hundredths of a pixel)."""
        probe = self._probe(T_camera_workspace)
        if self._key is None or np.abs(probe - self._key).max() > REUSE_PX:
            g, s = self.grid, OVERSAMPLE
            cols = (np.arange(g.width_px * s) + 0.5) / s - 0.5
            rows = (np.arange(g.height_px * s) + 0.5) / s - 0.5
            x, y = g.to_workspace(cols, rows)
            xx, yy = np.meshgrid(x, y)
            pts = np.stack([xx, yy, np.zeros_like(xx)], axis=-1)
            uv = project_workspace(pts, np.asarray(T_camera_workspace, float), self.K, self.dist)
            m1, m2 = cv2.convertMaps(uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32), cv2.CV_16SC2)
            self._maps, self._key = (m1, m2), probe
        return self._maps  # type: ignore[return-value]

    def rectify(self, image_bgr: np.ndarray, T_camera_workspace: np.ndarray) -> np.ndarray:
        m1, m2 = self.maps(T_camera_workspace)
        fine = cv2.remap(image_bgr, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        return cv2.resize(fine, (self.grid.width_px, self.grid.height_px), interpolation=cv2.INTER_AREA)
