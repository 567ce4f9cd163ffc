"""Shared fixtures: free ports, a zenoh router child process, waiting on conditions."""

from __future__ import annotations

import contextlib
import faulthandler
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from schemas.procs import free_port, port_open, stop_process  # noqa: F401 - re-exported for the tests

REPO = Path(__file__).resolve().parents[1]
EXAMPLE_CONFIG = REPO / "config" / "cell.example.toml"
# The example with a fast mock (motion 4x, short mill timings): every end-to-end test but one real-time run.
FAST_CONFIG = REPO / "tests" / "cell.fast.toml"


def pickcell_cmd() -> list[str]:
    """Run the CLI from this interpreter (the venv the tests run in)."""
    return [sys.executable, "-m", "agent.cell.cli"]


# A deadline is where a test calls the wait broken, never a pause: passing tests end as soon as the
# condition holds. The suite runs 4 workers on 2 cores beside Chromium, torch and real-time mocks, so
# each deadline gets this margin over what the wait takes on a quiet machine.
DEADLINE_SCALE = 3.0


# pytest-timeout's signal handler is Python: it cannot run while a test's main thread is inside a
# C++ call that holds the GIL (ur_rtde's blocking calls do; movePath waits with no timeout for the
# program to run). faulthandler's watchdog is a native thread: past this it writes every thread's
# stack and ends the worker, so one hang costs minutes, not the CI run (xdist reports the test as
# crashed and goes on with a new worker). pytest has fd 2 captured by then, so the stacks go to a
# file per worker, which the summary at the end prints.
HARD_TIMEOUT_S = float(os.environ.get("PICKCELL_TEST_HARD_TIMEOUT_S", "420"))
HANG_DIR = Path(os.environ.get("PICKCELL_TEST_HANG_DIR", Path(tempfile.gettempdir()) / "pickcell-test-hangs"))
_hang_log = None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    global _hang_log
    if _hang_log is None:
        HANG_DIR.mkdir(exist_ok=True)
        _hang_log = (HANG_DIR / f"{os.getpid()}.log").open("w")
    # the file is empty here: new, or emptied after the last test
    _hang_log.write(f"{item.nodeid} ran past {HARD_TIMEOUT_S:.0f} s (the worker was ended):\n")
    _hang_log.flush()
    faulthandler.dump_traceback_later(HARD_TIMEOUT_S, exit=True, file=_hang_log)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()
        _hang_log.seek(0)
        _hang_log.truncate()


def pytest_unconfigure(config):
    if _hang_log is not None:
        _hang_log.close()
        with contextlib.suppress(OSError):
            path = Path(_hang_log.name)
            if path.stat().st_size == 0:
                path.unlink()


def pytest_sessionstart(session):
    session.config._pickcell_start_s = time.time()


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    start_s = getattr(config, "_pickcell_start_s", None)
    if start_s is None or hasattr(config, "workerinput"):
        return
    for log in sorted(HANG_DIR.glob("*.log")) if HANG_DIR.is_dir() else []:
        with contextlib.suppress(OSError):
            if log.stat().st_mtime >= start_s and log.stat().st_size > 0:
                terminalreporter.write_sep("=", "a test the hard timeout ended")
                terminalreporter.write_line(log.read_text(errors="replace"))


def wait_for(cond: Callable[[], object], timeout_s: float = 10.0, interval_s: float = 0.01, what: str = "condition"):
    """Poll `cond` until it returns a truthy value; fail the test after `timeout_s` × DEADLINE_SCALE."""
    timeout_s *= DEADLINE_SCALE
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


@contextlib.contextmanager
def running_router() -> Iterator[str]:
    """A `pickcell router` child process on a free loopback port; yields its endpoint, stops it."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen([*pickcell_cmd(), "router", "--listen", endpoint], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ})
    try:
        wait_for(lambda: port_open("127.0.0.1", port) or proc.poll() is not None, 15, what="router port")
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else "router exited"
        yield endpoint
    finally:
        stop_process(proc)


@pytest.fixture
def router_endpoint() -> Iterator[str]:
    """A `pickcell router` per test (`running_router`)."""
    with running_router() as endpoint:
        yield endpoint


# ----------------------------------------------------------------------------- mock UR controller


MOCK_UR_HOST = os.environ.get("PICKCELL_MOCK_UR_HOST", "127.0.0.1")


@pytest.fixture
def mock_ur_factory():
    """Start `pickcell mock-ur` children: `mock_ur_factory("127.0.0.2", faults=..., config_path=...)`.

    Each address serves the fixed UR ports (29999, 30001-30004) and the control port, so tests
    that may run at the same time must use distinct 127.0.0.x. Every mock is stopped at teardown
    (disconnect RTDEControlInterface clients before that: the fixture order does it for you when
    the client fixture depends on the mock fixture).
    """
    from robot.mock_ur.launcher import MockUR

    started: list[MockUR] = []

    def make(host: str = MOCK_UR_HOST, **kwargs) -> MockUR:
        mock = MockUR(host, **kwargs).start()
        started.append(mock)
        return mock

    try:
        yield make
    finally:
        for mock in reversed(started):
            mock.stop()


@pytest.fixture
def mock_ur(mock_ur_factory):
    """A fresh mock UR controller on 127.0.0.1 (override with PICKCELL_MOCK_UR_HOST); yields a
    `robot.mock_ur.launcher.MockUR` (`.host`, `.control` = MockControl)."""
    return mock_ur_factory()
