"""Ray–solid intersections for the scene renderer (pure numpy, vectorised over rays).

Every solid is given in its own frame: x along its length (the long axis), y across, z up, the
table at z = 0 and the footprint centred on the origin. Rays are `o + t·d` (t > 0), `o` shared or
per ray (broadcast), `d` per ray; all arrays are float64 and flat (shape (N,)).

Each function returns `(t, nx, ny, nz, face)`: the distance along the ray to the nearest surface
(`inf` where it misses), the outward normal there (in the solid's frame) and a small integer naming
the face (faces meet at creases; the renderer anti-aliases where the face changes):

- box: 0 top, 1 +x side, 2 -x side, 3 +y side, 4 -y side;
- standing cylinder: 0 top disc, 1 curved side;
- rod (a cylinder lying on its side along x): 0 curved surface, 1 +x end disc, 2 -x end disc.
"""

from __future__ import annotations

import numpy as np

INF = np.inf


def _quiet(fn):
    """inf·0 and 0/0 at grazing rays are handled by the comparisons that follow: no warnings."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with np.errstate(all="ignore"):
            return fn(*args, **kwargs)
    return wrapper


def _safe_div(a, b):
    with np.errstate(divide="ignore", invalid="ignore"):
        return a / b


@_quiet
def box(ox, oy, oz, dx, dy, dz, hx: float, hy: float, h: float):
    """Box |x| <= hx, |y| <= hy, 0 <= z <= h (slab method)."""
    t_near = np.full(dx.shape, -INF)
    t_far = np.full(dx.shape, INF)
    axis = np.zeros(dx.shape, np.int8)
    for k, (o, d, lo, hi) in enumerate(((ox, dx, -hx, hx), (oy, dy, -hy, hy), (oz, dz, 0.0, h))):
        t1 = _safe_div(lo - o, d)
        t2 = _safe_div(hi - o, d)
        tmin = np.fmin(t1, t2)
        tmax = np.fmax(t1, t2)
        # d == 0: inside the slab -> (-inf, inf), outside -> empty (nan from 0/0 is treated as outside)
        np.nan_to_num(tmin, copy=False, nan=INF)
        np.nan_to_num(tmax, copy=False, nan=-INF)
        better = tmin > t_near
        t_near = np.where(better, tmin, t_near)
        axis = np.where(better, np.int8(k), axis)
        t_far = np.minimum(t_far, tmax)
    hit = (t_near <= t_far) & (t_near > 0)
    t = np.where(hit, t_near, INF)
    nx = np.where(axis == 0, -np.sign(dx), 0.0)
    ny = np.where(axis == 1, -np.sign(dy), 0.0)
    nz = np.where(axis == 2, -np.sign(dz), 0.0)
    face = np.select([axis == 2, (axis == 0) & (nx > 0), axis == 0, ny > 0], [0, 1, 2, 3], 4).astype(np.int8)
    return t, nx, ny, nz, face


def _circle_entry(ou, ov, du, dv, r: float):
    """Where rays (ou, ov) + t (du, dv) enter the circle u² + v² = r² (a cylinder's side seen in its
    cross-section): (t, hit), hit where the ray meets it in front of its origin."""
    a = du * du + dv * dv
    b = 2.0 * (ou * du + ov * dv)
    c = ou * ou + ov * ov - r * r
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / (2.0 * a)
    return t, (disc >= 0) & (a > 0) & (t > 0)


@_quiet
def standing_cylinder(ox, oy, oz, dx, dy, dz, r: float, h: float):
    """Cylinder x² + y² <= r², 0 <= z <= h (a puck standing on its face)."""
    t_top = _safe_div(h - oz, dz)
    px, py = ox + t_top * dx, oy + t_top * dy
    top_ok = (t_top > 0) & (px * px + py * py <= r * r)
    t_side, hit = _circle_entry(ox, oy, dx, dy, r)
    zs = oz + t_side * dz
    side_ok = hit & (zs >= 0) & (zs <= h)
    t_top = np.where(top_ok, t_top, INF)
    t_side = np.where(side_ok, t_side, INF)
    use_side = t_side < t_top
    t = np.where(use_side, t_side, t_top)
    sx, sy = ox + t_side * dx, oy + t_side * dy
    nx = np.where(use_side, sx / r, 0.0)
    ny = np.where(use_side, sy / r, 0.0)
    nz = np.where(use_side, 0.0, 1.0)
    face = use_side.astype(np.int8)
    return t, nx, ny, nz, face


@_quiet
def rod(ox, oy, oz, dx, dy, dz, half_length: float, r: float):
    """Cylinder y² + (z − r)² <= r², |x| <= half_length (lying on its side, touching the table)."""
    oz_c = oz - r
    t_side, hit = _circle_entry(oy, oz_c, dy, dz, r)
    xs = ox + t_side * dx
    side_ok = hit & (np.abs(xs) <= half_length)
    t = np.where(side_ok, t_side, INF)
    ys, zs = oy + t_side * dy, oz_c + t_side * dz
    nx = np.zeros(dx.shape)
    ny = np.where(side_ok, ys / r, 0.0)
    nz = np.where(side_ok, zs / r, 0.0)
    face = np.zeros(dx.shape, np.int8)
    for sign, code in ((1.0, 1), (-1.0, 2)):
        t_end = _safe_div(sign * half_length - ox, dx)
        ey, ez = oy + t_end * dy, oz_c + t_end * dz
        ok = (t_end > 0) & (ey * ey + ez * ez <= r * r) & (t_end < t)
        t = np.where(ok, t_end, t)
        nx = np.where(ok, sign, nx)
        ny = np.where(ok, 0.0, ny)
        nz = np.where(ok, 0.0, nz)
        face = np.where(ok, np.int8(code), face)
    return t, nx, ny, nz, face
