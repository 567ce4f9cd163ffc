"""The edge refinement's inner loops, compiled (numba): sampling the camera image through the lens
model along lines, the gradient along them, and the search for a pair of opposite edges.

The refinement works on small arrays (a few hundred lines of tens of samples); in numpy each of
its steps is one call over them, and the calls' own cost was most of its time. Here each is one
loop over the samples. Pure functions of arrays: `refine` keeps the logic, this module the arithmetic.

Sampling is OpenCV 5's `cv2.remap` (INTER_LINEAR, BORDER_REPLICATE) to the bit: the refinement's
thresholds were set on it. The lens model is OpenCV's with 5 coefficients (k1 k2 p1 p2 k3), the
arithmetic in `rectify.project_workspace`'s order; `refine.EdgeSampler` projects longer models
itself and samples at the pixels with `sample_pixels`. Lines are sampled at their points
(`line_points`, then `sample_points`).

Compiled on first use and cached beside this file (`cache=True`); `warm_up()` does the first use
on tiny arrays, so a detector pays it when it is built, not on its first frame.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_ROUND = np.float32(2.0**23)


@njit(cache=True, nogil=True)
def _bilinear(img, u, v, out, o):
    """img (H, W, 3) uint8 at the pixel (u, v) -> out[o, :] (float32), as OpenCV 5's `cv2.remap`
    samples it (INTER_LINEAR, BORDER_REPLICATE, float32 maps): two linear blends along the row
    then one down, in float32, rounded to 8 bits (half to even)."""
    H, W = img.shape[0], img.shape[1]
    uf, vf = np.float32(u), np.float32(v)
    if not (uf == uf and vf == vf):  # not a number: the corner
        uf, vf = np.float32(-1.0), np.float32(-1.0)
    uf = min(max(uf, np.float32(-1.0)), np.float32(W))  # further out samples the border pixel alone
    vf = min(max(vf, np.float32(-1.0)), np.float32(H))
    x0, y0 = int(uf), int(vf)  # floor (the library call costs more than the whole blend)
    if uf < x0:
        x0 -= 1
    if vf < y0:
        y0 -= 1
    a, b = uf - np.float32(x0), vf - np.float32(y0)
    if 0 <= x0 < W - 1 and 0 <= y0 < H - 1:
        xa, xb, ya, yb = x0, x0 + 1, y0, y0 + 1
    else:
        xa, ya = min(max(x0, 0), W - 1), min(max(y0, 0), H - 1)
        xb, yb = min(max(x0 + 1, 0), W - 1), min(max(y0 + 1, 0), H - 1)
    for ch in range(3):
        p00, p01 = np.float32(img[ya, xa, ch]), np.float32(img[ya, xb, ch])
        p10, p11 = np.float32(img[yb, xa, ch]), np.float32(img[yb, xb, ch])
        r0 = p00 + a * (p01 - p00)
        r1 = p10 + a * (p11 - p10)
        # rounded half to even by adding and taking away 2^23 (exact for 0 <= x < 2^22; np.rint is a call)
        out[o, ch] = (r0 + b * (r1 - r0) + _ROUND) - _ROUND


@njit(cache=True, nogil=True)
def _project(x, y, A, K, d):
    """A workspace point (x, y) on the plane of `A` -> the distorted pixel (u, v).
    A (3, 3): camera = A[:, 0]·x + A[:, 1]·y + A[:, 2] (the plane's height folded into A[:, 2])."""
    X = A[0, 0] * x + A[0, 1] * y + A[0, 2]
    Y = A[1, 0] * x + A[1, 1] * y + A[1, 2]
    Z = max(A[2, 0] * x + A[2, 1] * y + A[2, 2], 1e-9)
    a, b = X / Z, Y / Z
    r2 = a * a + b * b
    radial = 1.0 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))
    ab2 = 2.0 * a * b
    ad = a * radial + d[2] * ab2 + d[3] * (r2 + 2.0 * a * a)
    bd = b * radial + d[2] * (r2 + 2.0 * b * b) + d[3] * ab2
    return K[0, 0] * ad + K[0, 1] * bd + K[0, 2], K[1, 1] * bd + K[1, 2]


@njit(cache=True, nogil=True)
def sample_points(img, A, K, d, xy):
    """BGR (n, 3) float32 at workspace points xy (n, 2) of the plane of `A`."""
    n = xy.shape[0]
    out = np.empty((n, 3), np.float32)
    for i in range(n):
        u, v = _project(xy[i, 0], xy[i, 1], A, K, d)
        _bilinear(img, u, v, out, i)
    return out


@njit(cache=True, nogil=True)
def sample_pixels(img, u, v):
    """BGR (n, 3) float32 at pixels (u[i], v[i])."""
    n = u.shape[0]
    out = np.empty((n, 3), np.float32)
    for i in range(n):
        _bilinear(img, u[i], v[i], out, i)
    return out


@njit(cache=True, nogil=True)
def line_points(origins, dirs, s):
    """The points origin_i + s_j·dir_i: (n·m, 2)."""
    n, m = origins.shape[0], s.shape[0]
    out = np.empty((n * m, 2))
    for i in range(n):
        for j in range(m):
            out[i * m + j, 0] = origins[i, 0] + s[j] * dirs[i, 0]
            out[i * m + j, 1] = origins[i, 1] + s[j] * dirs[i, 1]
    return out


@njit(cache=True, nogil=True)
def magnitude(v, ds):
    """The colour gradient's magnitude along each line of v (n, m, 3), per metre of the sample step
    `ds`: the derivative of a [1, 2, 1]-smoothed profile, [1, 2, 0, −2, −1] / 4 over 2 samples;
    0 at the two samples at each end."""
    n, m = v.shape[0], v.shape[1]
    g = np.zeros((n, m), np.float32)
    k = 8.0 * ds
    for i in range(n):
        for j in range(2, m - 2):
            acc = 0.0
            for ch in range(3):
                dd = (v[i, j + 2, ch] + 2.0 * v[i, j + 1, ch] - 2.0 * v[i, j - 1, ch] - v[i, j - 2, ch]) / k
                acc += dd * dd
            g[i, j] = math.sqrt(acc)
    return g


@njit(cache=True, nogil=True)
def median(x):
    """The median of a 1-D float64 array (the mean of the two middle values for an even count)."""
    n = x.shape[0]
    if n == 0:
        return 0.0
    y = np.sort(x)
    return 0.5 * (y[(n - 1) // 2] + y[n // 2])


@njit(cache=True, nogil=True)
def tukey_weights(res, groups):
    """Tukey's biweight per group (groups: small non-negative ints): each group's residuals about
    its median, scaled by 4 × 1.4826 × their median absolute deviation (at least 0.1 mm)."""
    n = res.shape[0]
    w = np.zeros(n)
    if n == 0:
        return w
    for gr in range(groups.max() + 1):
        idx = np.flatnonzero(groups == gr)
        c = idx.shape[0]
        if c == 0:
            continue
        vals = res[idx]
        centre = median(vals)
        r = vals - centre
        scale = max(1.4826 * median(np.abs(r)), 1e-4)
        for k in range(c):
            q = r[k] / (4.0 * scale)
            if abs(q) < 1.0:
                t = 1.0 - q * q
                w[idx[k]] = t * t
    return w


@njit(cache=True, nogil=True)
def shadow_like(bgr, table, k_lo, k_hi, tol_abs, tol_rel):
    """Is each colour bgr[i] (float32) a darkening of the table's table[i] (float64; one row: the
    same for all), k·table with k in [k_lo, k_hi] within tol_abs + tol_rel·k·max(table)?"""
    n = bgr.shape[0]
    out = np.zeros(n, np.bool_)
    one = table.shape[0] == 1
    for i in range(n):
        t = table[0] if one else table[i]
        tt = t[0] * t[0] + t[1] * t[1] + t[2] * t[2]
        if tt < 1.0:
            continue
        k = (bgr[i, 0] * t[0] + bgr[i, 1] * t[1] + bgr[i, 2] * t[2]) / tt
        if k < k_lo or k > k_hi:
            continue
        res = max(abs(bgr[i, 0] - k * t[0]), abs(bgr[i, 1] - k * t[1]), abs(bgr[i, 2] - k * t[2]))
        out[i] = res <= tol_abs + tol_rel * k * max(t[0], t[1], t[2])
    return out


@njit(cache=True, nogil=True)
def _interp(g, i, s0, ds, x):
    """Row i of g (n, m) on the uniform grid s0 + k·ds, linearly at x; 0 outside."""
    m = g.shape[1]
    f = (x - s0) / ds
    if not (f >= 0.0 and f <= m - 1):
        return 0.0
    i0 = min(max(int(math.floor(f)), 0), m - 2)
    t = f - i0
    a, b = g[i, i0], g[i, i0 + 1]
    return a + (b - a) * t


@njit(cache=True, nogil=True)
def edge_scores(g, s0, ds, e, k0, on_grid, delta, wall_min):
    """Per line, the evidence for an edge at each offset e[j]: the gradient g (n, m; float32, on
    s0 + k·ds) at e[j], plus at e[j] + delta[i] where a wall shows (delta[i] > wall_min).
    `on_grid`: e[j] is the sample or midpoint k0 + j of g upsampled by two (the midpoints the
    mean of their two samples)."""
    n, m = g.shape[0], g.shape[1]
    ne = e.shape[0]
    out = np.zeros((n, ne))
    half = np.float32(0.5)
    for i in range(n):
        for j in range(ne):
            if on_grid:
                q = k0 + j
                if 0 <= q <= 2 * m - 2:
                    out[i, j] = g[i, q // 2] if q % 2 == 0 else half * (g[i, q // 2] + g[i, q // 2 + 1])
            else:
                out[i, j] = _interp(g, i, s0, ds, e[j])
        if delta[i] > wall_min:
            for j in range(ne):
                out[i, j] += _interp(g, i, s0, ds, e[j] + delta[i])
    return out


@njit(cache=True, nogil=True)
def _capped(S):
    """S capped at 1.2 × the median over its lines of each line's best; and each line's best after."""
    n, ne = S.shape[0], S.shape[1]
    best = np.empty(n)
    for i in range(n):
        best[i] = S[i].max()
    cap = 1.2 * median(best)
    for i in range(n):
        for j in range(ne):
            if S[i, j] > cap:
                S[i, j] = cap
        best[i] = min(best[i], cap)
    return best


@njit(cache=True, nogil=True)
def _parabola(a, b, c):
    den = a - 2.0 * b + c
    if den < 0.0:
        return min(max(0.5 * (a - c) / den, -1.0), 1.0)
    return 0.0


@njit(cache=True, nogil=True)
def pair_search(Sa, Sb, R, M, H0, nh, prior_weight, size_bias, fill_weight, between):
    """`refine._pick_pairs`' search over the evidence Sa, Sb (n, 2R+1) of the two sides on the
    offset grid k·de, k = −R … R: for size changes kh = H0 … H0+nh−1 and shifts km = −M … M, line i
    pairs side a at R + km + kh with side b at R − km + kh. Each pair's total loses `prior_weight`
    of its line's best total per |km| / M, `fill_weight` of it per share of `between` (n, nh, nm;
    empty: none) and gains `size_bias` of it towards the largest size. One size for all lines,
    the best sum of each line's best pair (parabola-refined), then each line's best shift at it.
    Returns (h, m): the size change and each line's shift, in grid steps."""
    n = Sa.shape[0]
    nm = 2 * M + 1
    use_between = between.shape[0] == n
    top = np.full(n, -np.inf)
    for i in range(n):
        for jh in range(nh):
            kh = H0 + jh
            for jm in range(nm):
                km = jm - M
                t = Sa[i, R + km + kh] + Sb[i, R - km + kh]
                if t > top[i]:
                    top[i] = t
    tot = np.empty((n, nh, nm))
    total = np.zeros(nh)
    for i in range(n):
        for jh in range(nh):
            kh = H0 + jh
            best = -np.inf
            for jm in range(nm):
                km = jm - M
                t = Sa[i, R + km + kh] + Sb[i, R - km + kh] - prior_weight * top[i] * (abs(km) / max(M, 1))
                if use_between:
                    t -= fill_weight * top[i] * between[i, jh, jm]
                if size_bias != 0.0:
                    t += size_bias * top[i] * (jh / max(nh - 1, 1))
                tot[i, jh, jm] = t
                if t > best:
                    best = t
            total[jh] += best
    j = 0
    for jh in range(1, nh):
        if total[jh] > total[j]:
            j = jh
    h = float(H0 + j)
    if 0 < j < nh - 1:
        h += _parabola(total[j - 1], total[j], total[j + 1])
    m = np.empty(n)
    for i in range(n):
        k = 0
        for jm in range(1, nm):
            if tot[i, j, jm] > tot[i, j, k]:
                k = jm
        m[i] = k - M
        if 1 <= k <= nm - 2:
            m[i] += _parabola(tot[i, j, k - 1], tot[i, j, k], tot[i, j, k + 1])
    return h, m


@njit(cache=True, nogil=True)
def pick_pairs(ga, gb, s0, ds, e, k0, on_grid, delta_a, delta_b, wall_min, R, M, H0, nh,
               prior_weight, size_bias, fill_weight, between):
    """`edge_scores` of both sides, each capped (`_capped`: a neighbour's stronger edge must not
    drag a pair off its part), then `pair_search`. Returns (h, m, best_a, best_b)."""
    Sa = edge_scores(ga, s0, ds, e, k0, on_grid, delta_a, wall_min)
    Sb = edge_scores(gb, s0, ds, e, k0, on_grid, delta_b, wall_min)
    best_a, best_b = _capped(Sa), _capped(Sb)
    h, m = pair_search(Sa, Sb, R, M, H0, nh, prior_weight, size_bias, fill_weight, between)
    return h, m, best_a, best_b


@njit(cache=True, nogil=True)
def lmeds_line(x, y):
    """Least median of squares for a line y = p0 + p1·x: of the lines through two of the points
    (i < j in order, |x_j − x_i| > 1e-9), the first with the smallest median absolute residual.
    Returns (found, its residuals (n,), that median)."""
    n = x.shape[0]
    res = np.empty(n)
    best_res = np.empty(n)
    best = np.inf
    found = False
    for i in range(n):
        for j in range(i + 1, n):
            dx = x[j] - x[i]
            if abs(dx) <= 1e-9:
                continue
            p1 = (y[j] - y[i]) / dx
            p0 = y[i] - p1 * x[i]
            for k in range(n):
                res[k] = abs(y[k] - (p0 + p1 * x[k]))
            med = median(res)
            if med < best:
                best, found = med, True
                best_res[:] = res
    return found, best_res, best


@njit(cache=True, nogil=True)
def across_difference(middle, side_a, side_b, smooth):
    """Per sample, the smaller of the largest channel differences between the middle's colour and
    each side's (float32, as the colours); `smooth`: through a running median of 5 (wrapping)."""
    n = middle.shape[0]
    d = np.empty(n, np.float32)
    for i in range(n):
        da = max(abs(middle[i, 0] - side_a[i, 0]), abs(middle[i, 1] - side_a[i, 1]), abs(middle[i, 2] - side_a[i, 2]))
        db = max(abs(middle[i, 0] - side_b[i, 0]), abs(middle[i, 1] - side_b[i, 1]), abs(middle[i, 2] - side_b[i, 2]))
        d[i] = min(da, db)
    if not smooth or n == 0:
        return d
    out = np.empty(n, np.float32)
    w = np.empty(5, np.float32)
    for i in range(n):
        for k in range(5):
            w[k] = d[(i + k - 2) % n]
        out[i] = np.sort(w)[2]
    return out


def warm_up() -> None:
    """Each kernel once on tiny arrays: compiled (or loaded from the cache) now, not on a frame."""
    img = np.zeros((4, 4, 3), np.uint8)
    A, K, d = np.eye(3), np.eye(3), np.zeros(5)
    o, s = np.zeros((2, 2)), np.arange(5, dtype=np.float64)
    sample_points(img, A, K, d, o)
    sample_pixels(img, np.zeros(2, np.float32), np.zeros(2, np.float32))
    magnitude(sample_points(img, A, K, d, line_points(o, o, s)).reshape(2, 5, 3), 1.0)
    g, e, delta = np.zeros((2, 9), np.float32), np.arange(-3, 4) * 0.5, np.array([0.0, 1.0])
    for share in (np.zeros((0, 0, 0)), np.zeros((2, 3, 3))):
        for on_grid in (True, False):
            pick_pairs(g, g, -4.0, 1.0, e, 2, on_grid, delta, delta, 0.5, 3, 1, -1, 3, 0.1, 0.08, 2.0, share)
    median(np.zeros(3))
    tukey_weights(np.zeros(3), np.zeros(3, np.int64))
    shadow_like(np.zeros((2, 3), np.float32), np.ones((1, 3)), 0.28, 0.95, 6.0, 0.06)
    lmeds_line(np.arange(3.0), np.zeros(3))
    c = np.zeros((3, 3), np.float32)
    across_difference(c, c, c, True)
