"""The robot agent's operator actions (pause, resume, retry, ack, unlock) and history queries, with
SimArm + InMemoryBus: the real RobotAgent and journal, the requests as the view sends them."""

from __future__ import annotations

import sqlite3
import threading

from robot.journal import Journal
from schemas import keys
from schemas.base import now_ns
from schemas.cell import JobState
from schemas.operator import (
    ACK,
    PAUSE,
    RESUME,
    RETRY,
    UNLOCK_PROTECTIVE_STOP,
    JobHistory,
    JobsRequest,
    OperatorReply,
    OperatorRequest,
    PictureRequest,
)
from schemas.robot import RobotState
from tests.conftest import wait_for
from tests.robot.test_agent import CELL, Rig


def ask(rig: Rig, action: str, target: str | None = None, identity: str = "anna", cell: str = CELL) -> OperatorReply:
    req = OperatorRequest(cell_id=cell, stamp_ns=now_ns(), identity=identity, target=target)
    (reply,) = rig.bus.query(keys.operator_key(CELL, action), OperatorReply, payload=req)
    return reply


def robot_states(rig: Rig) -> list[RobotState]:
    key = keys.robot_state_key(CELL)
    return [RobotState.model_validate_json(b) for k, b in rig.bus.published if k == key]


def moves(rig: Rig) -> int:
    return sum(1 for c in rig.arm.commands if c.op.startswith("move"))


def test_pause_keeps_new_deliveries_queued_until_resume(tmp_path):
    with Rig(tmp_path) as rig:
        reply = ask(rig, PAUSE)
        assert reply.ok and reply.paused is True and reply.action == PAUSE
        wait_for(lambda: robot_states(rig) and robot_states(rig)[-1].paused, 3, what="RobotState paused")
        rig.see()
        rig.deliver("d1")
        wait_for(lambda: rig.states("d1") == ["queued"], 3, what="d1 acknowledged queued")
        before = moves(rig)
        # The worker has looked at its queue and stays idle while paused (the job is still waiting).
        wait_for(lambda: rig.agent.idle.is_set() and rig.agent._jobs.qsize() == 1, 3, what="worker idle, job waiting")
        rig.see()
        assert rig.journal.get("d1").state == JobState.QUEUED and moves(rig) == before
        assert ask(rig, PAUSE).detail == "already paused"

        reply = ask(rig, RESUME)
        assert reply.ok and reply.paused is False
        rig.see()
        assert rig.wait_terminal("d1")["state"] == "loaded"
        assert robot_states(rig)[-1].paused is False
        log = rig.journal.operator_log()
        assert [(e["identity"], e["action"], e["ok"]) for e in log] == [
            ("anna", PAUSE, 1), ("anna", PAUSE, 1), ("anna", RESUME, 1)]
        assert all(e["stamp_ns"] > 0 for e in log)


def test_a_pause_outlives_a_restart(tmp_path):
    with Rig(tmp_path) as rig:
        assert ask(rig, PAUSE).ok
        path = rig.journal.path
    with Rig(tmp_path, journal_path=path) as rig2:
        assert rig2.agent.pause.paused
        rig2.see()
        rig2.deliver("d2")
        wait_for(lambda: rig2.states("d2") == ["queued"], 3, what="queued")
        wait_for(lambda: rig2.agent.idle.is_set(), 3, what="idle")
        assert rig2.journal.get("d2").state == JobState.QUEUED
        assert ask(rig2, RESUME).ok
        rig2.see()
        assert rig2.wait_terminal("d2")["state"] == "loaded"


def test_retry_is_a_new_attempt_journaled_with_its_number(tmp_path):
    with Rig(tmp_path) as rig:
        part = rig.world.part_xyz_m
        rig.world.part_xyz_m = None  # nothing to grasp: the gripper does not confirm the part
        rig.deliver("d1")
        rig.see()
        first = rig.wait_terminal("d1")
        assert first["state"] == "failed" and first["attempt"] == 1, first
        # the failed job's recovery (the arm halted and retreated) ends before a retry may start:
        # until then the operator is told the job is running
        assert rig.agent.wait_idle(5)

        rig.world.part_xyz_m = part
        rig.see()
        reply = ask(rig, RETRY, "d1")
        assert reply.ok and "attempt 2" in reply.detail, reply
        rig.see()
        wait_for(lambda: rig.last("d1")["state"] == "loaded", 5, what="the retry loaded")
        last = rig.last("d1")
        assert last["attempt"] == 2
        assert rig.states("d1") == ["queued", "picking", "failed", "queued", "picking", "loading", "loaded"], \
            rig.states("d1")
        rec = rig.journal.get("d1")
        assert rec.attempt == 2 and rec.state == JobState.LOADED and rec.reason is None
        (past,) = rig.journal.past_attempts("d1")
        assert past["attempt"] == 1 and past["state"] == "failed" and "gripper" in past["reason"]
        assert past["retried_by"] == "anna"

        # a loaded part is never picked twice; unknown deliveries and a missing target are refused
        for target, needle in (("d1", "only a failed or rejected job"), ("nope", "unknown delivery"),
                               (None, "needs the delivery id")):
            reply = ask(rig, RETRY, target)
            assert not reply.ok and needle in reply.detail, reply
        assert rig.journal.get("d1").attempt == 2


def test_retry_is_refused_while_another_job_runs(tmp_path):
    with Rig(tmp_path) as rig:
        rig.world.part_xyz_m, part = None, rig.world.part_xyz_m
        rig.deliver("d1")
        rig.see()
        assert rig.wait_terminal("d1")["state"] == "failed"
        rig.world.part_xyz_m = part
        rig.arm.move_polls = 10_000  # the next job's first move does not end by itself
        rig.deliver("d2")
        rig.see()
        wait_for(lambda: rig.agent.current_job_id == "job-d2" and rig.states("d2")[-1] == "picking", 5,
                 what="d2 moving")
        reply = ask(rig, RETRY, "d1")
        assert not reply.ok and "job-d2 is running" in reply.detail
        assert rig.journal.get("d1").state == JobState.FAILED and rig.journal.get("d1").attempt == 1


def test_unlock_protective_stop_goes_to_the_controller_and_is_logged(tmp_path):
    with Rig(tmp_path) as rig:
        assert ask(rig, UNLOCK_PROTECTIVE_STOP).detail == "no protective stop to unlock"
        rig.arm.protective_stopped = True
        reply = ask(rig, UNLOCK_PROTECTIVE_STOP, identity="ben")
        assert reply.ok and "unlocked" in reply.detail
        assert not rig.arm.protective_stopped
        assert any(c.op == "unlock_protective_stop" for c in rig.arm.commands)
        entry = rig.journal.operator_log()[-1]
        assert (entry["identity"], entry["action"], entry["ok"]) == ("ben", UNLOCK_PROTECTIVE_STOP, 1)


def test_ack_and_malformed_or_foreign_requests(tmp_path):
    with Rig(tmp_path) as rig:
        assert ask(rig, ACK, "protective-stop-3").detail == "alarm protective-stop-3 acknowledged"
        assert not ask(rig, ACK).ok
        reply = ask(rig, PAUSE, cell="cell-9")
        assert not reply.ok and "cell-9" in reply.detail and not rig.agent.pause.paused
        bad = rig.bus.query_bytes(keys.operator_key(CELL, PAUSE))  # no payload: refused, with a reply
        assert bad == []  # a model reply, not bytes
        (reply,) = rig.bus.query(keys.operator_key(CELL, PAUSE), OperatorReply)
        assert not reply.ok and "malformed OperatorRequest" in reply.detail and not rig.agent.pause.paused


def test_history_and_pictures_answer_from_the_journal(tmp_path):
    with Rig(tmp_path) as rig:
        rig.agent.pictures.offer(b"\xff\xd8fake-jpeg\xff\xd9")
        for d in ("d1", "d2"):
            rig.deliver(d)
            rig.see()
            rig.wait_terminal(d)
        req = JobsRequest(cell_id=CELL, stamp_ns=now_ns(), limit=10)
        (hist,) = rig.bus.query(keys.recent_jobs_key(CELL), JobHistory, payload=req)
        assert [j.delivery_id for j in hist.jobs] == ["d2", "d1"]  # newest first
        # d1 loaded; d2 found the part gone (SimArm's part is in the vise): it failed in the grip, after moving
        assert [j.state for j in hist.jobs] == [JobState.FAILED, JobState.LOADED], hist.jobs
        assert all(j.picture and j.attempt == 1 and j.cycle_s > 0 and j.label == "red-puck" for j in hist.jobs)
        pic = PictureRequest(cell_id=CELL, stamp_ns=now_ns(), job_id="job-d1")
        assert rig.bus.query_bytes(keys.job_picture_key(CELL), payload=pic) == [b"\xff\xd8fake-jpeg\xff\xd9"]
        none = PictureRequest(cell_id=CELL, stamp_ns=now_ns(), job_id="job-nope")
        assert rig.bus.query_bytes(keys.job_picture_key(CELL), payload=none) == []


def test_an_old_journal_gains_the_attempt_column(tmp_path):
    path = tmp_path / "old.sqlite3"
    db = sqlite3.connect(path)
    db.executescript("""CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, delivery_id TEXT NOT NULL UNIQUE,
        job_id TEXT NOT NULL, label TEXT, state TEXT NOT NULL, step TEXT, reason TEXT, grasp_pose TEXT,
        delivery_ns INTEGER NOT NULL, created_ns INTEGER NOT NULL, updated_ns INTEGER NOT NULL, started_ns INTEGER,
        finished_ns INTEGER, attempts INTEGER NOT NULL DEFAULT 0);
        INSERT INTO jobs (delivery_id, job_id, state, reason, delivery_ns, created_ns, updated_ns)
        VALUES ('old', 'job-old', 'failed', 'x', 1, 1, 1);""")
    db.commit()
    db.close()
    with Journal(path) as j:
        assert j.get("old").attempt == 1
        assert j.retry("old", "anna").attempt == 2
        assert j.past_attempts("old")[0]["reason"] == "x"


def test_a_pause_that_lands_while_the_worker_waits_for_a_job_holds_that_job(tmp_path):
    """The worker waits on its queue for up to a tick; a pause answered "done" in that tick, with a
    delivery arriving in it too, must still hold the delivery queued (seen in a browser test: the
    pause at .753 s, the delivery queued at .810 s and picked). The queue's answer here sets the
    pause as it hands the job over: the job stays queued, the arm does not move, and it is loaded
    after the resume."""
    with Rig(tmp_path) as rig:
        agent, jobs = rig.agent, rig.agent._jobs
        plain_get = jobs.get
        waiting = threading.Event()

        def get_as_the_pause_lands(block=True, timeout=None):
            waiting.set()
            item = plain_get(block, timeout)
            agent.pause.set(True, "anna")
            return item

        jobs.get = get_as_the_pause_lands  # get_nowait goes through it too
        wait_for(waiting.is_set, 3, what="the worker waiting on its queue through it")
        rig.see()
        before = moves(rig)
        rig.deliver("d1")
        wait_for(lambda: agent.pause.paused and agent.idle.is_set(), 3, what="paused at the handover, the worker idle")
        jobs.get = plain_get
        rig.see()
        assert rig.journal.get("d1").state == JobState.QUEUED and moves(rig) == before
        assert not agent.wait_idle(0.2)  # a held job is not idle

        reply = ask(rig, RESUME)
        assert reply.ok and reply.paused is False
        rig.see()
        assert rig.wait_terminal("d1")["state"] == "loaded"
