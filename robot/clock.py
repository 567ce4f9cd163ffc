"""The clocks the robot agent reads, injectable: monotonic seconds for deadlines and durations,
epoch nanoseconds (`stamp_ns`) for the age of a detection."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Clock:
    monotonic_s: Callable[[], float] = time.monotonic
    wall_ns: Callable[[], int] = time.time_ns
