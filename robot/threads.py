"""Supervised long-lived threads: an unexpected exception is logged, counted, and the body restarted.

A thread body returns when its stop event is set. If it raises instead, the supervisor logs the
traceback (this is a bug, not a user error), counts it, reports the thread as down through
`on_change(name, running)`, waits a back-off (doubling from `backoff_initial_s` up to
`backoff_max_s`) and runs the body again. The owner shows `down()` to the world (RobotState's
`threads_down`, the liveliness token), so a dead intake is never silent.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)


class Supervised:
    """One named body run in a daemon thread and restarted after an unexpected exception."""

    def __init__(self, name: str, body: Callable[[], None], stop: threading.Event, *,
                 on_change: Callable[[str, bool], None] | None = None, quiet: tuple[type[BaseException], ...] = (),
                 backoff_initial_s: float = 0.1, backoff_max_s: float = 5.0) -> None:
        self.name, self._body, self._stop = name, body, stop
        self._on_change = on_change or (lambda _name, _running: None)
        self._quiet = quiet  # exceptions that end the body on purpose (e.g. the agent stopping)
        self._backoff_initial_s, self._backoff_max_s = backoff_initial_s, backoff_max_s
        self.crashes = 0
        self.running = False
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self.thread.start()

    def join(self, timeout_s: float) -> None:
        self.thread.join(timeout=timeout_s)

    def _set_running(self, running: bool) -> None:
        self.running = running
        try:
            self._on_change(self.name, running)
        except Exception:
            log.exception("%s: reporting the thread %s failed", self.name, "up" if running else "down")

    def _run(self) -> None:
        backoff_s = self._backoff_initial_s
        try:
            while not self._stop.is_set():
                self._set_running(True)
                try:
                    self._body()
                    return  # the body ends only when the stop event is set
                except self._quiet:
                    return
                except Exception:
                    self.crashes += 1
                    log.exception("thread %s failed (crash %d); restarting it in %.1f s", self.name, self.crashes,
                                  backoff_s)
                self._set_running(False)
                if self._stop.wait(backoff_s):
                    return
                backoff_s = min(2.0 * backoff_s, self._backoff_max_s)
        finally:
            self.running = False


def down(threads: list[Supervised]) -> tuple[str, ...]:
    """Names of the supervised threads that are not running (crashed and waiting to restart)."""
    return tuple(t.name for t in threads if not t.running and not t._stop.is_set())
