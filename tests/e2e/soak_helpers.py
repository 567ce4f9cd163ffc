"""Shared by the soak tests: the summary's fields, and a run of `pickcell soak` that notes every
process under it (and can Ctrl-C it)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from pathlib import Path

from tests.conftest import REPO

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
        if proc.poll() is None:  # the test failed while the soak ran: stop it and everything under it
            seen.update(descendants(proc.pid))
            proc.kill()
            proc.communicate()
            for line in survivors(seen):  # killed, the soak could not stop its children itself
                with contextlib.suppress(OSError):
                    os.kill(int(line.split(":", 1)[0]), signal.SIGKILL)
    return proc.returncode, stdout, stderr, seen
