"""End-to-end: `pickcell soak`, the seeded chaos soak, through the CLI (router, mock UR, vision and
robot agents as child processes; every fault kind injected once in 20 deliveries).

The soak's own verdict is what CI checks (exit 0 only when the run holds); the test re-checks the
summary's invariants and reads the robot agent's journal itself. Mocks on 127.0.60.x.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest

from tests.conftest import REPO, pickcell_cmd, wait_for

pytestmark = pytest.mark.integration

JOB_FIELDS = {"delivery_id", "status", "fault", "reason"}
AGENT_FIELDS = {"rss_mb_start", "rss_mb_end", "rss_growth_mb_per_100", "fds_start", "fds_end"}


def descendants(root: int) -> dict[int, str]:
    """Every live process under `root` (children, grandchildren: the robot agent's driver), with
    its start time, so that a reused pid is not mistaken for a survivor."""
    parent: dict[int, int] = {}
    started: dict[int, str] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        parent[int(d)], started[int(d)] = int(fields[1]), fields[19]
    out: dict[int, str] = {}
    todo = [root]
    while todo:
        p = todo.pop()
        for c, pp in parent.items():
            if pp == p and c not in out:
                out[c] = started[c]
                todo.append(c)
    return out


def survivors(seen: dict[int, str]) -> list[str]:
    """The processes of `seen` still alive (same pid, same start time), with their command lines."""
    out = []
    for pid, t0 in seen.items():
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19] != t0:
                continue
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        out.append(f"{pid}: {cmd}")
    return out


def run_watching(cmd: list[str], timeout_s: float, stop_when=None) -> tuple[int, str, str, dict[int, str]]:
    """Run the soak, noting every process under it while it runs (and sending it SIGINT once
    `stop_when()` is true); returns (exit code, stdout, stderr, the processes seen)."""
    # As from a terminal: SIGINT at its default (a pytest-xdist worker ignores it, and children
    # would inherit that, so the soak's Ctrl-C handling would never be reached).
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    seen: dict[int, str] = {}
    deadline = time.monotonic() + timeout_s
    interrupted = False
    try:
        while True:
            try:
                stdout, stderr = proc.communicate(timeout=1.0)
                break
            except subprocess.TimeoutExpired:
                seen.update(descendants(proc.pid))
                if stop_when is not None and not interrupted and stop_when():
                    interrupted = True
                    seen.update(descendants(proc.pid))
                    proc.send_signal(signal.SIGINT)  # Ctrl-C
                assert time.monotonic() < deadline, f"the soak did not end within {timeout_s} s"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, stdout, stderr, seen


def test_soak_interrupted_stops_every_process(tmp_path):
    workdir = tmp_path / "soak"
    journal = workdir / "cell-1" / "jobs.sqlite3"

    def a_job_loaded() -> bool:
        if not journal.exists():
            return False
        with sqlite3.connect(journal) as db:
            return db.execute("SELECT count(*) FROM jobs WHERE state = 'loaded'").fetchone()[0] >= 1

    code, stdout, stderr, seen = run_watching(
        [*pickcell_cmd(), "soak", "--deliveries", "50", "--seed", "3", "--json", "--base-host", "127.0.60.11",
         "--workdir", str(workdir)], 240, stop_when=a_job_loaded)
    assert code == 1, stderr[-2000:]
    assert "interrupted" in stderr
    out = json.loads(stdout.strip().splitlines()[-1])
    assert not out["holds"] and "interrupted" in out["violations"]
    assert 1 <= out["deliveries"] < 50
    assert len(seen) >= 5, seen
    wait_for(lambda: not survivors(seen), 5, interval_s=0.05, what="every process of the soak gone")


def test_soak_user_errors_are_one_line(tmp_path):
    for args, words in ((["--faults", "meteor"], "unknown kind"), (["--fault-rate", "2"], "--fault-rate"),
                        (["--deliveries", "0"], "--deliveries"), (["--base-host", "10.0.0.1"], "loopback")):
        r = subprocess.run([*pickcell_cmd(), "soak", *args], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.strip().count("\n") == 0 and words in r.stderr and "Traceback" not in r.stderr, r.stderr
