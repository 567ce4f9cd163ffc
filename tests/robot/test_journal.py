"""The durable job journal: idempotent creation, updates, order, survival across reopen."""

from __future__ import annotations

import pytest

from robot.journal import Journal, job_id_for
from schemas.cell import JobState


def test_create_is_idempotent_and_survives_reopen(tmp_path):
    path = tmp_path / "j.sqlite3"
    with Journal(path) as j:
        rec, created = j.create("d-1", "red-puck", 123)
        assert created and rec.state == JobState.QUEUED and rec.job_id == job_id_for("d-1") == "job-d-1"
        again, created2 = j.create("d-1", "other", 999)
        assert not created2 and again.label == "red-puck" and again.delivery_ns == 123
        j.create("d-2", None, 124)
        j.update("d-1", state=JobState.PICKING, step="approach", grasp_pose=[0.4, 0, 0, 3.14, 0, 0], started=True)
        j.update("d-1", step="descend")
    with Journal(path) as j:
        rows = j.all()
        assert [r.delivery_id for r in rows] == ["d-1", "d-2"]
        r1 = j.get("d-1")
        assert r1.state == JobState.PICKING and r1.step == "descend" and r1.grasp_pose[0] == pytest.approx(0.4)
        assert r1.attempts == 1 and r1.started_ns is not None and r1.finished_ns is None
        assert [r.delivery_id for r in j.unfinished()] == ["d-1", "d-2"]
        done = j.update("d-1", state=JobState.LOADED)
        assert done.finished_ns is not None and done.cycle_s is not None and done.cycle_s >= 0
        assert [r.delivery_id for r in j.unfinished()] == ["d-2"]
        j.update("d-2", state=JobState.REJECTED, reason="outside pick zone")
        assert j.get("d-2").reason == "outside pick zone"
        assert j.unfinished() == []


def test_update_unknown_delivery_raises(tmp_path):
    with Journal(tmp_path / "j.sqlite3") as j, pytest.raises(KeyError):
        j.update("nope", state=JobState.FAILED)


def test_wal_mode(tmp_path):
    with Journal(tmp_path / "j.sqlite3") as j:
        assert j._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
