"""The camera's lens for the ray caster: undistorted normalized coordinates of every pixel centre
(cached per camera), sub-pixel lookups of them, projection of table points."""

from __future__ import annotations

import functools

import cv2
import numpy as np

from schemas.config import CellConfig

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)


@functools.lru_cache(maxsize=4)
def _pixel_grid(K_key: tuple[float, ...], dist_key: tuple[float, ...], width: int, height: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalized coordinates (x, y) of every pixel centre (H, W) and a map
    over [-2, W+2) x [-2, H+2) for sub-pixel lookups ((H+4, W+4, 2) float32)."""
    K = np.array(K_key, dtype=float).reshape(3, 3)
    us, vs = np.meshgrid(np.arange(-2, width + 2, dtype=np.float64), np.arange(-2, height + 2, dtype=np.float64))
    if any(dist_key):
        pts = np.stack([us.ravel(), vs.ravel()], axis=1).reshape(-1, 1, 2)
        norm = cv2.undistortPoints(pts, K, np.array(dist_key), criteria=_UNDISTORT_CRITERIA)
        norm = norm.reshape(height + 4, width + 4, 2)
    else:
        norm = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1]], axis=-1)
    full = norm[2:-2, 2:-2]
    full.setflags(write=False)
    grid = norm.astype(np.float32)
    return full, grid


def remap_flat(src: np.ndarray, x: np.ndarray, y: np.ndarray, border: int) -> np.ndarray:
    """Bilinear lookups of `src` at the flat positions (x, y) (cv2.remap wants 2-D maps under 32767 rows)."""
    n = x.size
    if n == 0:
        return np.zeros((0, *src.shape[2:]), src.dtype)
    cols = 1024
    rows = -(-n // cols)
    if n == rows * cols:  # a whole image of 1024-multiple pixels: no padded copies
        mx = np.ascontiguousarray(x, np.float32).reshape(rows, cols)
        my = np.ascontiguousarray(y, np.float32).reshape(rows, cols)
    else:
        mx = np.zeros(rows * cols, np.float32)
        my = np.zeros(rows * cols, np.float32)
        mx[:n], my[:n] = x.ravel(), y.ravel()
    out = cv2.remap(src, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(rows * cols, *src.shape[2:])[:n]


class Lens:
    def __init__(self, cfg: CellConfig) -> None:
        cam = cfg.camera
        self.K = cam.camera_matrix()
        self.dist = cam.dist_coeffs()
        self.width, self.height = cam.width, cam.height
        self.pixels, self._grid = _pixel_grid(tuple(self.K.ravel()), tuple(self.dist), cam.width, cam.height)
        self.pixels32 = self._grid[2:-2, 2:-2]

    def normalized(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalized coordinates at sub-pixel positions (flat arrays); bilinear in the
        smooth undistortion map (cv2.remap resolves 1/32 px: exact for sub-samples at 1/8 px steps)."""
        out = remap_flat(self._grid, np.asarray(u, np.float64) + 2.0, np.asarray(v, np.float64) + 2.0,
                         cv2.BORDER_REPLICATE)
        return out[:, 0].astype(np.float64), out[:, 1].astype(np.float64)

    def project(self, T_camera_table: np.ndarray, pts_table: np.ndarray) -> np.ndarray:
        rvec, _ = cv2.Rodrigues(T_camera_table[:3, :3])
        px, _ = cv2.projectPoints(np.asarray(pts_table, float).reshape(-1, 1, 3), rvec,
                                  T_camera_table[:3, 3].astype(float), self.K, self.dist)
        return px.reshape(-1, 2)
