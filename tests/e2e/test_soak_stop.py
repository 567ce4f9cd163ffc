"""End-to-end: `pickcell soak`, the seeded chaos soak, through the CLI (router, mock UR, vision and
robot agents as child processes; every fault kind injected once in 20 deliveries).

The soak's own verdict is what CI checks (exit 0 only when the run holds); the test re-checks the
summary's invariants and reads the robot agent's journal itself. Mocks on 127.0.60.x.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess

import pytest

from tests.conftest import REPO, pickcell_cmd, wait_for
from tests.e2e.soak_helpers import run_watching, survivors

pytestmark = pytest.mark.integration

def test_soak_interrupted_stops_every_process(tmp_path):
    workdir = tmp_path / "soak"
    journal = workdir / "cell-1" / "jobs.sqlite3"

    def a_job_loaded() -> bool:
        if not journal.exists():
            return False
        try:
            with sqlite3.connect(journal) as db:
                return db.execute("SELECT count(*) FROM jobs WHERE state = 'loaded'").fetchone()[0] >= 1
        except sqlite3.OperationalError:  # the file is there before the agent has made its table
            return False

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
