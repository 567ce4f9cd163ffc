"""Each box refined on the image edges inside it, and posed in the workspace frame.

The network's box is coarse (a few mm). Here the part is measured on the camera image itself:
lines across each expected edge are sampled from the image (bilinear, through the lens model) on
the plane of the edge's height, the colour gradient magnitude along each line (all three channels:
colour agnostic) gives the edge evidence, and the part's model is fitted to it, sub-pixel. The
per-sample loops are compiled (`kernels`); this module keeps the logic.

Heights and walls (the table is the workspace plane z = 0; the camera centre C at height Hc):
- bar (a box of height t): the top face's edges lie on z = t. On a side facing the camera's foot
  the bottom edge shows too, displaced by δ = (C − X)·n · t / Hc outside the top edge (the wall
  between them); the side's top edge is where the evidence G(e) + G(e + δ) is best. A rectangle
  (centre, yaw, length, width) is fitted to the top edge points. A first fit turned further from
  the network's box than the network's error, or with its top not of one colour (a bar's own
  shadow can hold a side: a dark one's nearly as dark as the bar, or a wall of the table's colour
  on the other side lets both sides move onto it), is fitted again near the box, and the refit
  kept where more of its top is one colour (`off_top_share`). A bar's extent longer than any bar
  of the family is not used unless its fit is short (a shadow as dark as the bar lets the long
  sides run on past an end); one at the shortest length searched (an end in a shadow across the
  top changes the top's colour there) does not move a first fit of the family's length. An end
  facing the camera whose end face has the top's colour shows a single edge, the face's foot δ
  outside the top's end: it is moved in by δ where the colour just past it is the table's and could
  not be the end face (`end_on_its_foot`).
- puck (a standing cylinder of height t): the same on radial lines; the bottom rim appears as a
  circle shifted towards the foot; a circle is fitted to the top rim points.
- rod (a cylinder of diameter d lying on its side): its two long silhouette lines are tangent to
  the cylinder; on the plane z = d/2 of its axis their midline is the axis (to < 0.05 mm for this
  geometry) and their distance gives the diameter. Its ends are the end discs: where the camera's
  foot lies between the ends, an end's extreme point is the top of its disc (z = d); past an end,
  the disc faces the camera and its bottom (z = 0) is the extreme, with the disc's top as a second
  edge inside. The position is the middle of the top line (z = d), straight above the axis.
- long parts (rods, bars): the extent along the length comes from where both long sides run
  (`_extent`), so a cap's boundary, a neighbour's edge or the part's shadow does not hold an end
  (a cast shadow is the table's colour darkened and, unlike a cylinder's top, flat across: it
  counts against the extent, its outer edge does not hold a rod's side, and a rod measured on
  its shadow lying alongside is looked for half a diameter and one diameter aside,
  `_off_the_shadow`); the extent does not run onto another confident part's box (`_on_others`),
  and one at the shortest length holds the sides, not the ends (a faint cap); a rod's extent does
  not run where its middle is the bare table, a faint cap clipped at white still counts, and with
  its cap already in the extent no darkened run past an end is searched; the extent and a rod's
  ends are searched within the family's size tolerance (5 %, and half a millimetre more); a rod's
  end has one colour inside it, the rod's, and an end disc facing the camera is not the table
  (`_no_disc`); a bar's last pass asks for its colour inside each top edge, and where it comes out
  longer than the extent into a stretch not of its top's colour, the extent's end holds
  (`_ends_held_by_extent`); an end hidden by a neighbour is
  completed from the free end (`complete_hidden_end`); a long part that moved far along a
  confident box's axis is measured again near it (`_moved_far`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np

from agent.vision.learned import kernels
from agent.vision.learned.decode import Box, wrap_half
from agent.vision.learned.rectify import project_workspace
from schemas.config import ObjectSpec

DS_M = 0.00025  # sample spacing along a line
WIN_M = (0.006, 0.0025)  # search window each side of the expected edge, per iteration (coarse, fine)
FIRST_WIN_M = 0.004  # a box's first pass and a puck's (the network is within ~2.5 mm on a bar, whose extent is searched after, ~1.5 mm on a puck)
END_SPAN_M = 0.032  # how far a rod's centre may move along its axis (the extent search)
WEAK_CONTRAST = 2.5  # a rod's sides standing out from the table by less than this (level ratio) give no extent ...
WEAK_SPAN_M = 0.008  # ... and with no extent its centre moves at most this far along the network's (within ~4.5 mm there)
EXTENT_STEP_M = 0.001  # spacing of the long sides' samples along a long part's axis
EXTENT_WIN_M = 0.004  # the end edges are searched this far around the silhouettes' extent
EXTENT_SIDE_M = {"rod": 0.00125, "box": 0.00125}  # half window across a long side, around the fitted line
EXTENT_AGREE_M = 0.0015  # a bar's fit and its extent agree within this (centre; twice this for the length)
HIDDEN_SHORT = 0.93  # a long part measured shorter than this of its nominal length may have a hidden end
# (below the family's 5 % tolerance with a margin for the measurement: a part at the short end is not completed)
HIDDEN_MARGIN_M = 0.005  # an end this close to another part's box is against it
CONFIDENT_SCORE = 0.6  # a long part's box scoring this or more ...
MOVE_MAX = 0.1  # ... has its centre within this share of the part's length along its axis
OTHER_MARGIN_M = 0.003  # a point this far inside another part's box is that part's (its box is within a few mm) ...
OTHER_MIN_SCORE = 0.5  # ... when that box scores this or more
EXTENT_COLOUR_TOL = 35.0  # a bar's top keeps its colour within this (grey levels; shading, highlights)
EXTENT_COVERED = 0.85  # the extent's stretch must be this much covered by the sides, else it is not used
INSIDE_BACK_M = 0.001  # a bar's top edge has the bar's colour this far inside it
INSIDE_COLOUR_TOL = 45.0  # ... within this (grey levels, any channel)
NEAR_M = 0.008  # a part's box this close to a bar's gets the bar's pass its colour check
ROD_ACROSS_MAX_M = 0.0035  # a rod's axis found further than this across the network's is measured again ...
ROD_NARROW_WIN_M = (0.0025, 0.0015)  # ... with these windows (the network is within ~1.7 mm across)
ROD_YAW_MAX_RAD = math.radians(2.5)  # ... or one turned further than this from the network's (within ~2.5 deg) ...
ROD_ALONG_AGREE_M = 0.003  # ... kept where the two measurements agree along the axis within this
ROD_SIZE_BIAS = 0.08  # a rod's silhouette pair leans to the larger diameters (shading makes edges inside; a shadow alongside, outside)
EXTENT_FAINT = 0.07  # a rod's sides above this fraction from the table's level (short of EXTENT_LEVEL) ...
FAINT_COLOUR_TOL = 30.0  # ... over a middle this far from the table's colour and shaded across ...
FAINT_WEIGHT = 0.5  # ... count this much in its extent (a light cap on a light table)
EXTENT_LEVEL = 0.2  # a silhouette sample counts as the rod above this fraction from the table's level to the rod's
SHADOW_K = (0.28, 0.95)  # a cast shadow is the table darkened to this share of its colour (ambient and what it lets by)
SHADOW_TOL = (6.0, 0.06)  # ... within this of the darkened table colour (grey levels + share of the brightest channel)
FILL_WEIGHT = 2.0  # a rod's silhouette pair loses this share of its line's best evidence per share of table or shadow inside it
TABLE_TOL = (10.0, 0.04)  # a colour within this of the table's is the table (grey levels + share of its brightest channel)
SHADOW_WEIGHT = -0.25  # a table-darkened sample between the sides, in the extent's sum (bare table: -1, part: +1)
DARK_COST_PER_M = 20.0  # an end taken this far into a table-darkened run loses this share of the best evidence per metre
TABLE_BESIDE_M = 0.004  # the table's colour is read this far (and twice this) outside each long side
SHADOW_MIDDLE = 0.6  # a rod whose middle is this much shadow-like was measured on its shadow
HALF_SHADOW_MIDDLE = 0.5  # ... or, this much darkened with one side's line darkened too, half on it
HALF_SHADOW_GAIN = 0.3  # ... and is taken aside where the table and its shadow cover this share less of it
OFF_SHADOW_STEPS = (0.5, 1.0)  # ... looked for these many diameters aside
OFF_SHADOW_GAIN = 0.1  # (on the shadow: half a diameter aside is taken where the bare share is this much less)
END_COLOUR_IN_M = (0.0015, 0.005)  # a rod's end: its colour this far inside agrees with this far inside ...
END_COLOUR_TOL = 25.0  # ... within this (grey levels, any channel), else the candidate's evidence is cut to a fifth
END_REF_IN_M = 0.006  # and, past an extent's end, the colour inside an end agrees with the colour this far inside that end
END_OUT_M = 0.003  # a candidate whose inside is the table this far past it darkened, flat across, is a shadow's end
DISC_MIN_M = 0.0015  # an end disc facing the camera this wide or wider shows the rod's colour, or a darker one
ROD_DISC_SHADE = True  # ... not darker than WALL_SHADE_K[0] of it (a disc in shade still has the ambient light)
EXTENT_FREE_M = 0.0015  # a rod's end found within this of its extent's costs nothing ...
EXTENT_COST_PER_M = 30.0  # ... further, this share of the end's best evidence per metre
SIZE_TOL = 0.05  # each part is within this share of its nominal size (the scene family's tolerance) ...
LENGTH_MARGIN_M = 0.0005  # ... and a long part's extent and a rod's length are searched this much beyond it
BAR_KEEP_EXTENT = True  # a long box's refit come out longer than its extent has its free ends put back at the extent's ...
BAR_LONGER_M = 0.002  # ... where it is longer by more than this ...
BAR_TOP_TOL = (4.0, 0.02)  # ... and the stretch past an end differs from the top's colour by more than this
LONG_RATIO = 1.5  # a box this many times as long as wide is a long part (`long_footprint`)
BAR_EXTENT_IN_TOL = True  # a long box's extent longer than the family's tolerance is not used ...
BAR_FIT_SHORT_M = 0.001  # ... unless the first fit is within this of the shortest part (an end missed)
BAR_TURN_MAX_RAD = math.radians(3.0)  # a box's first fit turned further than this from the network's (within ~3 deg at p99) ...
BAR_TOP_GRID = (11, 5)  # ... has its top sampled on this grid (along, across; 84 % and 76 % of its size) ...
BAR_OFF_TOL = (12.0, 0.06)  # ... a sample off the top's median colour by more than this (grey levels + share of its brightest channel) ...
BAR_OFF_GAIN = 0.03  # ... and is fitted again near the network's box, the refit kept where this share less of its top is off
BAR_OFF_CHECK = True  # ... or whose top is off its colour by that share or more, too
BAR_SHORT_EXTENT = True  # a long box's extent at the shortest length searched does not move a first fit of the family's length
WALL_SHADE_K = (0.25, 1.5)  # a part's wall (a side, an end face, a rod's disc) is its top's colour scaled by a factor in this
# range (the ambient light's share at least; a light 35 deg high or more lights a wall at most 1.5 times as a top) ...
WALL_SHADE_TOL = (6.0, 0.03)  # ... within this (grey levels + share of the brightest channel)
BAR_FOOT_CHECK = True  # a long box's end facing the camera may have been taken at its end face's foot ...
FOOT_MIN_M = 0.0015  # ... where that face shows this wide or wider (the top's plane) ...
FOOT_EDGE_SHARE = 0.3  # ... with no edge δ inside the end (this share of the end's gradient) ...
FOOT_PAST_TOL = 20.0  # ... the stretch just past it the table, or (no edge δ further out) the colour further past within this ...
# ... and not the top's colour under a wall's shading (`shaded_copy`)
FOOT_LINES = 7  # lines along the axis across the end, over this share of the width:
FOOT_ACROSS = 0.6
TWO_COLOURS = True
TWO_COLOUR_AT = (2, 12)  # samples (EXTENT_STEP_M) inside each end of a rod's extent ...
TWO_COLOUR_TOL = 40.0  # ... whose colours differ by more than this: its body and its cap
FAINT_CLIPPED = True  # a faint cap's middle clipped at white counts as shaded across ...
CLIPPED_LEVEL = 254.0  # ... at this level or more in every channel (its lit side as white as a clipped light table)
ROD_TABLE_ALWAYS = True  # a rod whose middle looks like its shadow still has its extent told from the bare table
ROD_TABLE_MIDDLE = True  # a rod's extent sample whose middle line is the bare table (its colour, flat across) is not the rod
SHADING_AT = 0.8  # a rod's shading is read at its middle and this share of its half width each side ...
SHADING_TOL = (6.0, 0.05)  # ... a shadow is flat across within this (grey levels + share of the brightest channel)
ITERATIONS = {"cylinder": 1, "rod": 2}  # sampling passes (a rod's ends start the least certain)


@dataclass(frozen=True)
class Refined:
    x_m: float
    y_m: float
    z_m: float  # the top (rod: the top line) above the workspace plane
    yaw_rad: float  # the long axis, (−π/2, π/2]
    length_m: float
    width_m: float
    edge_rms_m: float  # residual of the fit (quality)
    refined: bool  # False: the edges did not support a fit, the network's box is reported


class EdgeSampler:
    """Samples the camera image at workspace points, and gradient profiles along lines
    (`kernels`: bilinear, through the lens model, on the plane of the given height)."""

    def __init__(self, image_bgr: np.ndarray, T_camera_workspace: np.ndarray, K: np.ndarray, dist: np.ndarray) -> None:
        self.img = np.ascontiguousarray(image_bgr, dtype=np.uint8)
        self.T = T_camera_workspace
        self.K, self.dist = np.ascontiguousarray(K, dtype=np.float64), dist
        T_wc = np.linalg.inv(T_camera_workspace)
        self.C = T_wc[:3, 3]
        d = np.zeros(5) if dist is None else np.asarray(dist, float).ravel()
        self._dist5 = np.pad(d, (0, 5 - d.size)) if d.size <= 5 else None  # longer models: project_workspace
        self._planes: dict[float, np.ndarray] = {}

    def _plane(self, z_m: float) -> np.ndarray:
        """The plane z = z_m's map to the camera frame, (3, 3): camera = A·(x, y, 1)."""
        A = self._planes.get(z_m)
        if A is None:
            T = np.asarray(self.T, float)
            A = np.ascontiguousarray(np.column_stack([T[:3, 0], T[:3, 1], T[:3, 2] * z_m + T[:3, 3]]))
            self._planes[z_m] = A
        return A

    def _sample(self, xy: np.ndarray, z_m: float) -> np.ndarray:
        """BGR (n, 3) float32 at workspace points xy (n, 2) of the plane z = z_m."""
        xy = np.ascontiguousarray(xy, dtype=np.float64)
        if self._dist5 is not None:
            return kernels.sample_points(self.img, self._plane(z_m), self.K, self._dist5, xy)
        uv = project_workspace(np.column_stack([xy, np.full(len(xy), z_m)]), self.T, self.K, self.dist)
        return kernels.sample_pixels(self.img, np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1]))

    def part_colour(self, c: np.ndarray, u: np.ndarray, v: np.ndarray, half_l: float, half_w: float, z_m: float
                    ) -> np.ndarray:
        """The median colour of a part's top around its centre (a 5 x 3 grid over a fifth of its
        length and two fifths of its width: on the part even when the centre is well off)."""
        return _med0(self.colours(self.middle_points(c, u, v, half_l, half_w), z_m))

    @staticmethod
    def middle_points(c: np.ndarray, u: np.ndarray, v: np.ndarray, half_l: float, half_w: float) -> np.ndarray:
        """The 5 x 3 grid (15, 2) of `part_colour` around a part's centre."""
        a, b = np.meshgrid(np.linspace(-0.2, 0.2, 5) * half_l, np.linspace(-0.4, 0.4, 3) * half_w)
        return c + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v

    def colours(self, xy: np.ndarray, z_m: float) -> np.ndarray:
        """Workspace points (..., 2) on the plane z = z_m -> BGR (..., 3) float32."""
        shape = xy.shape[:-1]
        return self._sample(xy.reshape(-1, 2), z_m).reshape(*shape, 3)

    def line_colours(self, origins: np.ndarray, dirs: np.ndarray, s: np.ndarray, z_m: float) -> np.ndarray:
        """BGR (n_lines, len(s), 3) float32 along the lines origin + s·dir of the plane z = z_m."""
        origins = np.ascontiguousarray(origins, dtype=np.float64)
        dirs = np.ascontiguousarray(np.broadcast_to(dirs, origins.shape), dtype=np.float64)
        s = np.ascontiguousarray(s, dtype=np.float64)
        return self._sample(kernels.line_points(origins, dirs, s), z_m).reshape(len(origins), len(s), 3)

    def gradient(self, origins: np.ndarray, dirs: np.ndarray, s: np.ndarray, z_m: float,
                 inside_bgr: np.ndarray | None = None, shadow_of: np.ndarray | None = None) -> np.ndarray:
        """Colour gradient magnitude along lines origin + s·dir: (n_lines, len(s)) per metre of s.
        `inside_bgr` (a part of one colour, lines pointing out of it): where the colour 1 mm before
        a sample (inwards) is not the part's, its evidence is cut to a fifth — a neighbour's edge
        just outside the part has the table or the neighbour on its inner side. `shadow_of` (the
        table's colour): the same where the colour 1 mm inwards is the table's darkened — the outer
        edge of the part's cast shadow lying alongside."""
        v = self.line_colours(origins, dirs, s, z_m)
        g = kernels.magnitude(v, float(s[1] - s[0]))
        back = int(round(INSIDE_BACK_M / (s[1] - s[0])))
        if (inside_bgr is not None or shadow_of is not None) and 0 < back < len(s):
            inner = v[:, :-back]
            off = np.zeros(inner.shape[:2], bool)
            if inside_bgr is not None:
                off |= np.abs(inner - inside_bgr).max(axis=2) > INSIDE_COLOUR_TOL
            if shadow_of is not None:
                off |= shadow_like(inner.reshape(-1, 3), shadow_of).reshape(off.shape)
            g[:, back:] *= np.where(off, 0.2, 1.0).astype(np.float32)
        return g


def _med(x: np.ndarray) -> float:
    """The median of a small 1-D array (np.median's checks cost more than the work here)."""
    return float(kernels.median(np.ascontiguousarray(x, dtype=np.float64).ravel()))


def _med0(x: np.ndarray) -> np.ndarray:
    """np.median(x, axis=0) for a small array (n, k), without np.median's overhead."""
    x = np.asarray(x)
    n = x.shape[0]
    k = n // 2
    if n % 2:
        return np.partition(x, k, axis=0)[k]
    p = np.partition(x, (k - 1, k), axis=0)
    return 0.5 * (p[k - 1] + p[k])


def _f32(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float32)


def _f64(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


_NO_SHARE = np.zeros((0, 0, 0))  # `kernels.pair_search` without a fill term


def _pick_pairs(ga: np.ndarray, gb: np.ndarray, s: np.ndarray, delta_a: np.ndarray, delta_b: np.ndarray,
                win: float, h_lo: float, h_hi: float, prior_weight: float = 0.1, size_bias: float = 0.0,
                between: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Opposite edges together: line i of side a and line i of side b (outward offsets e_a, e_b
    from the current estimate) are e_a = m_i + h, e_b = −m_i + h, with one size change h in
    [h_lo, h_hi] for all lines (the part's size is known within its tolerance) and a shift m_i per
    line. The weaker edge of a pair is held by the stronger one and the size. `size_bias` favours
    the larger sizes of the range (a rod's silhouette is its outermost edge; its shading and
    highlight make edges inside). `between(e_a, e_b)` (offsets (nh, nm) -> (n, nh, nm)): the share
    of a pair's interior that is the table or its shadow, which costs the pair FILL_WEIGHT times
    that share of the line's best evidence (a highlight and a neighbour's edge can pair across the
    table).
    Returns (e_a, e_b, strength_a, strength_b)."""
    de = DS_M / 2
    M = int(round(win / de))
    H0, H1 = int(math.floor(h_lo / de)), int(math.ceil(h_hi / de))
    if H1 < H0:
        H0, H1 = H1, H0
    R = M + max(abs(H0), abs(H1)) + 1
    e = np.arange(-R, R + 1) * de
    ds = float(s[1] - s[0])
    f2 = 2.0 * (e[0] - s[0]) / ds  # e on the samples and midpoints of s (the usual case): slices
    k0 = int(round(f2))
    on_grid = abs(f2 - k0) <= 1e-6 and abs(2.0 * (e[1] - e[0]) / ds - 1.0) <= 1e-6
    nh = H1 - H0 + 1
    if between is not None:
        km = np.arange(-M, M + 1)
        kh = np.arange(H0, H1 + 1)
        share = np.ascontiguousarray(between(e[R + km[None, :] + kh[:, None]], e[R - km[None, :] + kh[:, None]]),
                                     dtype=np.float64)
    else:
        share = _NO_SHARE
    h, m, best_a, best_b = kernels.pick_pairs(
        _f32(ga), _f32(gb), float(s[0]), ds, e, k0, on_grid, _f64(delta_a), _f64(delta_b), DS_M, R, M, H0, nh,
        float(prior_weight), float(size_bias), FILL_WEIGHT, share)
    ea, eb = (m + h) * de, (-m + h) * de
    return ea, eb, best_a, best_b


def _pair_samples(win: float, h_lo: float, h_hi: float, margin: float) -> np.ndarray:
    """The offsets sampled across an edge for `_pick_pairs` (window `win`, size change in
    [h_lo, h_hi]): its offsets and 3 samples more each side, on the grid of
    arange(-win - margin, ..., DS_M) (`margin` a multiple of DS_M), so the picks are the same."""
    de = DS_M / 2
    reach = (int(round(win / de)) + max(abs(int(math.floor(h_lo / de))), abs(int(math.ceil(h_hi / de)))) + 1) * de
    k = min(int(round(margin / DS_M)), int(math.ceil((reach - win) / DS_M)) + 3)
    return np.arange(-win - k * DS_M, win + k * DS_M + DS_M / 2, DS_M)


def _robust(res: np.ndarray, groups: np.ndarray | None = None) -> np.ndarray:
    """Tukey weights from residuals, per group (a side of a rectangle; None: one group): each
    group's residuals about its own median, scaled by their median absolute deviation (at least
    0.1 mm)."""
    res = _f64(res)
    g = np.zeros(len(res), np.int64) if groups is None else np.ascontiguousarray(groups, dtype=np.int64)
    return kernels.tukey_weights(res, g)


# ----------------------------------------------------------------------------- bar


def _gauss_newton(residual_jac, x: np.ndarray, iterations: int = 4, groups: np.ndarray | None = None
                  ) -> tuple[np.ndarray, float] | None:
    """Robust (Tukey-weighted per group) Gauss-Newton: `residual_jac(x) -> (r, J)`; returns (x, weighted rms)."""
    r = w = None
    if groups is None:
        groups = np.zeros(len(residual_jac(x)[0]), np.int64)
    groups = np.ascontiguousarray(groups, dtype=np.int64)
    for _ in range(iterations):
        r, J = residual_jac(x)
        w = _robust(r, groups)
        Jw = J * w[:, None]
        A = Jw.T @ J
        if w.sum() < J.shape[1] + 2:
            return None
        try:
            dx = np.linalg.solve(A + 1e-12 * np.eye(len(x)), -Jw.T @ r)
        except np.linalg.LinAlgError:
            return None
        x = x + dx
        if np.abs(dx).max() < 1e-7:
            break
    r, _ = residual_jac(x)
    w = _robust(r, groups)
    return x, float(np.sqrt(np.sum(w * r * r) / max(w.sum(), 1.0)))


def _strong(strength: np.ndarray) -> np.ndarray:
    return strength > 0.25 * _med(strength)


def _fit_rectangle(sp: EdgeSampler, cx: float, cy: float, yaw: float, length: float, width: float, t_m: float,
                   nominal: tuple[float, float], win_ends: float, win_sides: float, by_colour: bool = False
                   ) -> tuple[float, float, float, float, float, float] | None:
    """One pass: edge points picked across the four sides around the current rectangle (each pair
    of opposite sides together, the size within tolerance), then a robust rectangle fit to them.
    `by_colour`: a top edge must have the part's colour inside it (`EdgeSampler.gradient`), for a
    pass that starts on the part. Returns (cx, cy, yaw, length, width, rms) with yaw along
    `length`'s side, or None."""
    C, Hc = sp.C, sp.C[2]
    u = np.array([math.cos(yaw), math.sin(yaw)])
    v = np.array([-u[1], u[0]])
    c = np.array([cx, cy])
    top_bgr = sp.part_colour(c, u, v, length / 2, width / 2, t_m) if by_colour else None
    pts, side_l = [], []
    init = [(0.0, 0.0), (0.0, 0.0)]  # per direction (u, v): centre shift, half-size change
    dirs = ((u, length / 2, v, width / 2, 6, nominal[0] / 2, win_ends),
            (v, width / 2, u, length / 2, 12, nominal[1] / 2, win_sides))
    # both directions' lines (m each side, pointing out) sampled in one call, on one grid of offsets
    lines, origins, normals, reach = [], [], [], 0.0
    for n, half, tang, half_t, m, _nom_half, win in dirs:
        a = np.linspace(-0.75, 0.75, m) * half_t
        Oa = c + n * half + a[:, None] * tang
        Ob = c - n * half + a[:, None] * tang
        da, db = np.maximum((C[:2] - Oa) @ n * t_m / Hc, 0.0), np.maximum((C[:2] - Ob) @ -n * t_m / Hc, 0.0)
        lines.append((Oa, Ob, da, db))
        origins += [Oa, Ob]
        normals += [np.repeat(n[None], m, 0), np.repeat(-n[None], m, 0)]
        reach = max(reach, win + float(max(da.max(), db.max())))
    s = np.arange(-max(win_ends, win_sides) - 0.003, reach + 0.003 + DS_M / 2, DS_M)
    g_all = sp.gradient(np.concatenate(origins), np.concatenate(normals), s, t_m, inside_bgr=top_bgr)
    first = 0
    for k, ((n, half, _tang, _half_t, m, nom_half, win), (Oa, Ob, da, db)) in enumerate(zip(dirs, lines, strict=True)):
        g, first = g_all[first:first + 2 * m], first + 2 * m
        ea, eb, sa, sb = _pick_pairs(g[:m], g[m:], s, da, db, win, nom_half * 0.94 - half, nom_half * 1.06 - half)
        oka, okb = _strong(sa), _strong(sb)
        if oka.any() and okb.any():  # start the fit from the picks (centre and size along n)
            ma, mb = _med(ea[oka]), _med(eb[okb])
            init[k] = (ma - mb) / 2, (ma + mb) / 2
        pts += [(Oa + ea[:, None] * n)[oka], (Ob - eb[:, None] * n)[okb]]
        side_l += [2 * k] * int(oka.sum()) + [2 * k + 1] * int(okb.sum())
    P, side = np.concatenate(pts), np.array(side_l)
    if len(P) < 8 or len(set(side.tolist())) < 3:
        return None
    sign = np.where(side % 2 == 0, 1.0, -1.0)[:, None]
    along = (side < 2)[:, None]
    J = np.zeros((len(P), 5))
    J[:, 3] = -(side < 2).astype(float)
    J[:, 4] = -(side >= 2).astype(float)

    def rj(x):
        uu = np.array([math.cos(x[2]), math.sin(x[2])])
        vv = np.array([-uu[1], uu[0]])
        nn = np.where(along, uu, vv) * sign
        dn = np.where(along, vv, -uu) * sign
        d = P - x[:2]
        r = np.einsum("ij,ij->i", d, nn) - np.where(side < 2, x[3], x[4])
        J[:, 0:2] = -nn
        J[:, 2] = np.einsum("ij,ij->i", d, dn)
        return r, J

    c0 = c + init[0][0] * u + init[1][0] * v
    x0 = np.array([c0[0], c0[1], yaw, length / 2 + init[0][1], width / 2 + init[1][1]])
    fit = _gauss_newton(rj, x0, groups=side)
    if fit is None:
        return None
    x, rms = fit
    out = (float(x[0]), float(x[1]), float(x[2]), 2 * float(x[3]), 2 * float(x[4]), rms)
    if not (out[3] > 0 and out[4] > 0):
        return None
    if out[4] > out[3]:
        out = (out[0], out[1], out[2] + math.pi / 2, out[4], out[3], rms)
    return out


def _ends_held_by_extent(sp: EdgeSampler, fit: tuple[float, float, float, float, float, float], c_ext: np.ndarray,
                         length_ext: float, t_m: float, others: tuple[Box, ...]
                         ) -> tuple[float, float, float, float, float, float]:
    """A long box's colour-checked fit from its extent, come out longer than the extent: each end
    beyond the extent's by more than half of BAR_LONGER_M, not against another part's box, and
    with the stretch between the two ends not the top's colour (BAR_TOP_TOL: its shadow, or its
    end face), is put back at the extent's end. The top's own end edge is weaker than the edge of
    the end face's foot or of the shadow past it; where both long sides run is the top. (A stretch
    of the top's colour is the top: a low-contrast end the extent missed.)"""
    x, y, yaw, length, width, rms = fit
    u = np.array([math.cos(yaw), math.sin(yaw)])
    v = np.array([-u[1], u[0]])
    c = np.array([x, y])
    mid = float((c - c_ext) @ u)  # the fit's centre along its axis from the extent's
    ends = [mid + length / 2, mid - length / 2]
    top = None
    for k, sign in enumerate((1.0, -1.0)):
        beyond = sign * ends[k] - length_ext / 2
        if beyond <= BAR_LONGER_M / 2 or _blocked(c_ext + ends[k] * u, others, HIDDEN_MARGIN_M):
            continue
        if top is None:
            top = sp.part_colour(c_ext, u, v, length_ext / 2, width / 2, t_m)
        s = np.arange(length_ext / 2 + DS_M, sign * ends[k] - DS_M / 2, 2 * DS_M)
        stretch = np.concatenate([c_ext + sign * s[:, None] * u + f * width / 2 * v for f in (-0.5, 0.0, 0.5)])
        if float(np.abs(_med0(sp.colours(stretch, t_m)) - top).max()) > BAR_TOP_TOL[0] + BAR_TOP_TOL[1] * float(top.max()):
            ends[k] = sign * length_ext / 2
    c = c + (0.5 * (ends[0] + ends[1]) - mid) * u
    return float(c[0]), float(c[1]), yaw, ends[0] - ends[1], width, rms


def long_footprint(nominal: tuple[float, float]) -> bool:
    """Is a footprint (length, width) more than 1.5 times as long as wide? Such a box has ends
    (its extent is searched like a rod's) and a yaw its network knows better than a quarter turn."""
    return nominal[0] > LONG_RATIO * nominal[1]


def off_top_share(sp: EdgeSampler, x_m: float, y_m: float, yaw_rad: float, length_m: float, width_m: float,
                  t_m: float) -> float:
    """The share of a box's top (BAR_TOP_GRID over its middle) whose colour is off the top's median
    by more than BAR_OFF_TOL: a box's top is one colour, face up; a rectangle fitted partly onto its
    own shadow or a neighbour is not."""
    u = np.array([math.cos(yaw_rad), math.sin(yaw_rad)])
    v = np.array([-u[1], u[0]])
    a = np.linspace(-0.42, 0.42, BAR_TOP_GRID[0]) * length_m
    b = np.linspace(-0.38, 0.38, BAR_TOP_GRID[1]) * width_m
    pts = np.array([x_m, y_m]) + a[:, None, None] * u + b[None, :, None] * v
    col = sp.colours(pts.reshape(-1, 2), t_m)
    med = _med0(col)
    return float((np.abs(col - med).max(axis=1) > BAR_OFF_TOL[0] + BAR_OFF_TOL[1] * float(med.max())).mean())


def shaded_copy(bgr: np.ndarray, ref_bgr: np.ndarray) -> np.ndarray:
    """Is each colour (n, 3) its reference (n, 3) scaled by a factor within WALL_SHADE_K, within
    WALL_SHADE_TOL: what a wall or an end face of a part of the reference's colour, under the
    same light, can look like?"""
    x, r = np.asarray(bgr, np.float64), np.asarray(ref_bgr, np.float64)
    k = (x * r).sum(axis=1) / np.maximum((r * r).sum(axis=1), 1e-9)
    return ((k >= WALL_SHADE_K[0]) & (k <= WALL_SHADE_K[1])
            & (np.abs(x - k[:, None] * r).max(axis=1) <= WALL_SHADE_TOL[0] + WALL_SHADE_TOL[1] * r.max(axis=1)))


def end_on_its_foot(sp: EdgeSampler, out: Refined, nominal_length_m: float, others: tuple[Box, ...] = ()
                    ) -> Refined:
    """A long box's end whose end face the camera sees (width δ in the top's plane): where that face
    has the top's colour, the top's end edge does not show, and the face's foot (δ further out) is
    taken for the end — the part comes out δ long and δ/2 off. Then no edge shows δ inside the
    end, and the colour just outside the end is not the end face's: not the top's colour scaled
    (`shaded_copy`: what a face of the part's colour looks like under the same light). Where it is
    the table or its shadow (read beside the part), or, with no edge δ further out, the same colour
    as there and that the table or its shadow, the end is moved in by δ. Not where the part would
    come out shorter than the family's tolerance, nor at an end against another part's box (a
    neighbour nearer the camera may hide the face)."""
    t_m = out.z_m
    u = np.array([math.cos(out.yaw_rad), math.sin(out.yaw_rad)])
    v = np.array([-u[1], u[0]])
    c = np.array([out.x_m, out.y_m])
    for sign in (1.0, -1.0):
        n = sign * u
        e = c + n * out.length_m / 2
        delta = max(0.0, float((sp.C[:2] - e) @ n)) * t_m / sp.C[2]
        if (delta < FOOT_MIN_M or out.length_m - delta < (1 - SIZE_TOL) * nominal_length_m - LENGTH_MARGIN_M
                or _blocked(e, others, HIDDEN_MARGIN_M)):
            continue  # (one end at most faces the camera)
        a = np.linspace(-FOOT_ACROSS, FOOT_ACROSS, FOOT_LINES) * out.width_m / 2
        origins = e + a[:, None] * v
        dirs = np.repeat(n[None], FOOT_LINES, 0)
        s = np.arange(-0.008, delta + 0.003 + DS_M / 2, DS_M)
        col = sp.line_colours(origins, dirs, s, t_m)
        g = kernels.magnitude(col, DS_M)

        def edge_at(x: float, g=g, s=s) -> float:
            return _med(g[:, np.abs(s - x) <= 0.0005].max(axis=1))

        def band(lo: float, hi: float, col=col, s=s) -> np.ndarray:
            return _med0(col[:, (s >= lo) & (s <= hi)].reshape(-1, 3))

        g0 = edge_at(0.0)
        if g0 <= 0 or edge_at(-delta) >= FOOT_EDGE_SHARE * g0:
            continue  # the top's edge shows inside: its end is measured
        top, outside, past = band(-0.008, -0.004), band(0.0005, delta - 0.0005), band(delta + 0.001, delta + 0.003)
        if shaded_copy(outside[None], top[None])[0]:
            continue  # the colour outside may be the end face's
        table = _table_beside(sp, c, out.yaw_rad, out.length_m, out.width_m, t_m)[0]

        def bare(x: np.ndarray, table=table) -> bool:
            return bool(table_like(x[None], table)[0] or shadow_like(x[None], table)[0])

        if not (bare(outside) or (edge_at(delta) < FOOT_EDGE_SHARE * g0 and float(np.abs(outside - past).max())
                                  <= FOOT_PAST_TOL and bare(past))):
            continue  # not the table (or its shadow) outside (a neighbour nearer the camera may hide the end face)
        c = c - n * delta / 2
        return Refined(float(c[0]), float(c[1]), out.z_m, out.yaw_rad, out.length_m - delta, out.width_m,
                       out.edge_rms_m, out.refined)
    return out


def refine_box(sp: EdgeSampler, cx: float, cy: float, yaw: float, length: float, width: float, t_m: float,
               nominal: tuple[float, float], others: tuple[Box, ...] = (), use_extent: bool = True) -> Refined | None:
    """The rectangle fitted around the network's box — with the top's colour checked inside each
    edge where another part's box is near (`others`: a touching neighbour's parallel edge); for a
    long box, its extent along the length then checked on the long sides (`_extent`: a neighbour
    touching an end, or an edge inside the top face, can hold an end's picks) and, where the
    extent disagrees, a last colour-checked pass from the extent with narrow windows
    (`use_extent=False`: the rectangle fitted around the network's box only)."""
    near = _near(np.array([cx, cy]), np.array([math.cos(yaw), math.sin(yaw)]), length / 2, width / 2, others, NEAR_M)
    fit = _fit_rectangle(sp, cx, cy, yaw, length, width, t_m, nominal, FIRST_WIN_M, FIRST_WIN_M, by_colour=near)
    long_box = long_footprint(nominal)
    if fit is not None and long_box:
        # turned further than the network's error, or with its top not of one colour: a part's own
        # shadow, or a neighbour, may hold a side. Fitted again near the network's box; the refit
        # kept where its top is more one colour
        turned = abs(wrap_half(fit[2] - yaw)) > BAR_TURN_MAX_RAD
        share = off_top_share(sp, *fit[:5], t_m) if turned or BAR_OFF_CHECK else 0.0
        if turned or share >= BAR_OFF_GAIN:
            again = _fit_rectangle(sp, cx, cy, yaw, length, width, t_m, nominal, WIN_M[1], WIN_M[1], by_colour=True)
            if again is not None and off_top_share(sp, *again[:5], t_m) + BAR_OFF_GAIN <= share:
                fit = again
    if fit is None:
        return None
    cx, cy, yaw, length, width, rms = fit
    if use_extent and long_box:
        u = np.array([math.cos(yaw), math.sin(yaw)])
        v = np.array([-u[1], u[0]])
        ext = _extent(sp, np.array([cx, cy]), u, v, width / 2, -width / 2, t_m, nominal[0], EXTENT_SIDE_M["box"],
                      colour_tol=EXTENT_COLOUR_TOL)
        end_win = WIN_M[1]
        moved = False
        if ext is not None:
            shift, ext_len = 0.5 * (ext.plus_m + ext.minus_m), ext.plus_m - ext.minus_m
            # longer than any part of the family (run on into a shadow as dark as the bar), with a fit that is not short
            ran_on = (BAR_EXTENT_IN_TOL and ext_len > (1 + SIZE_TOL) * nominal[0] + LENGTH_MARGIN_M + EXTENT_STEP_M
                      and length >= (1 - SIZE_TOL) * nominal[0] + BAR_FIT_SHORT_M)
            # at the shortest length searched (an end faint, hidden or in a shadow across the top), with a
            # first fit within the family's length: the extent holds its sides, not its ends
            held = (BAR_SHORT_EXTENT and ext.short
                    and (1 - SIZE_TOL) * nominal[0] - LENGTH_MARGIN_M <= length <= (1 + SIZE_TOL) * nominal[0] + LENGTH_MARGIN_M)
            if not ran_on and not held and (abs(shift) > EXTENT_AGREE_M or abs(ext_len - length) > 2 * EXTENT_AGREE_M):
                cx, cy, length, end_win, moved = cx + shift * u[0], cy + shift * u[1], ext_len, EXTENT_WIN_M, True
        if moved:
            again = _fit_rectangle(sp, cx, cy, yaw, length, width, t_m, nominal, end_win, WIN_M[1], by_colour=True)
            if again is not None:
                if BAR_KEEP_EXTENT and not ext.short and again[3] - length > BAR_LONGER_M:
                    again = _ends_held_by_extent(sp, again, np.array([cx, cy]), length, t_m, others)
                cx, cy, yaw, length, width, rms = again
    return Refined(cx, cy, t_m, wrap_half(yaw), length, width, rms, True)


# ----------------------------------------------------------------------------- puck


def refine_puck(sp: EdgeSampler, cx: float, cy: float, radius: float, t_m: float, nominal_r: float,
                iterations: int = ITERATIONS["cylinder"], n_angles: int = 40) -> Refined | None:
    C, Hc = sp.C, sp.C[2]
    phi = np.arange(n_angles) * (2 * math.pi / n_angles)
    nrm = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    rms = 0.0
    win = FIRST_WIN_M  # the network is within ~1.5 mm on a puck
    for _it in range(iterations):
        c = np.array([cx, cy])
        edge = c + radius * nrm
        # the bottom rim seen on the top's plane: centre shifted towards the foot, radius shrunk
        D = -(c - C[:2]) * t_m / Hc
        rb = radius * (Hc - t_m) / Hc
        nd = nrm @ D
        disc = nd * nd - D @ D + rb * rb
        delta = np.maximum(np.where(disc > 0, nd + np.sqrt(np.maximum(disc, 0.0)) - radius, 0.0), 0.0)
        s = np.arange(-win - 0.001, win + float(delta.max()) + 0.001 + DS_M / 2, DS_M)
        g = sp.gradient(edge, nrm, s, t_m)
        half = n_angles // 2  # angle j and j + half are opposite: a pair
        ea, eb, sa, sb = _pick_pairs(g[:half], g[half:], s, delta[:half], delta[half:], win,
                                     nominal_r * 0.94 - radius, nominal_r * 1.06 - radius)
        best, strength = np.concatenate([ea, eb]), np.concatenate([sa, sb])
        ok = _strong(strength)
        P = (edge + best[:, None] * nrm)[ok]
        if len(P) < 12:
            return None
        J = np.empty((len(P), 3))
        J[:, 2] = -1.0

        def rj(x, P=P, J=J):
            d = P - x[:2]
            dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
            J[:, 0] = -d[:, 0] / dist
            J[:, 1] = -d[:, 1] / dist
            return dist - x[2], J

        fit = _gauss_newton(rj, np.array([cx, cy, radius]))
        if fit is None:
            return None
        (cx, cy, radius), rms = fit
        if radius <= 0:
            return None
    return Refined(float(cx), float(cy), t_m, 0.0, 2 * float(radius), 2 * float(radius), rms, True)


# ----------------------------------------------------------------------------- rod


def _table_between(sp: EdgeSampler, base: np.ndarray, v: np.ndarray, s_lo: float, s_hi: float, reach: float,
                   z_m: float, table_bgr: np.ndarray) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """For a rod's silhouette pairs: a function of the outward offsets (e_a at s_hi, e_b at s_lo)
    giving, per line through `base`, the share of the samples between the pair that are the table's
    colour or its shadow (one across profile per line, `reach` past each side line)."""
    t = np.arange(s_lo - reach, s_hi + reach + DS_M / 2, DS_M)
    col = sp.colours(base[:, None, :] + t[None, :, None] * v[None, None, :], z_m)
    flat = col.reshape(-1, 3)
    bad = (table_like(flat, table_bgr) | shadow_like(flat, table_bgr)).reshape(col.shape[:2])
    cum = np.concatenate([np.zeros((len(base), 1)), np.cumsum(bad, axis=1)], axis=1)

    def share(e_a: np.ndarray, e_b: np.ndarray) -> np.ndarray:
        k_lo = np.clip(np.ceil((s_lo - e_b - t[0]) / DS_M).astype(int), 0, len(t))
        k_hi = np.clip(np.floor((s_hi + e_a - t[0]) / DS_M).astype(int) + 1, 0, len(t))
        k_hi = np.maximum(k_hi, k_lo)
        count = cum[:, k_hi.ravel()] - cum[:, k_lo.ravel()]
        return (count / np.maximum(k_hi - k_lo, 1).ravel()[None, :]).reshape(len(base), *e_a.shape)

    return share


def _rod_silhouette_offsets(r: float, a: float, b: float) -> tuple[float, float]:
    """The two silhouette lines' offsets on the axis plane, for a camera at lateral offset a and height
    b above the axis (cross-section): roots of s²(b² − r²) + 2 a r² s − r²(a² + b²) = 0."""
    A = b * b - r * r
    disc = a * a * r * r + A * (a * a + b * b)
    q = r * math.sqrt(max(disc, 0.0))
    return (-a * r * r - q) / A, (-a * r * r + q) / A


def _weighted_line(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted least squares y = p0 + p1·x (the 2 x 2 normal equations; p1 = 0 when x has no spread)."""
    sw = max(float(w.sum()), 1e-12)
    mx, my = float(w @ x) / sw, float(w @ y) / sw
    sxx = float(w @ ((x - mx) ** 2))
    p1 = float(w @ ((x - mx) * (y - my))) / sxx if sxx > 1e-18 else 0.0
    return np.array([my - p1 * mx, p1])


def _lmeds_line_weights(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least-median-of-squares start for a robust line fit y = p0 + p1·x: the line through two
    points with the smallest median residual; weights 1 for points near it, else 0."""
    found, res, med = kernels.lmeds_line(_f64(x), _f64(y))
    if not found:
        return np.ones(len(x))
    return (res <= max(3.0 * 1.4826 * med, 2e-4)).astype(float)


@dataclass(frozen=True)
class Extent:
    """A long part's extent along its axis from the searched centre (m), and how far a
    table-darkened run between its sides continues past each end (m)."""
    plus_m: float
    minus_m: float
    dark_plus_m: float = 0.0
    dark_minus_m: float = 0.0
    short: bool = False  # the sides run along less than the shortest part: an end of it is faint or hidden


def table_like(bgr: np.ndarray, table_bgr: np.ndarray) -> np.ndarray:
    """Is each colour (n, 3) the table's (within TABLE_TOL: its texture and the image noise)?"""
    t = np.asarray(table_bgr, np.float64)
    return np.abs(bgr - t).max(axis=-1) <= TABLE_TOL[0] + TABLE_TOL[1] * float(t.max())


def shadow_like(bgr: np.ndarray, table_bgr: np.ndarray) -> np.ndarray:
    """Is each colour (n, 3) the table's darkened (a cast shadow: the same colour scaled by
    SHADOW_K, within SHADOW_TOL)? Colour agnostic: the table is measured beside the part, as one
    colour (3,) or one per sample (n, 3)."""
    bgr = np.asarray(bgr).reshape(-1, 3)
    bgr = np.ascontiguousarray(bgr, dtype=bgr.dtype if bgr.dtype in (np.float32, np.float64) else np.float32)
    t = _f64(np.asarray(table_bgr, np.float64).reshape(-1, 3))
    return kernels.shadow_like(bgr, t, SHADOW_K[0], SHADOW_K[1], SHADOW_TOL[0], SHADOW_TOL[1])


def _on_others(sp: EdgeSampler, pts: np.ndarray, z_m: float, others: tuple[Box, ...], own: np.ndarray) -> np.ndarray:
    """Which points (n, 2) of the plane z = z_m lie, seen along their rays on the rectified plane
    z = 0 where the network found the parts, inside another part's box shrunk by OTHER_MARGIN_M
    (parts lie side by side, never stacked: such a point is the other part's). Only boxes scoring
    OTHER_MIN_SCORE or more count (a faint false box can lie across a part), and not one that
    holds `own`, the part's own centre (a second box of the same part)."""
    out = np.zeros(len(pts), bool)
    if not others:
        return out
    C, Hc = sp.C, sp.C[2]
    k = Hc / max(Hc - z_m, 1e-6)
    q = C[:2] + (np.concatenate([pts, own[None, :]]) - C[:2]) * k
    for o in others:
        if o.score < OTHER_MIN_SCORE:
            continue
        u = np.array([math.cos(o.yaw_rad), math.sin(o.yaw_rad)])
        d = q - (o.x_m, o.y_m)
        inside = ((np.abs(d @ u) <= o.length_m / 2 - OTHER_MARGIN_M)
                  & (np.abs(d[:, 1] * u[0] - d[:, 0] * u[1]) <= o.width_m / 2 - OTHER_MARGIN_M))
        if not inside[-1]:
            out |= inside[:-1]
    return out


def _grown_dark(shadow: np.ndarray, flat: np.ndarray, core_n: int = 3, grow_n: int = 2) -> np.ndarray:
    """A rod's extent samples that are a cast shadow: the table's colour darkened (`shadow`) and
    flat across, and the samples within `grow_n` of a run of at least `core_n` such samples that
    are only darkened (at a shadow's edges, where its sides fall off onto the table, it is not
    flat)."""
    dark = shadow & flat
    n = len(dark)
    if n == 0 or not dark.any():
        return dark
    run = np.cumsum(np.r_[dark[0], dark[1:] & ~dark[:-1]]) * dark  # run number per sample, 0 outside
    sizes = np.bincount(run)
    core = dark & (sizes[run] >= core_n)
    grown = core.copy()
    for k in range(1, grow_n + 1):
        grown[k:] |= core[:-k]
        grown[:-k] |= core[k:]
    return dark | (grown & shadow)


def _extent(sp: EdgeSampler, c: np.ndarray, u: np.ndarray, v: np.ndarray, off_hi: float, off_lo: float, z_m: float,
            nominal_L: float, window_m: float, colour_tol: float | None = None, rounded: bool = False,
            table_bgr: np.ndarray | None = None, weak_below: float = 1.0, others: tuple[Box, ...] = (),
            tells_shadow: bool = True) -> Extent | None:
    """Where along u both long sides (the lines at lateral offsets off_hi, off_lo on the plane z_m)
    show an edge: the part's extent (a_plus, a_minus from `c`, to the sample spacing). A rod cap's
    boundary, a highlight, or a neighbour touching an end is one strong edge across the part; the
    long sides run its whole length. The stretch of length within tolerance that holds the most
    side evidence above the table's level is the part (the network's length and centre are its
    least certain outputs). `colour_tol` (a part of one colour): the middle line must also keep
    the colour of the part's middle within this (grey levels, any channel), so the part's cast
    shadow, whose edges run along the sides too, is not taken for more of it. A sample whose
    colour is the table's darkened (`shadow_like`; for a `rounded` part, a rod, also flat across,
    where a cylinder is shaded) counts a little against the stretch, and the run of such samples
    just past each end is returned (`Extent.dark_*`): a shadow, or a dark cap colour cannot tell
    from one, where the end's own edge decides. A rod's sample whose sides only just stand out
    (EXTENT_FAINT) over a middle neither the table's colour nor its shadow, and shaded across,
    counts half (a light cap on a light table). None when the sides' edges along the middle are
    less than `weak_below` times those beside it (they barely stand out: a white rod's shaded flank
    on a grey table), or when they do not run along any stretch of the part's length. A sample on
    another part's box (`others`, `_on_others`) counts as the bare table (a rod touching another's
    side with its end: the neighbour's edges run across, not along)."""
    reach = 0.53 * nominal_L + END_SPAN_M
    a = np.arange(-reach, reach + EXTENT_STEP_M / 2, EXTENT_STEP_M)
    n = len(a)
    base = c + a[:, None] * u
    s = np.arange(-window_m - 2 * DS_M, window_m + 2 * DS_M + DS_M / 2, DS_M)
    g = sp.gradient(np.concatenate([base + off_hi * v, base + off_lo * v]),
                    np.concatenate([np.repeat(v[None], n, 0), np.repeat(-v[None], n, 0)]), s, z_m)
    peak = g[:, 2:-2].max(axis=1)
    ev = np.minimum(peak[:n], peak[n:])  # both sides: a neighbour's edge beside one side does not count
    inside = ev[np.abs(a) <= 0.25 * nominal_L]
    level_in = _med(inside) if len(inside) else 0.0
    k15 = int(0.15 * (len(ev) - 1))
    level_out = float(np.partition(ev, k15)[k15])  # the 15th percentile (the table beside the part)
    if level_in <= weak_below * level_out:
        return None
    tau = level_out + EXTENT_LEVEL * (level_in - level_out)
    covered = ev > tau
    middle = np.abs(a) <= 0.25 * nominal_L
    dark = np.zeros(n, bool)
    faint = np.zeros(n, bool)
    mid_col = None  # a rod's middle line's colours
    if not rounded:  # a flat top of one colour (`colour_tol`), or no colour test
        col = sp.colours(np.concatenate([base, base + (off_hi + TABLE_BESIDE_M) * v, base + (off_lo - TABLE_BESIDE_M) * v]),
                         z_m).reshape(3, n, 3)
        if colour_tol is not None:
            ref = _med0(col[0][middle])
            covered &= np.abs(col[0] - ref).max(axis=1) <= colour_tol
        table = max((_med0(col[k]) for k in (1, 2)), key=lambda t: float(t.sum()))  # a shadow darkens one side
        dark = shadow_like(col[0], table)
        if np.mean(dark[middle]) >= 0.5:
            dark[:] = False
    elif table_bgr is not None:
        # the part's cast shadow has edges along both sides too: a sample that is the table's colour
        # darkened and flat across (a cylinder's top is shaded across its width) is not the part
        # (`tells_shadow` False where the part's own middle looks so: then only the bare table and a
        # faint cap are told by the table's colour)
        table = table_bgr
        mid = 0.5 * (off_hi + off_lo)
        half = 0.5 * (off_hi - off_lo)
        lines = [base + (mid + f * half) * v for f in (0.0, -SHADING_AT, SHADING_AT)]
        col = sp.colours(np.concatenate(lines), z_m).reshape(3, n, 3)
        mid_col = col[0]
        flat = _flat_across(col[0], col[1], col[2], smooth=True)
        if tells_shadow:
            dark = _grown_dark(shadow_like(col[0], table), flat)
        if ROD_TABLE_MIDDLE:
            # the bare table between the sides (its colour, flat across): not the rod, whatever edges
            # run beside it (a neighbour's rim crossing each side line past an end)
            covered &= ~(table_like(col[0], table) & flat)
        # a light cap on a light table: sides that only just stand out, over a middle that is neither
        # the table nor its shadow and shaded across, count half
        # (a middle clipped at white may look flat: its lit side is as white as a clipped light table)
        faint = (~covered & (ev > level_out + EXTENT_FAINT * (level_in - level_out))
                 & (~flat | (FAINT_CLIPPED and (col[0].min(axis=1) >= CLIPPED_LEVEL))) & ~dark
                 & (np.abs(col[0] - table).max(axis=1) > FAINT_COLOUR_TOL))
    if others:
        on_other = _on_others(sp, base, z_m, others, c)
        covered &= ~on_other
        faint &= ~on_other
    weight = np.where(covered, np.where(dark, SHADOW_WEIGHT, 1.0), np.where(faint, FAINT_WEIGHT, -1.0))
    Q = np.concatenate([[0.0], np.cumsum(weight)])
    lo_k = int(math.floor(((1 - SIZE_TOL) * nominal_L - LENGTH_MARGIN_M) / EXTENT_STEP_M)) - 2
    hi_k = int(math.ceil(((1 + SIZE_TOL) * nominal_L + LENGTH_MARGIN_M) / EXTENT_STEP_M)) + 2
    arg, short = None, False
    ks = np.arange(max(lo_k, 1), min(hi_k, n - 1) + 1)  # stretches of k samples, all at once
    if len(ks):
        starts = np.arange(n + 1)
        ends = starts[None, :] + ks[:, None]
        tot = np.where(ends <= n, Q[np.minimum(ends, n)] - Q[None, :], -np.inf)
        flat_best = np.argmax(tot, axis=1)  # per length, the first best start
        row = int(np.argmax(tot[np.arange(len(ks)), flat_best]))  # the first length with the best sum
        i, k = int(flat_best[row]), int(ks[row])
        arg = (i, i + k - 1)
        short = row == 0
    if arg is None or int(np.count_nonzero(covered[arg[0]:arg[1] + 1])) < EXTENT_COVERED * (arg[1] - arg[0] + 1):
        return None  # the sides do not run along the stretch: the lines are off the part (a wrong yaw)
    # beyond each end, the table-darkened run between the sides: the part's shadow, or a dark cap
    # that colour cannot tell from one (the ends' own edges decide there)
    grey = covered & dark
    if rounded and mid_col is not None and _two_colours(mid_col, arg):
        grey[:] = False  # the cap is in the extent: a darkened run past either end is not more of it
    grow = []
    for i, step in ((arg[1] + 1, 1), (arg[0] - 1, -1)):
        k = 0
        while 0 <= i + step * k < n and (grey[i + step * k] or (0 <= i + step * (k + 1) < n and grey[i + step * (k + 1)])):
            k += 1
        grow.append(k * EXTENT_STEP_M)
    return Extent(float(a[arg[1]]) + EXTENT_STEP_M / 2, float(a[arg[0]]) - EXTENT_STEP_M / 2, grow[0], grow[1], short)


def _two_colours(middle: np.ndarray, arg: tuple[int, int]) -> bool:
    """Does a rod's extent (samples arg[0] … arg[1] of its middle line's colours) show its body and
    its cap, one at each end (the median colours of the TWO_COLOUR_AT samples just inside each end
    differ by more than TWO_COLOUR_TOL in a channel)? Only one colour shows when a cap that
    colour cannot tell from the rod's shadow was left out."""
    if not TWO_COLOURS:
        return False
    lo, hi = arg
    k0, k1 = TWO_COLOUR_AT
    if hi - lo + 1 < 2 * k1:
        return False
    a, b = _med0(middle[lo + k0:lo + k1]), _med0(middle[hi - k1 + 1:hi - k0 + 1])
    return float(np.abs(a - b).max()) > TWO_COLOUR_TOL


def _sides(sp: EdgeSampler, c: np.ndarray, u: np.ndarray, length: float, half_width: float, z_m: float,
           more: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The median colours beside a part's two long sides (9 places along 80 % of its length,
    TABLE_BESIDE_M and twice that outside each side), and the colours at `more` points, in one
    sampling call."""
    v = np.array([-u[1], u[0]])
    a = np.linspace(-0.4, 0.4, 9) * length
    off = np.array([half_width + TABLE_BESIDE_M, half_width + 2 * TABLE_BESIDE_M])
    pts = [(c + a[:, None, None] * u + sgn * off[None, :, None] * v).reshape(-1, 2) for sgn in (1.0, -1.0)]
    k = len(pts[0])
    col = sp.colours(np.concatenate(pts + ([more] if more is not None else [])), z_m)
    return _med0(col[:k]), _med0(col[k:2 * k]), (col[2 * k:] if more is not None else None)


def _table_beside(sp: EdgeSampler, c: np.ndarray, yaw: float, length: float, width: float, z_m: float
                  ) -> tuple[np.ndarray, bool]:
    """The table's colour beside a part (the brighter of its two sides: a cast shadow darkens
    one), and whether it tells the part's shadow from the part: not where the part's own middle
    (the 5 x 3 grid of `EdgeSampler.part_colour`) is the table's colour darkened."""
    u = np.array([math.cos(yaw), math.sin(yaw)])
    v = np.array([-u[1], u[0]])
    middle = EdgeSampler.middle_points(c, u, v, length / 2, width / 2)
    side_a, side_b, col = _sides(sp, c, u, length, width / 2, z_m, middle)
    table = max((side_a, side_b), key=lambda t: float(t.sum()))
    return table, not bool(shadow_like(_med0(col)[None, :], table)[0])


def shadows_end(inside: np.ndarray, side_a: np.ndarray, side_b: np.ndarray, past: np.ndarray) -> np.ndarray:
    """Per candidate end of a rod: is it a cast shadow's end past the rod's (the colours just
    inside it, on the top line and SHADING_AT of the radius to each side, are the table's just
    past it darkened, and flat across)? A rod's own end has the rod inside it: its colour, shaded
    across like a cylinder's."""
    return shadow_like(inside, past) & _flat_across(inside, side_a, side_b)


def _no_disc(faces: np.ndarray, disc: np.ndarray, inside: np.ndarray, table_bgr: np.ndarray) -> np.ndarray:
    """Per candidate end of a rod whose end disc would face the camera (`faces`): is the disc's
    middle (`disc`) the table instead, lit at least as the rod's top just inside the end? A disc
    shows the rod's colour, or a darker one where it faces away from the light (and may then be
    a dark table's colour); a candidate one disc too far out has its top edge on the real disc's
    bottom edge and the table where its disc would be (a lit disc's top edge hardly shows)."""
    lit = disc.sum(axis=1) >= inside.sum(axis=1)
    if ROD_DISC_SHADE:  # darker than the rod's colour could be in shade
        x, r = np.asarray(disc, np.float64), np.asarray(inside, np.float64)
        lit |= (x * r).sum(axis=1) < WALL_SHADE_K[0] * (r * r).sum(axis=1)
    return faces & table_like(disc, table_bgr) & lit


def _flat_across(middle: np.ndarray, side_a: np.ndarray, side_b: np.ndarray, smooth: bool = False) -> np.ndarray:
    """Per sample, is a rod's top flat across towards one side at least (its middle's colour and
    one side's at SHADING_AT of the half width agree within SHADING_TOL)? A cylinder is shaded
    across its width; a shadow (which may lie shifted, half on the table) or the table is not.
    `smooth`: the differences through a running median of 5 along the samples first (noise;
    wrapping at the ends)."""
    across = kernels.across_difference(_f32(middle), _f32(side_a), _f32(side_b), smooth)
    return across <= SHADING_TOL[0] + SHADING_TOL[1] * _f32(middle).max(axis=1)


def refine_rod(sp: EdgeSampler, cx: float, cy: float, yaw: float, length: float, diameter: float,
               nominal_d: float, nominal_L: float, iterations: int = ITERATIONS["rod"],
               windows: tuple[float, ...] = WIN_M, others: tuple[Box, ...] = (), use_extent: bool = True
               ) -> Refined | None:
    """`use_extent=False`: the ends searched near the network's centre (WEAK_SPAN_M), as where
    the sides give no extent."""
    C, Hc = sp.C, sp.C[2]
    rms = 0.0
    ext = None
    table, tells_shadow = _table_beside(sp, np.array([cx, cy]), yaw, length, diameter, diameter / 2)
    shadow_of = table if tells_shadow else None  # the table's colour, for telling the rod's shadow from it
    for it in range(iterations):
        win = windows[min(it, len(windows) - 1)]
        r = diameter / 2
        u = np.array([math.cos(yaw), math.sin(yaw)])
        v = np.array([-u[1], u[0]])
        c = np.array([cx, cy])
        lat_C = float((C[:2] - c) @ v)
        ax_C = float((C[:2] - c) @ u)
        b = Hc - r
        s_lo, s_hi = _rod_silhouette_offsets(r, lat_C, b)
        # --- the long sides, on the axis plane z = r
        m = 16
        a = np.linspace(-0.8, 0.8, m) * length / 2
        base = c + a[:, None] * u
        half_now = (s_hi - s_lo) / 2
        lo_n, hi_n = (_rod_silhouette_offsets(nominal_d / 2 * f, lat_C, Hc - nominal_d / 2 * f) for f in (0.94, 1.06))
        h_lo, h_hi = (lo_n[1] - lo_n[0]) / 2 - half_now, (hi_n[1] - hi_n[0]) / 2 - half_now
        s = _pair_samples(win, h_lo, h_hi, 0.006)
        g = sp.gradient(np.concatenate([base + s_hi * v, base + s_lo * v]),
                        np.concatenate([np.repeat(v[None], m, 0), np.repeat(-v[None], m, 0)]), s, r,
                        shadow_of=shadow_of)
        zero = np.zeros(m)
        between = None  # the first pass's pairs have their inside checked (the next one's windows stay near them)
        if it == 0 and shadow_of is not None:
            between = _table_between(sp, base, v, s_lo, s_hi, float(s[-1]), r, shadow_of)
        e_hi, e_lo, st_hi, st_lo = _pick_pairs(g[:m], g[m:], s, zero, zero, win, h_lo, h_hi, size_bias=ROD_SIZE_BIAS,
                                               between=between)
        ok = _strong(st_hi) & _strong(st_lo)
        if ok.sum() < 4:
            return None
        hi = s_hi + e_hi[ok]
        lo = s_lo - e_lo[ok]
        mid = 0.5 * (hi + lo)
        wid = hi - lo
        # axis line: lateral = p0 + slope·a (robust), diameter from the silhouettes' separation
        A = np.column_stack([np.ones(ok.sum()), a[ok]])
        wts = _lmeds_line_weights(a[ok], mid)
        for _it in range(4):
            coef = _weighted_line(a[ok], mid, wts * wts)  # lstsq of the rows scaled by the weights
            wts = _robust(mid - A @ coef)
        rms = float(np.sqrt(np.sum(wts * (mid - A @ coef) ** 2) / max(wts.sum(), 1)))
        width_seen = _med(wid[wts > 0]) if np.any(wts > 0) else _med(wid)
        mid0 = 0.5 * sum(_rod_silhouette_offsets(r, lat_C, b))
        c = c + (coef[0] - mid0) * v
        yaw = yaw + math.atan(coef[1])
        # diameter: solve width(r) = width_seen (a fixed point; width ≈ 2r·sqrt(a² + b²)/b)
        for _k in range(3):
            lo_r, hi_r = _rod_silhouette_offsets(r, lat_C, Hc - r)
            r = r * width_seen / max(hi_r - lo_r, 1e-6)
        u = np.array([math.cos(yaw), math.sin(yaw)])
        v = np.array([-u[1], u[0]])
        lat_C = float((C[:2] - c) @ v)
        ax_C = float((C[:2] - c) @ u)
        if it == 0 and use_extent:  # the extent from the silhouettes first: the network's centre can be far off along the axis
            s_lo, s_hi = _rod_silhouette_offsets(r, lat_C, Hc - r)
            ext = _extent(sp, c, u, v, s_hi, s_lo, r, nominal_L, EXTENT_SIDE_M["rod"], rounded=True,
                          table_bgr=table if (tells_shadow or ROD_TABLE_ALWAYS) else None, tells_shadow=tells_shadow,
                          weak_below=WEAK_CONTRAST, others=others)  # with none, the ends are searched near the network's centre
            if ext is not None:
                c = c + 0.5 * (ext.plus_m + ext.minus_m) * u
                ax_C = float((C[:2] - c) @ u)
        # --- the ends, along the axis on the plane z = r
        k_top = (Hc - r) / (Hc - 2 * r)
        k_bot = (Hc - r) / Hc
        tip_lat = -lat_C * (k_top - 1.0)
        lats = tip_lat + np.linspace(-0.3, 0.3, 5) * r
        # both ends together: the length within its tolerance, the centre anywhere within the span
        # (the network's length is its least certain output); each end's evidence at distance a
        # from the current centre: its disc's top (camera's foot inside the end), or top and bottom
        span = (EXTENT_WIN_M if ext is not None else WEAK_SPAN_M) if it == 0 else WIN_M[-1]
        # past an end of the extent, its table-darkened run (a shadow, or a dark cap) is searched too,
        # each millimetre of it taken costing a little of that end's best evidence
        half_ext = 0.5 * (ext.plus_m - ext.minus_m) if (it == 0 and ext is not None) else 0.0
        dark = (ext.dark_plus_m, ext.dark_minus_m) if (it == 0 and ext is not None) else (0.0, 0.0)
        # an extent at the shortest length holds the rod's sides, not its ends: each end may lie
        # beyond it, free, up to the longest length
        slack = 0.0
        if it == 0 and ext is not None and ext.short:
            slack = (1 + SIZE_TOL) * nominal_L + LENGTH_MARGIN_M - 2 * half_ext + EXTENT_WIN_M
        de = DS_M / 2
        top_a = max(nominal_L * 0.53 + span, half_ext + slack)
        grids = [np.arange(nominal_L * 0.47 - span, top_a + d + de / 2, de) for d in dark]
        se_end = float(max(grids[0][-1], grids[1][-1])) * k_top + 0.006
        ends_at = []
        for sign, a_grid in ((1.0, grids[0]), (-1.0, grids[1])):
            A = sign * a_grid
            far = sign * (A - ax_C) > 0  # the camera's foot lies inside this end
            pos_top = sign * (ax_C + (A - ax_C) * k_top)
            pos_bot = sign * (ax_C + (A - ax_C) * k_bot)
            ends_at.append((far, pos_top, pos_bot, np.concatenate([pos_top, pos_bot[~far]])))
        # the samples of the lines from the centre out that the positions read (and 3 more each side
        # for the derivative), both ends' lines in one call: the same grid as from the centre
        used = np.concatenate([e[3] for e in ends_at])
        i0 = max(0, int(math.floor(float(used.min()) / DS_M)) - 3)
        i1 = min(int(math.ceil(se_end / DS_M)), int(math.ceil(float(used.max()) / DS_M)) + 4)
        se = np.arange(i0, i1) * DS_M
        nl = len(lats)
        g2 = sp.gradient(np.tile(c + lats[:, None] * v, (2, 1)), np.repeat(np.array([u, -u]), nl, axis=0), se, r)
        # an end has the rod's colour inside it all the way in (a cap covers a fifth of the length
        # at least): the colours just inside a candidate and further in (END_COLOUR_IN_M) agree; a
        # neighbour's edge past the end has the neighbour or the table just inside it
        tip = c + tip_lat * v
        # a cast shadow's end past the rod's has the table darkened and flat across just inside it, and
        # the table just past it: the colours at 1.5 mm inside (also SHADING_AT of the radius to each
        # side) and END_OUT_M past each candidate
        blocks = ((END_COLOUR_IN_M[0], 0.0), (END_COLOUR_IN_M[1], 0.0), (END_COLOUR_IN_M[0], -SHADING_AT),
                  (END_COLOUR_IN_M[0], SHADING_AT), (-END_OUT_M, 0.0))
        inner = np.concatenate([sign * (e[1] - d_in)[:, None] * u + tip + f * r * v for d_in, f in blocks
                                for sign, e in zip((1.0, -1.0), ends_at, strict=True)]
                               # an end disc facing the camera shows between its top's and its bottom's edges
                               + [sign * (0.5 * (e[1] + e[2]))[:, None] * u + tip
                                  for sign, e in zip((1.0, -1.0), ends_at, strict=True)])
        # and, past an extent's end with nothing dark beyond it, the rod's colour there
        ref_at = [tip + sign * (half_ext - END_REF_IN_M) * u for sign in (1.0, -1.0)]
        col_in = sp.colours(np.concatenate([inner, np.array(ref_at)]), r)
        col_ref, col_in = col_in[-2:], col_in[:-2]
        n_all = len(grids[0]) + len(grids[1])  # both ends' candidates, block by block
        near_in, far_in, side_a, side_b, past, disc = (col_in[q * n_all:(q + 1) * n_all] for q in range(6))
        off_all = (np.abs(near_in - far_in).max(axis=1) > END_COLOUR_TOL) | shadows_end(near_in, side_a, side_b, past)
        if shadow_of is not None:
            off_all |= _no_disc(np.concatenate([~e[0] & (np.abs(e[1] - e[2]) >= DISC_MIN_M) for e in ends_at]),
                                disc, near_in, shadow_of)
        ev = []
        for k, ((far, pos_top, pos_bot, _), a_grid, d) in enumerate(zip(ends_at, grids, dark, strict=True)):
            g = g2[k * nl:(k + 1) * nl].mean(axis=0)
            e = np.interp(pos_top, se, g) + np.where(far, 0.0, np.interp(pos_bot, se, g))
            at = 0 if k == 0 else len(grids[0])
            off = off_all[at:at + len(a_grid)]
            if half_ext > 0 and d == 0 and not slack:
                off = off | (np.abs(near_in[at:at + len(a_grid)] - col_ref[k]).max(axis=1) > END_COLOUR_TOL)
            e = e * np.where(off, 0.2, 1.0)
            if half_ext > 0:  # the extent's end is known to about its sample spacing: further costs
                beyond = np.where(a_grid > half_ext, np.maximum(a_grid - half_ext - slack, 0.0), half_ext - a_grid)
                e = e - EXTENT_COST_PER_M * float(e.max()) * np.maximum(beyond - EXTENT_FREE_M, 0.0)
            if d > 0:
                e = e - DARK_COST_PER_M * float(e.max()) * np.maximum(a_grid - half_ext, 0.0)
            ev.append(e)
        tot = ev[0][:, None] + ev[1][None, :]  # [i, j]: + end at grids[0][i], − end at −grids[1][j]
        length_ok = np.abs(grids[0][:, None] + grids[1][None, :] - nominal_L) <= SIZE_TOL * nominal_L + LENGTH_MARGIN_M
        shift = grids[0][:, None] - grids[1][None, :]
        shift_ok = (shift <= 2 * span + dark[0] + slack) & (shift >= -2 * span - dark[1] - slack)
        tot = np.where(length_ok & shift_ok, tot, -np.inf)
        i, j = np.unravel_index(int(np.argmax(tot)), tot.shape)
        ends = [float(grids[0][i]), -float(grids[1][j])]
        a_plus, a_minus = ends
        c = c + 0.5 * (a_plus + a_minus) * u
        length = a_plus - a_minus
        diameter = 2 * r
        cx, cy = float(c[0]), float(c[1])
        if not (length > 0 and diameter > 0):
            return None
    return Refined(cx, cy, diameter, wrap_half(yaw), float(length), float(diameter), rms, True)


class Looks(NamedTuple):
    """What a rod's middle line and the lines SHADING_AT of its half width each side look like
    (shares of their samples): `flat` middle flat across (a cylinder's top is shaded across its
    width; a shadow or the table is not), `dark` middle flat and the surroundings' colour darkened
    (a cast shadow), `table` middle the surroundings' colour; `shadow_*` the surroundings' colour
    darkened, flat or not, on the middle line and on the lines at −SHADING_AT and +SHADING_AT;
    `bare` the table's colour or its shadow, over all three lines."""
    flat: float
    dark: float
    table: float
    shadow_mid: float
    shadow_minus: float
    shadow_plus: float
    bare: float


def _middle_looks(sp: EdgeSampler, out: Refined, beside: tuple[np.ndarray, ...]) -> Looks:
    """`Looks` of a rod's measurement (25 samples over 80 % of its length on each line, on its axis
    plane), against the colours of either side's surroundings (`beside`)."""
    u = np.array([math.cos(out.yaw_rad), math.sin(out.yaw_rad)])
    v = np.array([-u[1], u[0]])
    r = out.width_m / 2
    a = np.linspace(-0.4, 0.4, 25) * out.length_m
    base = np.array([out.x_m, out.y_m]) + a[:, None] * u
    n = len(a)
    col = sp.colours(np.concatenate([base + f * r * v for f in (0.0, -SHADING_AT, SHADING_AT)]), r)
    flat = _flat_across(col[:n], col[n:2 * n], col[2 * n:])
    shadow = np.zeros(len(col), bool)
    table = np.zeros(len(col), bool)
    for t in beside:
        shadow |= shadow_like(col, t)
        table |= table_like(col, t)
    sh = shadow.reshape(3, -1)
    return Looks(float(flat.mean()), float((sh[0] & flat).mean()), float(table[:n].mean()), float(sh[0].mean()),
                 float(sh[1].mean()), float(sh[2].mean()), float((shadow | table).mean()))


def _off_the_shadow(sp: EdgeSampler, out: Refined, spec: ObjectSpec, cx: float, cy: float, yaw: float,
                    width: float, others: tuple[Box, ...] = ()) -> Refined:
    """A rod measured on its own cast shadow lying alongside (the shadow's edges run along the
    sides too, and the network's box (cx, cy, yaw, width) can sit across rod and shadow), looked
    for half a diameter and one diameter aside:
    - where the measured middle is the surroundings' colour darkened and flat across (on the
      shadow), to each side;
    - where the measured middle is mostly darkened and so is one side's line but not the other's
      (half on the rod, half on its shadow: the pair was a line inside the rod and the shadow's
      outer edge), towards the side that is not.
    A candidate whose middle is the table's colour is not taken (a line half on the rod's flank is
    not flat across either). Beside a measurement on the shadow, one is taken where its middle is
    shaded like a cylinder's and, half a diameter aside, the table's colour and its shadow cover
    OFF_SHADOW_GAIN less of its lines (`Looks.bare`: a dark rod's flank is darkened too); beside
    one half on it, where they cover HALF_SHADOW_GAIN less. The least bare is kept."""
    u = np.array([math.cos(out.yaw_rad), math.sin(out.yaw_rad)])
    v = np.array([-u[1], u[0]])
    c = np.array([out.x_m, out.y_m])
    side_a, side_b, _ = _sides(sp, c, u, out.length_m, out.width_m / 2, out.width_m / 2)
    beside = (side_a, side_b)
    look = _middle_looks(sp, out, beside)
    on_shadow = look.dark >= SHADOW_MIDDLE
    lit = 0.0  # the side (of v) whose line is not darkened, where the rod lies half on its shadow
    if not on_shadow and look.shadow_mid >= HALF_SHADOW_MIDDLE:
        if look.shadow_minus >= SHADOW_MIDDLE and look.shadow_plus < 1 - SHADOW_MIDDLE:
            lit = 1.0
        elif look.shadow_plus >= SHADOW_MIDDLE and look.shadow_minus < 1 - SHADOW_MIDDLE:
            lit = -1.0
    if not on_shadow and not lit:
        return out
    best = None
    for sgn in ((1.0, -1.0) if on_shadow else (lit,)):
        for k in OFF_SHADOW_STEPS:
            p = c + sgn * k * out.width_m * v
            cand = refine_rod(sp, float(p[0]), float(p[1]), out.yaw_rad, out.length_m, out.width_m, spec.height_m,
                              spec.width_m, others=others)
            if cand is None or _across(cand, cx, cy, yaw) > 0.5 * max(width, 0.005) + 0.006:
                continue
            got = _middle_looks(sp, cand, beside)
            if got.table >= 1 - SHADOW_MIDDLE:
                continue
            if on_shadow:  # shaded like a cylinder, and, half a diameter aside (on the rod's flank?), less bare
                ok = got.flat < 1 - SHADOW_MIDDLE and (k == OFF_SHADOW_STEPS[-1] or got.bare <= look.bare - OFF_SHADOW_GAIN)
            else:
                ok = got.bare <= look.bare - HALF_SHADOW_GAIN
            if ok and (best is None or got.bare < best[0]):
                best = (got.bare, cand)
    return out if best is None else best[1]


# ----------------------------------------------------------------------------- dispatch


def _across(out: Refined, cx: float, cy: float, yaw: float) -> float:
    """How far a refined centre lies across the line through (cx, cy) along yaw."""
    return abs(-(out.x_m - cx) * math.sin(yaw) + (out.y_m - cy) * math.cos(yaw))


def _moved_far(out: Refined | None, box: Box, cx: float, cy: float, nominal_length_m: float) -> bool:
    """Did a long part's measurement move along the network's axis further than MOVE_MAX of its
    length from a confident box (score CONFIDENT_SCORE or more)? Such a box's centre is within
    about a tenth of the length (rods: 11 mm at most over 1350 on the development scenes); a
    measurement further off took a shadow, a dark cap or a neighbour for the part."""
    if out is None or box.score < CONFIDENT_SCORE:
        return False
    along = abs((out.x_m - cx) * math.cos(box.yaw_rad) + (out.y_m - cy) * math.sin(box.yaw_rad))
    return along > MOVE_MAX * nominal_length_m


def seen_height_m(spec: ObjectSpec) -> float:
    """The height whose parallax the rectified image shows: the top face; a rod's axis."""
    return spec.thickness_m / 2 if spec.resolved_shape == "rod" else spec.thickness_m


def _corners(c: np.ndarray, u: np.ndarray, half_l: float, half_w: float) -> np.ndarray:
    """A rectangle's four corners and its centre (5, 2)."""
    v = np.array([-u[1], u[0]])
    return np.array([c + sx * half_l * u + sy * half_w * v for sx in (-1, 1) for sy in (-1, 1)] + [c])


def _inside(pts: np.ndarray, c: np.ndarray, u: np.ndarray, half_l: float, half_w: float, margin_m: float) -> bool:
    d = pts - c
    return bool(np.any((np.abs(d @ u) <= half_l + margin_m) & (np.abs(d[:, 0] * -u[1] + d[:, 1] * u[0]) <= half_w + margin_m)))


def _near(c: np.ndarray, u: np.ndarray, half_l: float, half_w: float, others: tuple[Box, ...], margin_m: float) -> bool:
    """Does another part's box come within about `margin_m` of this rectangle? (Either one's
    corners or centre inside the other grown by the margin: conservative for boxes of these sizes.)"""
    mine = _corners(c, u, half_l, half_w)
    for o in others:
        co, uo = np.array([o.x_m, o.y_m]), np.array([math.cos(o.yaw_rad), math.sin(o.yaw_rad)])
        if _inside(mine, co, uo, o.length_m / 2, o.width_m / 2, margin_m) or \
                _inside(_corners(co, uo, o.length_m / 2, o.width_m / 2), c, u, half_l, half_w, margin_m):
            return True
    return False


def _blocked(p: np.ndarray, others: tuple[Box, ...], margin_m: float) -> bool:
    """Does a point of the workspace plane lie on (or within `margin_m` of) another part's box?"""
    return any(_inside(p[None, :], np.array([o.x_m, o.y_m]), np.array([math.cos(o.yaw_rad), math.sin(o.yaw_rad)]),
                       o.length_m / 2, o.width_m / 2, margin_m) for o in others)


def complete_hidden_end(out: Refined, nominal_length_m: float, others: tuple[Box, ...]) -> Refined:
    """A long part measured shorter than its tolerance, with one end against another part: that
    end is hidden (a taller neighbour stands between it and the camera, or the neighbour's edge
    took it). The free end is measured; the part is its nominal length from there."""
    if out.length_m >= HIDDEN_SHORT * nominal_length_m or not others:
        return out
    u = np.array([math.cos(out.yaw_rad), math.sin(out.yaw_rad)])
    c = np.array([out.x_m, out.y_m])
    ends = (c + u * out.length_m / 2, c - u * out.length_m / 2)
    blocked = [_blocked(e, others, HIDDEN_MARGIN_M) for e in ends]
    if blocked[0] == blocked[1]:
        return out
    free, sign = (ends[1], 1.0) if blocked[0] else (ends[0], -1.0)  # from the free end towards the hidden one
    c = free + sign * u * nominal_length_m / 2
    return Refined(float(c[0]), float(c[1]), out.z_m, out.yaw_rad, nominal_length_m, out.width_m, out.edge_rms_m,
                   out.refined)


def remeasure_long(sp: EdgeSampler, spec: ObjectSpec, x_m: float, y_m: float, yaw_rad: float, length_m: float,
                   width_m: float, others: tuple[Box, ...] = ()) -> Refined | None:
    """A long part measured again on its edges from a pose known to within a millimetre or two
    (the end check's, `ends`): narrow windows, the ends searched near it (no extent)."""
    if spec.resolved_shape == "rod":
        return refine_rod(sp, x_m, y_m, yaw_rad, length_m, width_m, spec.height_m, spec.width_m,
                          windows=ROD_NARROW_WIN_M, others=others, use_extent=False)
    nominal = (max(spec.width_m, spec.height_m), min(spec.width_m, spec.height_m))
    return refine_box(sp, x_m, y_m, yaw_rad, length_m, width_m, spec.thickness_m, nominal, others, use_extent=False)


def refine(sp: EdgeSampler, box: Box, spec: ObjectSpec, others: tuple[Box, ...] = ()) -> Refined:
    """The part measured on the image; the network's box (parallax removed) if the edges fail.
    `others`: the frame's other boxes (a long part's end hidden by one is completed)."""
    C, Hc = sp.C, sp.C[2]
    h = seen_height_m(spec)
    k = (Hc - h) / Hc  # the rectified plane z = 0 -> the plane z = h, along rays from C
    cx, cy = C[0] + (box.x_m - C[0]) * k, C[1] + (box.y_m - C[1]) * k
    length, width = box.length_m * k, box.width_m * k
    shape = spec.resolved_shape
    nominal = (max(spec.width_m, spec.height_m), min(spec.width_m, spec.height_m))
    nominal_long = long_footprint(nominal)  # a long box: its extent is searched like a rod's
    out = None
    near_the_box: Callable[[], Refined | None] | None = None  # a long part measured again without its extent
    if shape == "rod":
        out = refine_rod(sp, cx, cy, box.yaw_rad, length, width, spec.height_m, spec.width_m, others=others)
        if out is not None:
            moved_across = _across(out, cx, cy, box.yaw_rad) > ROD_ACROSS_MAX_M
            if moved_across or abs(wrap_half(out.yaw_rad - box.yaw_rad)) > ROD_YAW_MAX_RAD:
                # the silhouettes moved further off the network's axis, or turned further from it,
                # than its error: a cast shadow or a neighbour lying alongside took a side. Measured
                # again close to the network's axis; a turned one is kept where the two agree along it
                again = refine_rod(sp, cx, cy, box.yaw_rad, length, width, spec.height_m, spec.width_m,
                                   windows=ROD_NARROW_WIN_M, others=others)
                if again is not None and (moved_across or abs((again.x_m - out.x_m) * math.cos(out.yaw_rad)
                                                               + (again.y_m - out.y_m) * math.sin(out.yaw_rad))
                                          <= ROD_ALONG_AGREE_M):
                    out = again
            out = _off_the_shadow(sp, out, spec, cx, cy, box.yaw_rad, width, others)
        near_the_box = partial(refine_rod, sp, cx, cy, box.yaw_rad, length, width, spec.height_m, spec.width_m,
                               others=others, use_extent=False)
    elif shape == "cylinder":
        out = refine_puck(sp, cx, cy, (length + width) / 4, spec.thickness_m, (spec.width_m + spec.height_m) / 4)
    else:
        out = refine_box(sp, cx, cy, box.yaw_rad, length, width, spec.thickness_m, nominal, others)
        if nominal_long:
            near_the_box = partial(refine_box, sp, cx, cy, box.yaw_rad, length, width, spec.thickness_m, nominal,
                                   others, use_extent=False)
    if near_the_box is not None and _moved_far(out, box, cx, cy, nominal[0]):
        again = near_the_box()  # measured again near a confident box, without the extent
        if again is not None and not _moved_far(again, box, cx, cy, nominal[0]):
            out = again
    ok = out is not None and all(math.isfinite(v) for v in (out.x_m, out.y_m, out.length_m, out.width_m, out.yaw_rad))
    if ok:  # the fit stayed on the network's part: across it within its half width, along it within the search
        d = np.array([out.x_m - cx, out.y_m - cy])
        u = np.array([math.cos(box.yaw_rad), math.sin(box.yaw_rad)])
        along, across = abs(float(d @ u)), abs(float(d[0] * -u[1] + d[1] * u[0]))
        reach = END_SPAN_M if shape == "rod" or (shape != "cylinder" and nominal_long) else WIN_M[0]
        ok = across <= 0.5 * max(width, 0.005) + 0.006 and along <= reach + 0.006
    if not ok:
        top = spec.thickness_m
        return Refined(float(cx), float(cy), top, box.yaw_rad, float(length), float(width), math.nan, False)
    if shape == "rod":
        return complete_hidden_end(out, spec.width_m, others)
    if shape != "cylinder" and nominal_long:
        if BAR_FOOT_CHECK:
            out = end_on_its_foot(sp, out, nominal[0], others)
        return complete_hidden_end(out, nominal[0], others)
    return out
