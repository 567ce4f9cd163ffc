"""The operator view's HTTP API with FastAPI's TestClient, over the real robot agent (SimArm) on an
InMemoryBus: what the page and other tools get, the token rules, the actions' effect on the agent."""

from __future__ import annotations

import subprocess

import pytest
from fastapi.testclient import TestClient

from agent.operator.server import OperatorView
from schemas import keys
from schemas.base import now_ns
from schemas.cell import JobState, JobStatus
from schemas.robot import RobotState
from schemas.vision import DetectionFrame
from tests.conftest import REPO, pickcell_cmd, wait_for
from tests.robot.test_agent import CELL, Rig, detection

TOKEN = "t0ken-for-the-tests-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class ViewRig:
    """The robot agent (SimArm) and the operator view on one in-memory bus, the view's TestClient."""

    def __init__(self, tmp_path, *, reads_need_token: bool = False) -> None:
        self.robot = Rig(tmp_path)
        self.reads_need_token = reads_need_token

    def __enter__(self) -> ViewRig:
        self.robot.__enter__()
        self.ov = OperatorView(self.robot.cfg, self.robot.bus, token=TOKEN, reads_need_token=self.reads_need_token)
        self.ov.start()
        self.client = TestClient(self.ov.app).__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.client.__exit__(*exc)
        self.ov.stop()
        self.robot.__exit__(*exc)

    @property
    def bus(self):
        return self.robot.bus


def test_actions_need_the_token_and_change_nothing_without_it(tmp_path):
    with ViewRig(tmp_path) as v:
        r = v.client.post("/api/actions/pause")
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        r = v.client.post("/api/actions/pause", headers={"Authorization": "Bearer wrong-token-0123456789"})
        assert r.status_code == 403
        r = v.client.post("/api/actions/pause", headers={"Authorization": TOKEN})  # no scheme
        assert r.status_code == 403
        v.client.cookies.set("pickcell_token", TOKEN)
        r = v.client.post("/api/actions/pause")  # a cookie is no token for an action (it rides on forged posts)
        assert r.status_code == 401
        v.client.cookies.clear()
        assert v.client.get("/api/actions/pause", headers=AUTH).status_code == 405  # POST only
        assert not v.robot.agent.pause.paused and v.robot.journal.operator_log() == []
        assert v.client.get("/api/cell").json()["paused"] is False

        r = v.client.post("/api/actions/pause", headers=AUTH, json={"who": "anna k"})
        assert r.status_code == 200 and r.json()["ok"] and r.json()["paused"] is True, r.text
        assert v.robot.agent.pause.paused
        assert v.client.get("/api/cell").json()["paused"] is True
        assert v.robot.journal.operator_log()[-1]["identity"] == "anna-k"
        r = v.client.post("/api/actions/resume", headers=AUTH)
        assert r.status_code == 200 and not v.robot.agent.pause.paused
        assert v.robot.journal.operator_log()[-1]["identity"] == "operator"


def test_reads_need_the_token_beyond_loopback(tmp_path):
    with ViewRig(tmp_path, reads_need_token=True) as v:
        for path in ("/api/cell", "/api/jobs", "/api/events", "/preview.jpg", "/preview.mjpg"):
            assert v.client.get(path).status_code == 401, path
        assert v.client.get("/api/jobs", headers={"Authorization": "Bearer x" * 3}).status_code == 403
        assert v.client.get("/api/jobs", headers=AUTH).status_code == 200
        v.client.cookies.set("pickcell_token", TOKEN)
        assert v.client.get("/api/jobs").status_code == 200
        v.client.cookies.set("pickcell_token", "wrong")
        assert v.client.get("/api/jobs").status_code == 403
        v.client.cookies.clear()
        assert v.client.get("/").status_code == 200  # the page itself holds no data: it asks for the token


def test_api_shapes_follow_the_bus(tmp_path):
    with ViewRig(tmp_path) as v:
        c = v.client
        assert c.get("/preview.jpg").status_code == 404
        assert c.get("/api/detections").status_code == 404
        page = c.get("/")
        assert page.status_code == 200 and "text/html" in page.headers["content-type"] and "/static/app.js" in page.text
        assert c.get("/static/app.js").status_code == 200

        v.bus.publish_bytes(keys.preview_key(CELL), b"\xff\xd8jpeg\xff\xd9", encoding="image/jpeg")
        r = c.get("/preview.jpg")
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg" and r.content == b"\xff\xd8jpeg\xff\xd9"
        v.robot.see()
        det = c.get("/api/detections").json()
        assert DetectionFrame.model_validate(det).detections[0].label == "red-puck"
        wait_for(lambda: c.get("/api/robot").status_code == 200, 3, what="a RobotState")
        assert RobotState.model_validate(c.get("/api/robot").json()).connected

        v.robot.agent.pictures.offer(b"\xff\xd8the-pick\xff\xd9")
        v.robot.deliver("d1")
        v.robot.see()
        v.robot.wait_terminal("d1")
        wait_for(lambda: c.get("/api/jobs").json() and c.get("/api/jobs").json()[0]["state"] == "loaded", 3,
                 what="the job loaded in the view")
        # the label is not on JobStatus: the view asks the journal when it sees a new job
        wait_for(lambda: c.get("/api/jobs").json()[0]["label"] == "red-puck", 5, what="the label from the journal")
        (job,) = c.get("/api/jobs").json()
        assert set(job) >= {"job_id", "delivery_id", "state", "step", "reason", "cycle_s", "stamp_ns", "attempt",
                            "picture"}
        assert (job["job_id"], job["delivery_id"], job["attempt"], job["step"]) == ("job-d1", "d1", 1, "done")
        assert job["cycle_s"] > 0 and job["picture"].startswith("/api/jobs/job-d1/picture.jpg")
        pic = c.get(job["picture"])
        assert pic.status_code == 200 and pic.content == b"\xff\xd8the-pick\xff\xd9"
        assert c.get("/api/jobs/job-nope/picture.jpg").status_code == 404
        assert c.get("/api/jobs/bad%20id/picture.jpg").status_code == 422
        cell = c.get("/api/cell").json()
        assert cell["cell_id"] == CELL and cell["agents"] == {"vision": False, "robot": True}
        assert cell["calibration"]["status"] == v.robot.cfg.handeye.calibration_status
        stats = c.get("/api/stats").json()
        assert stats["loaded"] == 1 and stats["success_rate"] == 1.0 and len(stats["cycles"]) == 1


def test_retry_through_the_view(tmp_path):
    with ViewRig(tmp_path) as v:
        part, v.robot.world.part_xyz_m = v.robot.world.part_xyz_m, None
        v.robot.deliver("d1")
        v.robot.see()
        assert v.robot.wait_terminal("d1")["state"] == "failed"
        assert v.client.post("/api/actions/retry/nope", headers=AUTH).status_code == 409
        v.robot.world.part_xyz_m = part
        v.robot.see()
        r = v.client.post("/api/actions/retry/d1", headers=AUTH)
        assert r.status_code == 200 and "attempt 2" in r.json()["detail"], r.text
        v.robot.see()
        wait_for(lambda: v.client.get("/api/jobs").json()[0]["state"] == "loaded", 5, what="attempt 2 loaded")
        assert v.client.get("/api/jobs").json()[0]["attempt"] == 2


def test_protective_stop_alarm_ack_and_unlock(tmp_path):
    with ViewRig(tmp_path) as v:
        v.robot.arm.protective_stopped = True
        wait_for(lambda: any(a["kind"] == "protective-stop" and a["active"]
                             for a in v.client.get("/api/cell").json()["alarms"]), 3, what="the alarm")
        (alarm,) = [a for a in v.client.get("/api/cell").json()["alarms"] if a["kind"] == "protective-stop"]
        assert alarm["raised_ns"] > 0 and alarm["cleared_ns"] is None and alarm["severity"] == "stop"
        assert v.client.post(f"/api/actions/ack/{alarm['alarm_id']}").status_code == 401
        assert v.client.post("/api/actions/ack/no-such-alarm", headers=AUTH).status_code == 404
        r = v.client.post(f"/api/actions/ack/{alarm['alarm_id']}", headers=AUTH, json={"who": "ben"})
        assert r.status_code == 200
        acked = [a for a in v.client.get("/api/cell").json()["alarms"] if a["alarm_id"] == alarm["alarm_id"]][0]
        assert acked["acked_by"] == "ben" and acked["active"]

        r = v.client.post("/api/actions/unlock-protective-stop", headers=AUTH, json={"who": "ben"})
        assert r.status_code == 200 and r.json()["ok"], r.text
        wait_for(lambda: [a for a in v.client.get("/api/cell").json()["alarms"]
                          if a["alarm_id"] == alarm["alarm_id"]][0]["cleared_ns"], 3, what="the alarm cleared")
        log = v.robot.journal.operator_log()
        assert [(e["identity"], e["action"]) for e in log][-1] == ("ben", "unlock-protective-stop")


def test_no_robot_agent_is_a_504_not_a_hang(tmp_path):
    with ViewRig(tmp_path) as v:
        v.robot.agent.stop()  # its queryables go
        r = v.client.post("/api/actions/pause", headers=AUTH)
        assert r.status_code == 504 and "no robot agent answered" in r.json()["detail"]


def test_older_copies_of_a_status_do_not_roll_a_job_back(tmp_path):
    with ViewRig(tmp_path) as v:
        t = now_ns()
        for state, stamp in ((JobState.QUEUED, t), (JobState.LOADED, t + 2), (JobState.PICKING, t + 1)):
            v.bus.publish(keys.job_key(CELL, "job-x"), JobStatus(cell_id=CELL, stamp_ns=stamp, job_id="job-x",
                                                                 delivery_id="x", state=state), reliable=True)
        assert v.client.get("/api/jobs").json()[0]["state"] == "loaded"
        v.bus.publish(keys.job_key(CELL, "job-x"), JobStatus(cell_id="cell-9", stamp_ns=t + 3, job_id="job-x",
                                                             delivery_id="x", state=JobState.FAILED), reliable=True)
        assert v.client.get("/api/jobs").json()[0]["state"] == "loaded"


def test_history_from_before_the_view_started(tmp_path):
    robot = Rig(tmp_path)
    with robot:
        robot.deliver("early")
        robot.see(detection())
        robot.wait_terminal("early")
        ov = OperatorView(robot.cfg, robot.bus, token=TOKEN, reads_need_token=False)
        ov.start()
        try:
            with TestClient(ov.app) as c:
                wait_for(lambda: c.get("/api/jobs").json(), 5, what="the history")
                (job,) = c.get("/api/jobs").json()
                assert job["delivery_id"] == "early" and job["state"] == "loaded" and job["label"] == "red-puck"
        finally:
            ov.stop()


@pytest.mark.parametrize("args, needle", [
    (["--listen", "nonsense"], "--listen 'nonsense': give HOST:PORT"),
    (["--token-file", "/nonexistent/token"], "--token-file /nonexistent/token"),
    (["--certfile", "/tmp/x.pem"], "--certfile and --keyfile go together"),
])
def test_operator_command_user_errors(args, needle):
    r = subprocess.run([*pickcell_cmd(), "operator", *args], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().count("\n") == 0, r.stderr


def test_sim_operator_needs_one_cell():
    r = subprocess.run([*pickcell_cmd(), "sim", "--cells", "2", "--operator", "127.0.0.1:8080"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--operator shows one cell" in r.stderr and "Traceback" not in r.stderr
