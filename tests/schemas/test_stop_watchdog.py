"""StopWatchdog: a stop that hangs ends with every child killed and exit 1; a stop that ends in
time changes nothing."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from tests.conftest import REPO, wait_for

HUNG = textwrap.dedent("""
    import subprocess, sys, threading
    from schemas.procs import StopWatchdog
    child = subprocess.Popen(["sleep", "120"])
    print(child.pid, flush=True)
    with StopWatchdog(child.kill, {after_s}, "stopping the test cell"):
        if {hang}:
            threading.Event().wait()  # a close that never returns
    child.kill(); child.wait()
    print("ended", flush=True)
""")


def _run(after_s: float, hang: bool) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", HUNG.format(after_s=after_s, hang=hang)], cwd=REPO,
                          capture_output=True, text=True, timeout=60)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_hung_stop_kills_the_children_and_exits_1():
    r = _run(0.5, hang=True)
    pid = int(r.stdout.split()[0])
    assert r.returncode == 1, r.stderr
    assert "ended" not in r.stdout
    assert "stopping the test cell hung; every child process was killed" in r.stderr
    wait_for(lambda: not _alive(pid), 5, what="the killed child gone")  # SIGKILL lands asynchronously


def test_a_stop_in_time_is_left_alone():
    r = _run(30.0, hang=False)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[1] == "ended"
    assert "hung" not in r.stderr
