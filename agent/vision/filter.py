"""Temporal filter (pure): per tracked object, the median over the last N frames, and `settled`
once the window is full and its spread is under the tolerance (seed 000 averaged 100 samples at
10 Hz; a median ignores the odd bad frame an average would not).

Tracks: a detection continues the nearest track of the same label within `gate_m`; a track not
seen for more than `max_missed_frames` frames is dropped; a stamp that goes backwards resets the
filter (a replayed or restarted source). Yaw: a box's yaw is an axis (π-periodic) and is averaged
as such; a cylinder has none.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from schemas.config import FilterConfig
from schemas.frames import wrap_half_turn


@dataclass(frozen=True)
class Observation:
    label: str
    position_m: tuple[float, float, float]
    yaw_rad: float
    yaw_periodic: bool  # True: π-periodic axis (box); False: no yaw (cylinder)


@dataclass(frozen=True)
class Filtered:
    track_id: int
    position_m: tuple[float, float, float]
    yaw_rad: float
    settled: bool
    samples: int


@dataclass
class _Track:
    track_id: int
    label: str
    periodic: bool
    window: deque = field(default_factory=deque)
    missed: int = 0


def _axis_median(yaws: list[float]) -> tuple[float, float]:
    """Median of π-periodic angles and their spread (max deviation from it)."""
    ref = 0.5 * math.atan2(sum(math.sin(2 * a) for a in yaws), sum(math.cos(2 * a) for a in yaws))
    unwrapped = np.array([ref + wrap_half_turn(a - ref) for a in yaws])
    med = float(np.median(unwrapped))
    return wrap_half_turn(med), float(np.max(np.abs(unwrapped - med)))


class TemporalFilter:
    def __init__(self, cfg: FilterConfig) -> None:
        self.cfg = cfg
        self._tracks: list[_Track] = []
        self._next_id = 1
        self._last_stamp_ns: int | None = None

    def reset(self) -> None:
        self._tracks.clear()
        self._last_stamp_ns = None

    def update(self, stamp_ns: int, observations: list[Observation]) -> list[Filtered]:
        """Feed one frame's observations; returns one `Filtered` per observation, in order."""
        if self._last_stamp_ns is not None and stamp_ns < self._last_stamp_ns:
            self.reset()
        self._last_stamp_ns = stamp_ns
        gate = self.cfg.gate_m
        pairs = []
        for i, ob in enumerate(observations):
            p = np.asarray(ob.position_m)
            for tr in self._tracks:
                if tr.label == ob.label:
                    d = float(np.linalg.norm(np.asarray(tr.window[-1][1]) - p))
                    if d <= gate:
                        pairs.append((d, i, tr))
        pairs.sort(key=lambda x: x[0])
        assigned: dict[int, _Track] = {}
        used: set[int] = set()
        for _, i, tr in pairs:
            if i in assigned or tr.track_id in used:
                continue
            assigned[i] = tr
            used.add(tr.track_id)
        for tr in self._tracks:
            if tr.track_id not in used:
                tr.missed += 1
        self._tracks = [t for t in self._tracks if t.missed <= self.cfg.max_missed_frames]
        out = []
        for i, ob in enumerate(observations):
            tr = assigned.get(i)
            if tr is None:
                tr = _Track(track_id=self._next_id, label=ob.label, periodic=ob.yaw_periodic,
                            window=deque(maxlen=self.cfg.window))
                self._next_id += 1
                self._tracks.append(tr)
            tr.missed = 0
            tr.window.append((stamp_ns, ob.position_m, ob.yaw_rad))
            out.append(self._estimate(tr))
        return out

    def _estimate(self, tr: _Track) -> Filtered:
        pos = np.array([w[1] for w in tr.window], dtype=float)
        med = np.median(pos, axis=0)
        spread_m = float(np.max(np.linalg.norm(pos - med, axis=1)))
        if tr.periodic:
            yaw, spread_rad = _axis_median([w[2] for w in tr.window])
        else:
            yaw, spread_rad = float(tr.window[-1][2]), 0.0
        full = len(tr.window) >= self.cfg.window
        settled = full and spread_m <= self.cfg.settle_tol_m and spread_rad <= self.cfg.settle_tol_rad
        return Filtered(track_id=tr.track_id, position_m=(float(med[0]), float(med[1]), float(med[2])),
                        yaw_rad=yaw, settled=settled, samples=len(tr.window))
