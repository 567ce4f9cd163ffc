"""The suite's hard timeout (tests/conftest.py): a test stuck in a native call that holds the GIL,
where pytest-timeout's Python handler never runs, is ended, named and its stack printed, and the
run goes on. Run as a nested pytest on a test that deadlocks in C with the GIL held."""

from __future__ import annotations

import os
import subprocess
import sys
import time

from tests.conftest import REPO

HANG = '''
import ctypes


def test_holds_the_gil_for_ever():
    lib = ctypes.PyDLL(None)  # PyDLL: the GIL stays held through the call
    mutex = ctypes.create_string_buffer(64)  # zeroed: an unlocked default mutex (glibc)
    lib.pthread_mutex_lock(mutex)
    lib.pthread_mutex_lock(mutex)  # never returns; a signal does not end it


def test_after_it():
    pass
'''


def test_a_test_holding_the_gil_is_ended_named_and_the_run_goes_on(tmp_path):
    (tmp_path / "test_hang.py").write_text(HANG)
    env = {**os.environ, "PICKCELL_TEST_HARD_TIMEOUT_S": "3", "PICKCELL_TEST_HANG_DIR": str(tmp_path / "hangs")}
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "pytest", "-p", "tests.conftest", "-o", "addopts=", "-n", "1",
                          "-o", "timeout=1", "-p", "no:cacheprovider", "-q", str(tmp_path / "test_hang.py")],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    took_s = time.monotonic() - t0
    out = res.stdout + res.stderr
    assert res.returncode == 1, out
    assert "1 failed, 1 passed" in out, out  # the next test ran, on a new worker
    assert "node down: Not properly terminated" in out, out
    assert "FAILED " in out and out.rstrip().count("test_hang.py::test_holds_the_gil_for_ever") >= 2, out
    assert "test_hang.py::test_holds_the_gil_for_ever ran past 3 s" in out, out
    assert 'test_hang.py", line 9 in test_holds_the_gil_for_ever' in out, out  # its stack, at the lock
    assert took_s < 60, took_s
