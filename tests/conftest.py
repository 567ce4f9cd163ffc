"""Shared fixtures: free ports, a zenoh router child process, waiting on conditions."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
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
