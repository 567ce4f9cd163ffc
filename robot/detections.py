"""Where the robot agent's detections come from: one path, the newest frame of the subscription.

`offer()` is the bus callback: a frame of another cell, stamped in the future (beyond
`[pick] max_clock_skew_s`: it would never go stale) or with more than `[limits] max_detections` is
refused and counted; the rest go into a latest-wins slot (by `stamp_ns`). `wait_pick()` returns the
first pick a frame allows for a delivery, waiting for newer frames while the answer may still
change, up to `[pick] detection_timeout_s`. Only while no frame has arrived at all does it ask the
vision agent's `vision/latest` queryable (once a second): the fallback for a subscriber that has
just started.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable, Sequence

from robot.checks import Pick, Refusal, check_pick, timed_out
from robot.clock import Clock
from robot.motion import JobStopped
from schemas import keys
from schemas.bus import Bus
from schemas.config import CellConfig
from schemas.vision import DetectionFrame

log = logging.getLogger(__name__)

QUERY_PERIOD_S = 1.0
QUERY_TIMEOUT_S = 0.2


class DetectionSource:
    def __init__(self, cfg: CellConfig, bus: Bus, counters: collections.Counter[str], clock: Clock,
                 stop: threading.Event) -> None:
        self.cfg, self.bus, self.counters, self.clock, self._stop = cfg, bus, counters, clock, stop
        self._frame: DetectionFrame | None = None
        self._cond = threading.Condition()
        self._warned: set[str] = set()

    def problem(self, frame: DetectionFrame) -> str | None:
        """Why a frame is refused before it is even considered, or None."""
        cell = self.cfg.cell.id
        if frame.cell_id != cell:
            return f"frame for cell {frame.cell_id!r} (this is cell {cell!r})"
        n, limit = len(frame.detections), self.cfg.limits.max_detections
        if n > limit:
            return f"{n} detections > limits.max_detections {limit}"
        ahead_s = (frame.stamp_ns - self.clock.wall_ns()) / 1e9
        if ahead_s > self.cfg.pick.max_clock_skew_s:
            return f"stamped {ahead_s:.2f} s in the future > pick.max_clock_skew_s {self.cfg.pick.max_clock_skew_s}"
        return None

    def _refuse(self, where: str, why: str) -> None:
        self.counters["rejected_frames"] += 1
        level = logging.WARNING if where not in self._warned else logging.DEBUG
        self._warned.add(where)
        log.log(level, "rejected DetectionFrame (%s): %s (rejected so far: %d)", where, why,
                self.counters["rejected_frames"])

    def offer(self, frame: DetectionFrame) -> None:
        """The bus callback."""
        why = self.problem(frame)
        if why is not None:
            self._refuse("vision/detections", why)
            return
        with self._cond:  # latest wins
            if self._frame is None or frame.stamp_ns >= self._frame.stamp_ns:
                self._frame = frame
            self._cond.notify_all()

    def latest(self) -> DetectionFrame | None:
        return self._frame

    def _query(self) -> DetectionFrame | None:
        key = keys.latest_key(self.cfg.cell.id)
        try:
            frames = self.bus.query(key, DetectionFrame, timeout_s=QUERY_TIMEOUT_S,
                                    max_bytes=self.cfg.limits.detection_frame_bytes)
        except Exception as e:  # the bus may be reconnecting; the subscription still works
            log.debug("query %s: %s", key, e)
            return None
        good = []
        for f in frames:
            why = self.problem(f)
            if why is None:
                good.append(f)
            else:
                self._refuse("vision/latest", why)
        return max(good, key=lambda f: f.stamp_ns, default=None)

    def wait_pick(self, label: str | None, min_stamp_ns: int, tcp_pose: Callable[[], Sequence[float]],
                  on_found: Callable[[], None] = lambda: None) -> Pick | Refusal:
        """The first pick a frame newer than `min_stamp_ns` allows, or the last refusal once waiting
        cannot help (a final one, or `detection_timeout_s` over)."""
        pick = self.cfg.pick
        deadline = self.clock.monotonic_s() + pick.detection_timeout_s
        next_query = self.clock.monotonic_s()
        seen: DetectionFrame | None = None
        while True:
            if self._stop.is_set():
                raise JobStopped()
            frame = self._frame
            if frame is None and self.clock.monotonic_s() >= next_query:
                next_query = self.clock.monotonic_s() + QUERY_PERIOD_S
                frame = self._query()
            if frame is not None and frame is not seen:
                seen = frame
                got = check_pick(frame, label, min_stamp_ns, self.clock.wall_ns(), tcp_pose(), self.cfg)
                if isinstance(got, Pick):
                    on_found()
                    return got
                if got.final:
                    return got
                last = got
            elif frame is None:
                last = check_pick(None, label, min_stamp_ns, self.clock.wall_ns(), (0, 0, 0, 0, 0, 0), self.cfg)
            left = deadline - self.clock.monotonic_s()
            if left <= 0:
                return timed_out(last, self.cfg)
            with self._cond:
                if self._frame is seen:
                    self._cond.wait(min(left, 0.2))
