"""The edge refinement's compiled loops (`agent.vision.learned.kernels`) against the library calls
and numpy formulas they replace: the refinement's thresholds were set on those, so the samples
must be the same to the bit and the rest to rounding."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agent.vision.learned import kernels
from agent.vision.learned.rectify import project_workspace
from agent.vision.learned.refine import DS_M, EdgeSampler, _pick_pairs, shadow_like


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    return np.random.default_rng(3).integers(0, 256, (48, 64, 3), dtype=np.uint8)


def _remap(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    # cv2.remap wants fewer than 32767 columns: rows of the samples
    out = cv2.remap(img, u.reshape(10, -1), v.reshape(10, -1), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3).astype(np.float32)


@pytest.mark.parametrize("lo,hi", [(0.0, 62.0), (-5.0, 70.0), (-500.0, 900.0), (62.5, 64.5), (-1.5, 0.5)])
def test_samples_are_cv2_remaps_to_the_bit(image, lo, hi):
    rng = np.random.default_rng(int(hi))
    u = rng.uniform(lo, hi, 20000).astype(np.float32)
    v = rng.uniform(lo * 0.75, hi * 0.75, 20000).astype(np.float32)
    assert np.array_equal(kernels.sample_pixels(image, u, v), _remap(image, u, v))


def test_a_sample_at_a_non_finite_pixel_is_a_border_pixel_not_a_crash(image):
    u = np.array([np.nan, np.inf, -np.inf], np.float32)
    out = kernels.sample_pixels(image, u, np.zeros(3, np.float32))
    assert np.isfinite(out).all()
    assert np.array_equal(out[2], image[0, 0].astype(np.float32))


def _pose() -> tuple[np.ndarray, np.ndarray]:
    R, _ = cv2.Rodrigues(np.array([np.pi - 0.2, 0.1, 0.3]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [-0.2, 0.1, 0.7]
    return T, np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])


@pytest.mark.parametrize("dist", [np.array([0.05, -0.1, 0.001, 0.002, 0.02]),
                                  np.array([0.05, -0.1, 0.001, 0.002, 0.02, 0.01, -0.02, 0.005])])
def test_the_sampler_samples_where_the_lens_model_projects(dist):
    """5 coefficients in the compiled loop, longer models through `project_workspace`: the colour
    at each workspace point is cv2.remap's at its projection."""
    img = cv2.GaussianBlur(np.random.default_rng(1).integers(0, 256, (720, 1280, 3), dtype=np.uint8), (0, 0), 2)
    T, K = _pose()
    sp = EdgeSampler(img, T, K, dist)
    xy = np.random.default_rng(2).uniform([0.0, -0.05], [0.4, 0.35], (4000, 2))
    uv = project_workspace(np.column_stack([xy, np.full(len(xy), 0.012)]), T, K, dist)
    want = _remap(img, uv[:, 0].astype(np.float32), uv[:, 1].astype(np.float32))
    got = sp.colours(xy, 0.012)
    # the same pixel up to the last bit of the projection's float64 arithmetic
    assert (got == want).all(axis=1).mean() > 0.999
    assert np.abs(got - want).max() <= 2


def test_the_gradient_is_the_smoothed_derivative_along_each_line():
    rng = np.random.default_rng(4)
    v = rng.integers(0, 256, (7, 30, 3)).astype(np.float32)
    ds = 0.00025
    d = (v[:, 4:] + 2 * v[:, 3:-1] - 2 * v[:, 1:-3] - v[:, :-4]) / (8 * ds)
    want = np.zeros((7, 30), np.float32)
    want[:, 2:-2] = np.sqrt((d.astype(np.float64) ** 2).sum(axis=2))
    assert np.allclose(kernels.magnitude(v, ds), want, rtol=1e-6)


def test_median_and_tukey_weights_per_group():
    rng = np.random.default_rng(5)
    for n in (1, 2, 7, 40):
        x = rng.normal(size=n)
        assert kernels.median(x) == pytest.approx(float(np.median(x)), abs=1e-15)
    res = np.concatenate([rng.normal(0.0, 1e-3, 30), rng.normal(0.01, 2e-3, 25), [0.5]])
    groups = np.r_[np.zeros(30, np.int64), np.ones(26, np.int64)]
    want = np.zeros(len(res))
    for g in (0, 1):
        r = res[groups == g] - np.median(res[groups == g])
        q = r / (4 * max(1.4826 * np.median(np.abs(r)), 1e-4))
        want[groups == g] = np.where(np.abs(q) < 1, (1 - q * q) ** 2, 0.0)
    got = kernels.tukey_weights(res, groups)
    assert np.allclose(got, want, atol=1e-12)
    assert got[-1] == 0.0  # the outlier
    assert kernels.tukey_weights(np.zeros(0), np.zeros(0, np.int64)).shape == (0,)


def test_shadow_like_is_the_table_darkened_within_tolerance():
    table = np.array([180.0, 150.0, 60.0])
    bgr = np.array([table * 0.5, table * 0.5 + [0, 0, 20], table * 0.2, table * 0.97, [0.0, 0.0, 0.0]], np.float32)
    assert shadow_like(bgr, table).tolist() == [True, False, False, False, False]
    per_sample = shadow_like(bgr, np.tile(table, (len(bgr), 1)))
    assert per_sample.tolist() == [True, False, False, False, False]
    assert not shadow_like(bgr, np.zeros(3)).any()  # a black table: nothing is its shadow


def _peaks(centres_m: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.exp(-0.5 * ((s[None, :] - centres_m[:, None]) / 0.0004) ** 2).astype(np.float32) * 1000


def test_opposite_edges_are_found_together_with_one_size_change():
    """Side a's edge 1.5 mm out and side b's 0.5 mm out on every line: one size change of 1 mm and
    a shift of 0.5 mm per line; a line whose side b shows no edge is held by its side a."""
    s = np.arange(-0.007, 0.007 + DS_M / 2, DS_M)
    n = 6
    ga = _peaks(np.full(n, 0.0015), s)
    gb = _peaks(np.full(n, 0.0005), s)
    gb[2] = 0.0
    zero = np.zeros(n)
    ea, eb, sa, sb = _pick_pairs(ga, gb, s, zero, zero, 0.004, -0.002, 0.002)
    assert np.allclose(ea, 0.0015, atol=5e-5)
    assert np.allclose(eb[[0, 1, 3, 4, 5]], 0.0005, atol=5e-5)
    assert eb[2] == pytest.approx(0.0005, abs=2e-4)
    assert sb[2] == 0.0 and sa.min() > 0
