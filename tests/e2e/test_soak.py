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

from agent.cell.soak import FAULT_KINDS
from tests.conftest import REPO, pickcell_cmd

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


def test_soak_20_deliveries_holds(tmp_path):
    workdir = tmp_path / "soak"
    code, stdout, stderr, seen = run_watching(
        [*pickcell_cmd(), "soak", "--deliveries", "20", "--seed", "7", "--json", "--base-host", "127.0.60.1",
         "--workdir", str(workdir)], 420)
    lines = stdout.strip().splitlines()
    assert lines, stderr[-3000:]
    out = json.loads(lines[-1])
    story = "\n".join(lines[:-1]) + "\n--- stderr tail:\n" + stderr[-3000:]

    assert {"deliveries", "loaded", "failed", "rejected", "lost", "doubled", "grasped_twice", "jobs", "agents",
            "wall_s", "operator_clears"} <= out.keys()
    assert out["deliveries"] == 20 and len(out["jobs"]) == 20
    assert out["loaded"] + out["failed"] + out["rejected"] == 20
    assert out["lost"] == 0 and out["doubled"] == 0 and out["grasped_twice"] == 0, story
    for j in out["jobs"]:
        assert j.keys() >= JOB_FIELDS
        assert j["status"] in ("loaded", "failed", "rejected")
        assert j["fault"] is None or j["fault"] in FAULT_KINDS
        if j["status"] != "loaded":
            assert j["reason"], j
    # every kind struck once (or was skipped because its job ended before the fault's moment)
    hit = {j["fault"] for j in out["jobs"] if j["fault"]}
    skipped = {s.split(": ", 1)[1].split()[0] for s in out["skipped_faults"]}
    assert hit | skipped == set(FAULT_KINDS), (hit, skipped)
    assert {"router", "vision cell-1", "robot cell-1", "driver cell-1"} <= out["agents"].keys()
    for g in out["agents"].values():
        assert g.keys() >= AGENT_FIELDS

    # The journal, read here: one row per delivery, each in the terminal state the AMR side saw.
    with sqlite3.connect(workdir / "cell-1" / "jobs.sqlite3") as db:
        rows = dict(db.execute("SELECT delivery_id, state FROM jobs").fetchall())
    assert rows == {j["delivery_id"]: j["status"] for j in out["jobs"]}

    assert len(seen) >= 5, seen  # router, mock, vision, robot, driver (and their restarts)
    assert not survivors(seen), survivors(seen)
    assert code == 0 and out["holds"], "the run does not hold:\n" + "\n".join(out["violations"]) + "\n" + story
