"""End-to-end: `pickcell soak`, the seeded chaos soak, through the CLI (router, mock UR, vision and
robot agents as child processes; every fault kind injected once in 20 deliveries).

The soak's own verdict is what CI checks (exit 0 only when the run holds); the test re-checks the
summary's invariants and reads the robot agent's journal itself. Mocks on 127.0.60.x.
"""

from __future__ import annotations

import json
import sqlite3

import pytest

from agent.cell.soak import FAULT_KINDS
from tests.conftest import pickcell_cmd
from tests.e2e.soak_helpers import AGENT_FIELDS, JOB_FIELDS, run_watching, survivors

pytestmark = pytest.mark.integration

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
