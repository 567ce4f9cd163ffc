"""Delivery -> first motion command, by part: where a job's reaction time goes.

Marks, on the agent's monotonic clock: `arrival` (the DeliveryEvent's first copy reached the
callback), `taken` (the worker took the job), `detection` (a detection that allows the pick was at
hand), `checks` (every check passed: the arm's readiness and the controller's verdict on the
poses), `journal` (the picking state committed), `command` (the first motion command returned).
The parts are the differences; `total` is command - arrival. Bounded: the newest `KEEP` jobs.
"""

from __future__ import annotations

import threading

from robot.clock import Clock

KEEP = 1000
STAGES = ("arrival", "taken", "detection", "checks", "journal", "command")
PARTS = {"queue": ("arrival", "taken"), "detection": ("taken", "detection"), "checks": ("detection", "checks"),
         "journal": ("checks", "journal"), "command": ("journal", "command"), "total": ("arrival", "command")}


class LatencyRecorder:
    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self._marks: dict[str, dict[str, float]] = {}
        self._lock = threading.Lock()

    def mark(self, delivery_id: str, stage: str, *, first_only: bool = True) -> None:
        t = self.clock.monotonic_s()
        with self._lock:
            if delivery_id not in self._marks and len(self._marks) >= KEEP:
                for d in list(self._marks)[: KEEP // 2]:
                    del self._marks[d]
            m = self._marks.setdefault(delivery_id, {})
            if not (first_only and stage in m):
                m[stage] = t

    def breakdown_ms(self, delivery_id: str) -> dict[str, float] | None:
        """The parts in ms once the first command was sent, else None."""
        with self._lock:
            m = dict(self._marks.get(delivery_id, {}))
        if "command" not in m:
            return None
        m.setdefault("arrival", m.get("taken", m["command"]))
        out = {}
        for part, (a, b) in PARTS.items():
            if a in m and b in m:
                out[part] = round(1e3 * (m[b] - m[a]), 3)
        return out
