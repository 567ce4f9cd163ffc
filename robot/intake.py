"""Delivery intake and acknowledgement.

`offer()` is the bus callback: it only checks the cell and enqueues (never blocks, never parses
twice). The queue is bounded (`INTAKE_QUEUE_MAX` distinct deliveries) and coalescing: a copy of a
delivery that is already waiting is dropped — the waiting copy's answer acknowledges it too — and
a delivery beyond the bound is dropped and counted (its sender re-sends until acknowledged).

`run()` is the intake thread: it journals each delivery (idempotent by `delivery_id`) and answers
it — `queued` for a new one (or `rejected` "queue full" when `[pick] max_queued` jobs are already
waiting: one commit), the job's current JobStatus for a repeated one. That answer is the
acknowledgement (see `schemas.cell.DeliveryEvent`).
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
from collections.abc import Callable

from robot.jobs import JobBoard
from schemas.cell import DeliveryEvent, JobState
from schemas.config import CellConfig

log = logging.getLogger(__name__)

INTAKE_QUEUE_MAX = 64  # distinct deliveries waiting for the intake thread; beyond it a copy is dropped


class Intake:
    def __init__(self, cfg: CellConfig, board: JobBoard, jobs: queue.Queue[str], counters: collections.Counter[str],
                 *, on_arrival: Callable[[str], None] = lambda _d: None) -> None:
        self.cfg, self.board, self.jobs, self.counters = cfg, board, jobs, counters
        self._on_arrival = on_arrival
        self._events: queue.Queue[DeliveryEvent] = queue.Queue()
        self._pending: set[str] = set()
        self._lock = threading.Lock()
        self._warned: set[str] = set()

    def empty(self) -> bool:
        return self._events.empty()

    def _count(self, counter: str, why: str) -> None:
        self.counters[counter] += 1
        level = logging.WARNING if counter not in self._warned else logging.DEBUG
        self._warned.add(counter)
        log.log(level, "delivery refused: %s (%s so far: %d)", why, counter, self.counters[counter])

    def offer(self, ev: DeliveryEvent) -> None:
        """The bus callback: enqueue, coalesced and bounded."""
        cell = self.cfg.cell.id
        if ev.cell_id != cell:
            self._count("rejected_deliveries", f"delivery {ev.delivery_id} for cell {ev.cell_id!r} (this is {cell!r})")
            return
        with self._lock:
            if ev.delivery_id in self._pending:
                self.counters["coalesced_deliveries"] += 1
                return
            if len(self._pending) >= INTAKE_QUEUE_MAX:
                self._count("rejected_deliveries", f"{INTAKE_QUEUE_MAX} deliveries wait for the intake; "
                                                   "the sender re-sends")
                return
            self._pending.add(ev.delivery_id)
        self._on_arrival(ev.delivery_id)
        self._events.put(ev)

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                ev = self._events.get(timeout=0.1)
            except queue.Empty:
                continue
            with self._lock:
                self._pending.discard(ev.delivery_id)
            self.take(ev)

    def take(self, ev: DeliveryEvent) -> None:
        journal, pick = self.board.journal, self.cfg.pick
        waiting = self.jobs.qsize()
        if waiting >= pick.max_queued and journal.get(ev.delivery_id) is None:
            rec, created = journal.create(ev.delivery_id, ev.label, ev.stamp_ns, state=JobState.REJECTED,
                                          reason=f"queue full: {waiting} deliveries already waiting "
                                                 f"(pick.max_queued {pick.max_queued})")
            if created:
                self.counters["deliveries"] += 1
                self._count("queue_full", f"{ev.delivery_id}: {rec.reason}")
                self.board.publish(rec)
                return
        else:
            rec, created = journal.create(ev.delivery_id, ev.label, ev.stamp_ns)
        if created:
            self.counters["deliveries"] += 1
            log.info("delivery %s -> %s queued", ev.delivery_id, rec.job_id)
            self.board.publish(rec)
            self.jobs.put(ev.delivery_id)
        else:
            self.counters["duplicate_deliveries"] += 1
            log.debug("delivery %s repeated: re-publishing %s %s (acknowledgement)", ev.delivery_id, rec.job_id,
                      rec.state.value)
            self.board.publish(rec)
