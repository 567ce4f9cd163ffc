"""Pure geometry of the vision agent: pinhole pose, undistortion, shape fits, yaw, calibration.

Pinhole (seed 000, eq. 1, and eqs. 3-4 as they should read): Z = f·W/w from the known width W
(m) of the seen face and its width w (px) in the undistorted image; X = (u − cx)·Z/fx and
Y = (v − cy)·Z/fy. Working in undistorted *normalized* coordinates (x = (u − cx)/fx,
y = (v − cy)/fy) the same relations read Z = W/w_n, X = x·Z, Y = y·Z.

Yaw follows docs/wire.md (units and frames): the angle about the frame's +z from its +x axis to the object's width
direction, counter-clockwise about +z (right-handed: in the camera frame, from +x towards +y).
A box's yaw is π-periodic and is reported in (−π/2, π/2]; a cylinder has no yaw (0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from schemas.config import CalibrationConfig
from schemas.frames import wrap_half_turn

UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)


# ----------------------------------------------------------------------------- pinhole


def undistort_normalized(pts_px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Distorted pixel points (N, 2) -> undistorted normalized coordinates (N, 2), iterated to
    convergence (OpenCV's default of 5 fixed iterations leaves errors towards the corners)."""
    pts = np.ascontiguousarray(pts_px, dtype=np.float64).reshape(-1, 1, 2)
    if pts.shape[0] == 0:
        return np.zeros((0, 2))
    if not np.any(dist):
        out = (pts.reshape(-1, 2) - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
        return out
    return cv2.undistortPoints(pts, K, dist, criteria=UNDISTORT_CRITERIA).reshape(-1, 2)


def project_camera_points(p_camera_m: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) -> distorted pixels (N, 2)."""
    p = np.asarray(p_camera_m, float).reshape(-1, 1, 3)
    px, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, dist)
    return px.reshape(-1, 2)


# ----------------------------------------------------------------------------- angles




def orientation_error_rad(estimate: float, truth: float) -> float:
    """Seed 001 eq. (10), as meant: asin(|sin(θ̂ − θ)|), in [0, π/2] (π-periodic)."""
    return math.asin(min(1.0, abs(math.sin(estimate - truth))))


# ----------------------------------------------------------------------------- calibration


def apply_calibration(position_m: tuple[float, float, float], cal: CalibrationConfig
                      ) -> tuple[float, float, float]:
    """Seed eq. (2) per axis: true = (measured − d)/k."""
    x, y, z = position_m
    return ((x - cal.x.d) / cal.x.k, (y - cal.y.d) / cal.y.k, (z - cal.z.d) / cal.z.k)


# ----------------------------------------------------------------------------- shape fits


@dataclass(frozen=True)
class CircleFit:
    cx: float
    cy: float
    r: float
    rms: float  # geometric residual, same units as the points
    n: int


def fit_circle(pts: np.ndarray, iterations: int = 4) -> CircleFit | None:
    """Least-squares circle: algebraic (Kasa) start, then Gauss-Newton on the geometric residual.
    Works on an arc (e.g. the half of a puck's rim its side wall does not cover)."""
    p = np.asarray(pts, float)
    if len(p) < 6:
        return None
    m = p.mean(axis=0)
    q = p - m
    A = np.column_stack([q[:, 0], q[:, 1], np.ones(len(q))])
    b = (q ** 2).sum(axis=1)
    try:
        sol = np.linalg.solve(A.T @ A, A.T @ b)
    except np.linalg.LinAlgError:
        return None
    c = sol[:2] / 2
    r2 = sol[2] + c @ c
    if r2 <= 0:
        return None
    r = math.sqrt(r2)
    for _ in range(iterations):
        d = q - c
        dist = np.hypot(d[:, 0], d[:, 1])
        dist[dist == 0] = 1e-12
        res = dist - r
        J = np.column_stack([-d[:, 0] / dist, -d[:, 1] / dist, -np.ones(len(q))])
        step = np.linalg.solve(J.T @ J, -(J.T @ res))
        c = c + step[:2]
        r = r + step[2]
    d = q - c
    res = np.hypot(d[:, 0], d[:, 1]) - r
    return CircleFit(cx=float(c[0] + m[0]), cy=float(c[1] + m[1]), r=float(abs(r)),
                     rms=float(np.sqrt(np.mean(res ** 2))), n=len(p))


@dataclass(frozen=True)
class RectFit:
    cx: float
    cy: float
    theta: float  # direction of the rectangle's u axis (rad), π-periodic
    len_u: float | None  # measured side lengths where both opposite edges were seen
    len_v: float | None
    rms: float
    n: int


def _side_masks(nrm: np.ndarray, theta: float, cos_tol: float) -> list[np.ndarray]:
    u = np.array([math.cos(theta), math.sin(theta)])
    v = np.array([-u[1], u[0]])
    nu, nv = nrm @ u, nrm @ v
    return [nu > cos_tol, nu < -cos_tol, nv > cos_tol, nv < -cos_tol]  # +u, -u, +v, -v


def fit_rectangle(pts: np.ndarray, normals: np.ndarray, use: np.ndarray, *, theta_hint: float | None = None,
                  half_u: float | None = None, half_v: float | None = None, min_side_points: int = 6,
                  corner_keep: float = 0.75, iterations: int = 4) -> RectFit | None:
    """Fit a rectangle to edge points with outward normals.

    Edges are told apart by their normals (the four directions of a rectangle); only the points
    in `use` are fitted (e.g. the edges that no side wall covers); points near corners are left
    out. Orientation: one direction shared by all edges (least squares). Along an axis where both
    opposite edges are seen, the centre is their midpoint and the length is measured; where one
    is seen, the known half size (`half_u`/`half_v`) places the centre. `theta_hint` (rad) picks
    which of the four normal directions is the u axis (the nearest, modulo π).
    """
    p = np.asarray(pts, float)
    nrm = np.asarray(normals, float)
    use = np.asarray(use, bool)
    if len(p) < 2 * min_side_points:
        return None
    phi = np.arctan2(nrm[:, 1], nrm[:, 0])
    theta = float(np.angle(np.exp(4j * phi[use if use.sum() >= 2 * min_side_points else slice(None)]).sum()) / 4)
    if theta_hint is not None:
        cands = [theta + k * math.pi / 2 for k in range(4)]
        theta = min(cands, key=lambda t: abs(math.sin(t - theta_hint)))
        theta = wrap_half_turn(theta)
    c = p.mean(axis=0)
    cos_tol = math.cos(math.radians(25))
    result = None
    for it in range(iterations):
        last = it == iterations - 1
        u = np.array([math.cos(theta), math.sin(theta)])
        v = np.array([-u[1], u[0]])
        a_u, a_v = (p - c) @ u, (p - c) @ v
        sides_all = _side_masks(nrm, theta, cos_tol)
        # extents from all edge points (clean or not): used only to leave the corners out
        ext = []
        for s_plus, s_minus, a in ((sides_all[0], sides_all[1], a_u), (sides_all[2], sides_all[3], a_v)):
            if s_plus.sum() >= 3 and s_minus.sum() >= 3:
                lo, hi = float(np.median(a[s_minus])), float(np.median(a[s_plus]))
            else:
                lo, hi = float(a.min()), float(a.max())
            ext.append(((lo + hi) / 2, max((hi - lo) / 2, 1e-9)))
        (mid_u, hu_e), (mid_v, hv_e) = ext
        keep_u_side = np.abs(a_v - mid_v) < corner_keep * hv_e  # u-sides run along v
        keep_v_side = np.abs(a_u - mid_u) < corner_keep * hu_e
        sides = [sides_all[0] & use & keep_u_side, sides_all[1] & use & keep_u_side,
                 sides_all[2] & use & keep_v_side, sides_all[3] & use & keep_v_side]
        counts = [int(s.sum()) for s in sides]
        # shared orientation: small rotation delta of the frame (least squares over all edges)
        num = den = 0.0
        for k, s in enumerate(sides):
            if counts[k] < min_side_points:
                continue
            du, dv = a_u[s] - a_u[s].mean(), a_v[s] - a_v[s].mean()
            if k < 2:  # line along v
                num -= float(du @ dv)
                den += float(dv @ dv)
            else:  # line along u
                num += float(du @ dv)
                den += float(du @ du)
        if den <= 0:
            return None
        delta = num / den
        theta = theta + math.atan(delta)
        u = np.array([math.cos(theta), math.sin(theta)])
        v = np.array([-u[1], u[0]])
        a_u, a_v = (p - c) @ u, (p - c) @ v
        offs = []
        for k, s in enumerate(sides):
            if counts[k] < min_side_points:
                offs.append(None)
                continue
            a = a_u[s] if k < 2 else a_v[s]
            med = np.median(a)
            mad = np.median(np.abs(a - med)) + 1e-12
            a = a[np.abs(a - med) < 4 * 1.4826 * mad + 1e-9]
            offs.append(float(a.mean()))
        centre_uv = []
        lengths = []
        for (o_plus, o_minus), half in (((offs[0], offs[1]), half_u), ((offs[2], offs[3]), half_v)):
            if o_plus is not None and o_minus is not None:
                centre_uv.append((o_plus + o_minus) / 2)
                lengths.append(o_plus - o_minus)
            elif o_plus is not None and half is not None:
                centre_uv.append(o_plus - half)
                lengths.append(None)
            elif o_minus is not None and half is not None:
                centre_uv.append(o_minus + half)
                lengths.append(None)
            else:
                centre_uv.append(None)
                lengths.append(None)
        if None in centre_uv:
            if last:
                return None
            continue  # the orientation improved: classify the edges again
        c = c + centre_uv[0] * u + centre_uv[1] * v
        # residuals of the used points to their edge lines
        res = []
        for k, s in enumerate(sides):
            if offs[k] is None:
                continue
            a = (p[s] - c) @ (u if k < 2 else v)
            target = (lengths[0 if k < 2 else 1] or 2 * (half_u if k < 2 else half_v)) / 2
            res.append(np.abs(a) - target)
        r = np.concatenate(res) if res else np.zeros(1)
        result = RectFit(cx=float(c[0]), cy=float(c[1]), theta=wrap_half_turn(theta),
                         len_u=lengths[0], len_v=lengths[1], rms=float(np.sqrt(np.mean(r ** 2))),
                         n=int(sum(counts)))
    return result
