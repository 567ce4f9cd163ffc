"""The small plumbing every launcher, agent, benchmark, simulation and test shares: child
processes and the command that runs `pickcell`, loopback ports, `wait_until` (the one polling
wait) and `Backoff` (the one exponential back-off: driver restarts, camera reopening)."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Callable

from schemas.errors import PickcellError


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on `host` right now (the OS picks it)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def port_open(host: str, port: int, timeout_s: float = 0.2) -> bool:
    """True when something accepts TCP connections on host:port."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def stop_process(proc: subprocess.Popen, timeout_s: float = 5.0) -> int | None:
    """SIGTERM, then SIGKILL after `timeout_s`; returns the exit code. Safe to call twice."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
    return proc.returncode


CLI_MODULE = "agent.cell.cli"


def cli_command(python: str = sys.executable) -> list[str]:
    """The command line that runs `pickcell` in this interpreter (children use the same install)."""
    return [python, "-m", CLI_MODULE]


def wait_until(cond: Callable[[], object], timeout_s: float, what: str, *, interval_s: float = 0.01,
               alive: subprocess.Popen | None = None) -> object:
    """Poll `cond` until it returns something truthy (returned); `PickcellError` naming `what` after
    `timeout_s`, or at once when the process `alive` has exited."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if alive is not None and alive.poll() is not None:
            raise PickcellError(f"{what}: the process exited with code {alive.returncode}")
        if time.monotonic() > deadline:
            raise PickcellError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(interval_s)


class Backoff:
    """Exponential back-off: `next_s()` doubles from `initial_s` up to `max_s`; `reset()`."""

    def __init__(self, initial_s: float, max_s: float) -> None:
        self.initial_s, self.max_s = initial_s, max_s
        self._s = initial_s

    def next_s(self) -> float:
        s, self._s = self._s, min(2.0 * self._s, self.max_s)
        return s

    def reset(self) -> None:
        self._s = self.initial_s


class StopWatchdog:
    """A last resort for a stop that hangs (an in-process Zenoh close that never returns, say): if
    the `with` block has not ended `after_s` seconds after it began, `kill()` is called from a
    timer thread (it must only signal processes), the reason is logged, and this process exits 1.
    Without it, a hung stop leaves a simulation's routers, agents and mocks running as orphans."""

    def __init__(self, kill: Callable[[], None], after_s: float, what: str) -> None:
        import threading

        self._kill, self._what = kill, what
        self._timer = threading.Timer(after_s, self._fire)
        self._timer.daemon = True
        self.after_s = after_s

    def _fire(self) -> None:
        import logging
        import os

        logging.getLogger(__name__).error("%s did not end within %.0f s: killing every child process",
                                          self._what, self.after_s)
        try:
            self._kill()
        finally:
            print(f"pickcell: {self._what} hung; every child process was killed", file=sys.stderr, flush=True)
            os._exit(1)

    def __enter__(self) -> StopWatchdog:
        self._timer.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._timer.cancel()
