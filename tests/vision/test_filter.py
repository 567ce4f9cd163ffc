"""Temporal filter: median, settling, tracks, π-periodic yaw (explicit stamps, no clock)."""

from __future__ import annotations

import math

import numpy as np

from agent.vision.filter import Observation, TemporalFilter
from schemas.config import FilterConfig


def obs(x, y=0.0, yaw=0.0, label="bar", periodic=True):
    return Observation(label, (x, y, 0.01), yaw, periodic)


def test_settles_once_the_window_is_full_and_still():
    f = TemporalFilter(FilterConfig(window=5, settle_tol_m=0.001, settle_tol_rad=0.02))
    rng = np.random.default_rng(1)
    states = []
    for k in range(8):
        (r,) = f.update(k * 100_000_000, [obs(0.2 + rng.normal(0, 0.0002), yaw=1.0)])
        states.append(r.settled)
    assert states[:4] == [False] * 4 and all(states[4:])
    assert abs(r.position_m[0] - 0.2) < 0.0005


def test_median_ignores_an_outlier_and_a_moving_object_does_not_settle():
    f = TemporalFilter(FilterConfig(window=5, settle_tol_m=0.001, gate_m=0.02))
    for k, x in enumerate([0.2, 0.2, 0.215, 0.2, 0.2]):
        (r,) = f.update(k, [obs(x)])
    assert abs(r.position_m[0] - 0.2) < 1e-9 and not r.settled  # the spread includes the outlier
    g = TemporalFilter(FilterConfig(window=3, settle_tol_m=0.001))
    for k in range(6):
        (r,) = g.update(k, [obs(0.2 + 0.003 * k)])
    assert not r.settled


def test_yaw_is_an_axis_for_a_box():
    f = TemporalFilter(FilterConfig(window=4, settle_tol_rad=0.02))
    for k, yaw in enumerate([math.pi / 2 - 0.002, -math.pi / 2 + 0.002, math.pi / 2 - 0.001, -math.pi / 2 + 0.001]):
        (r,) = f.update(k, [obs(0.1, yaw=yaw)])
    assert r.settled
    assert abs(abs(r.yaw_rad) - math.pi / 2) < 0.003


def test_two_objects_keep_their_tracks_and_a_lost_track_is_dropped():
    f = TemporalFilter(FilterConfig(window=3, max_missed_frames=1))
    a, b = f.update(0, [obs(0.1), obs(0.3)])
    a2, b2 = f.update(1, [obs(0.3), obs(0.1)])
    assert (a2.track_id, b2.track_id) == (b.track_id, a.track_id)
    f.update(2, [])
    f.update(3, [])
    (c,) = f.update(4, [obs(0.1)])
    assert c.track_id not in (a.track_id, b.track_id) and c.samples == 1


def test_stamp_going_back_resets():
    f = TemporalFilter(FilterConfig(window=2))
    f.update(10, [obs(0.1)])
    (r,) = f.update(5, [obs(0.1)])
    assert r.samples == 1
