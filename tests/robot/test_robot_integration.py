"""The robot agent through a real Zenoh router and the mock controller via the real ur_rtde.

The agent runs in this process (ZenohBus client of the router; its ur_rtde driver is a child
process, as in production), except in the kill test, where `pickcell robot` is the child that is
SIGKILLed. Ground truth comes from the mock's control API: its world and its event log.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import sqlite3
import subprocess
import threading

import pytest
import tomlkit

from robot.driver import UrDriverArm
from robot.journal import Journal
from robot.node import RobotAgent
from robot.planner import grasp_point_base_m
from schemas import keys
from schemas.base import now_ns
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.cell import DeliveryEvent, JobStatus
from schemas.config import load_config
from schemas.vision import Detection, DetectionFrame, PixelBox
from tests.conftest import EXAMPLE_CONFIG, REPO, free_port, pickcell_cmd, stop_process, wait_for

pytestmark = pytest.mark.integration

CELL = "cell-1"
PART_TOP_BASE = (0.40, -0.02, 0.02)  # the part's top-face centre in the base frame (table z = 0)


def write_config(tmp_path, host: str, **over) -> tuple[str, object]:
    doc = tomlkit.parse(EXAMPLE_CONFIG.read_text())
    doc["robot"]["host"] = host
    doc["robot"]["reconnect_initial_s"] = 0.1
    doc["robot"]["reconnect_max_s"] = 0.5
    doc["pick"]["detection_timeout_s"] = 1.5
    doc["pick"]["grasp_depth_m"] = 0.005
    doc["pick"]["journal_path"] = str(tmp_path / "jobs.sqlite3")
    for k, v in (("speed_scale", 3.0), ("door_move_s", 0.05), ("clamp_s", 0.05), ("cycle_s", 0.05),
                 ("gripper_close_s", 0.05)):
        doc["mock"][k] = v
    for section, values in over.items():
        for k, v in values.items():
            doc[section][k] = v
    path = tmp_path / "cell.toml"
    path.write_text(tomlkit.dumps(doc))
    return str(path), load_config(path)


def camera_detection(cfg, top_base=PART_TOP_BASE, settled=True, conf=0.95) -> Detection:
    import numpy as np

    T_cb = np.linalg.inv(np.asarray(cfg.handeye.T_base_camera, float))
    p = T_cb[:3, :3] @ np.asarray(top_base) + T_cb[:3, 3]
    return Detection(label="red-puck", position_m=tuple(float(v) for v in p), yaw_rad=0.3, confidence=conf,
                     settled=settled, pixel_box=PixelBox(u=640, v=360, w=40, h=40, angle_deg=0.0))


class Cell:
    """The test's side of the bus: a camera feeder (30 Hz), an AMR, and a JobStatus log."""

    def __init__(self, endpoint: str):
        self.bus = ZenohBus(zenoh_config_json(mode="client", connect=[endpoint]))
        self.statuses: list[JobStatus] = []
        self._lock = threading.Lock()
        self.bus.subscribe(keys.jobs_wildcard(CELL), JobStatus, self._on_status)
        self.detection: Detection | None = None
        self._stop = threading.Event()
        self._feeder = threading.Thread(target=self._feed, daemon=True)
        self._feeder.start()

    def _on_status(self, st: JobStatus) -> None:
        with self._lock:
            self.statuses.append(st)

    def _feed(self) -> None:
        seq = 0
        while not self._stop.wait(1 / 30):
            d = self.detection
            if d is not None:
                self.frame(d, seq=seq)
                seq += 1

    def frame(self, d: Detection, stamp_ns: int | None = None, seq: int = 0) -> None:
        self.bus.publish(keys.detections_key(CELL), DetectionFrame(
            cell_id=CELL, stamp_ns=stamp_ns or now_ns(), camera_id="cam-1", seq=seq, frame_id="camera",
            source="test", detections=(d,)))

    def deliver(self, delivery_id: str, stamp_ns: int | None = None) -> DeliveryEvent:
        ev = DeliveryEvent(cell_id=CELL, stamp_ns=stamp_ns or now_ns(), delivery_id=delivery_id, label="red-puck")
        self.bus.publish(keys.delivery_key(CELL), ev, reliable=True)
        return ev

    def states(self, delivery_id: str) -> list[str]:
        with self._lock:
            return [s.state.value for s in self.statuses if s.delivery_id == delivery_id]

    def last(self, delivery_id: str) -> JobStatus | None:
        with self._lock:
            mine = [s for s in self.statuses if s.delivery_id == delivery_id]
        return mine[-1] if mine else None

    def wait_terminal(self, delivery_id: str, timeout_s: float = 30.0) -> JobStatus:
        wait_for(lambda: (st := self.last(delivery_id)) is not None and st.state.terminal, timeout_s,
                 what=f"{delivery_id} terminal")
        return self.last(delivery_id)

    def close(self) -> None:
        self._stop.set()
        self._feeder.join(2)
        self.bus.close()


@pytest.fixture
def cell(router_endpoint):
    c = Cell(router_endpoint)
    try:
        yield c
    finally:
        c.close()


class InProcessAgent:
    def __init__(self, cfg, endpoint: str):
        self.bus = ZenohBus.from_config(cfg.zenoh, [endpoint])
        self.journal = Journal(cfg.pick.journal_path)
        self.arm = UrDriverArm(cfg)
        self.agent = RobotAgent(cfg, self.bus, self.arm, self.journal)
        self.agent.start()
        wait_for(lambda: self.arm.connected, 30, what="driver connected")
        # The agent's subscriptions are declared before its threads start; give the router a moment
        # to propagate them by round-tripping a query (no sleep).
        wait_for(lambda: self.agent.idle.is_set(), 10, what="agent idle")

    def close(self):
        self.agent.stop()
        self.bus.close()
        self.journal.close()


def moves_since(mock, t_s: float) -> list[dict]:
    return mock.control.events(since=t_s, types=["move_start"])


def dashboard(host: str, line: str) -> str:
    with socket.create_connection((host, 29999), timeout=3.0) as s:
        f = s.makefile("rwb")
        f.readline()
        f.write((line + "\n").encode())
        f.flush()
        return f.readline().decode().strip()


def mono() -> float:
    import time

    return time.monotonic()


# ----------------------------------------------------------------------------- the job


def test_delivery_to_loaded_through_router_and_mock(tmp_path, router_endpoint, cell, mock_ur_factory):
    host = "127.0.42.1"
    cfg_path, cfg = write_config(tmp_path, host)
    mock = mock_ur_factory(host, config_path=cfg_path, control_port=free_port(host))
    mock.control.place_part("p1", "red-puck", [*PART_TOP_BASE, 0, 0, 0.3], width_m=0.04, thickness_m=0.02)
    agent = InProcessAgent(cfg, router_endpoint)
    try:
        t0 = mono()
        d = camera_detection(cfg)
        ev = cell.deliver("d1")
        cell.detection = d
        st = cell.wait_terminal("d1")
        assert cell.states("d1") == ["queued", "picking", "loading", "loaded"], st
        expected = grasp_point_base_m(d, "camera", cfg)  # T_base_camera · position, lowered by grasp_depth_m
        closes = mock.control.events(since=t0, types=["gripper"])
        closed = [e for e in closes if e["state"] == "closed"]
        assert len(closed) == 1 and closed[0]["part_id"] == "p1"
        assert math.dist(closed[0]["tcp_pose"][:3], expected) < 1e-3
        assert mock.control.part("p1")["location"] == "vise"
        # The mill handshake, in order.
        ev_log = mock.control.events(since=t0, types=["mill", "gripper", "move_start"])
        names = [e.get("state") if e["type"] != "move_start" else f"move:{e['target'][:3]}" for e in ev_log]
        wp = f"move:{list(cfg.mill.waypoints_pose[0][:3])}"
        order = [names.index("door_open"), names.index(wp), names.index("opening"), names.index("vise_clamped"),
                 names.index("door_closed"), names.index("busy")]
        assert order == sorted(order), names
        assert closes.index(closed[0]) < [e["state"] for e in closes].index("opening")
        # A repeated delivery is acknowledged with the current status, and nothing moves.
        t1 = mono()
        n = len(cell.states("d1"))
        cell.bus.publish(keys.delivery_key(CELL), ev, reliable=True)
        wait_for(lambda: len(cell.states("d1")) > n, 5, what="acknowledgement of the repeat")
        assert cell.states("d1")[-1] == "loaded"
        assert agent.agent.wait_idle(5)
        assert moves_since(mock, t1) == []
        assert len(agent.journal.all()) == 1
    finally:
        agent.close()


def test_rejections_move_nothing(tmp_path, router_endpoint, cell, mock_ur_factory):
    host = "127.0.42.2"
    cfg_path, cfg = write_config(tmp_path, host)
    mock = mock_ur_factory(host, config_path=cfg_path, control_port=free_port(host))
    agent = InProcessAgent(cfg, router_endpoint)
    try:
        t0 = mono()
        # stale: the only frame (the latest: frames are latest-wins) is newer than the delivery but
        # older than max_detection_age_s
        t = now_ns()
        cell.deliver("stale", stamp_ns=t - 3_000_000_000)
        cell.frame(camera_detection(cfg), stamp_ns=t - 2_000_000_000)
        st = cell.wait_terminal("stale")
        assert st.state.value == "rejected" and "stale detection" in st.reason
        # outside the zone (base x = 0.85)
        cell.detection = camera_detection(cfg, top_base=(0.85, 0.0, 0.02))
        cell.deliver("zone")
        st = cell.wait_terminal("zone")
        assert st.state.value == "rejected" and "outside pick zone" in st.reason
        # unsettled
        cell.detection = camera_detection(cfg, settled=False)
        cell.deliver("unsettled")
        st = cell.wait_terminal("unsettled")
        assert st.state.value == "rejected" and "unsettled" in st.reason
        # malformed payloads: counted, dropped, no job
        before = agent.bus.rejected[keys.delivery_key(CELL)]
        cell.bus.publish_bytes(keys.delivery_key(CELL), b'{"cell_id": "cell-1", "delivery_id": 7}',
                               encoding="application/json")
        wait_for(lambda: agent.bus.rejected[keys.delivery_key(CELL)] == before + 1, 5, what="malformed counted")
        assert [r.delivery_id for r in agent.journal.all()] == ["stale", "zone", "unsettled"]
        # duplicates of a rejected delivery are acknowledged, not re-run
        cell.deliver("zone")
        wait_for(lambda: len(cell.states("zone")) >= 3, 5, what="ack of the duplicate")
        assert cell.states("zone") == ["queued", "rejected", "rejected"]
        assert agent.agent.wait_idle(5)
        assert moves_since(mock, t0) == []
        assert mock.control.events(since=t0, types=["io_out"]) == []
    finally:
        agent.close()


# ----------------------------------------------------------------------------- faults


def test_protective_stop_fails_job_then_next_loads_after_reset(tmp_path, router_endpoint, cell, mock_ur_factory):
    host = "127.0.42.3"
    cfg_path, cfg = write_config(tmp_path, host)
    mock = mock_ur_factory(host, config_path=cfg_path, control_port=free_port(host))
    mock.control.place_part("p1", "red-puck", [*PART_TOP_BASE, 0, 0, 0], width_m=0.04, thickness_m=0.02)
    agent = InProcessAgent(cfg, router_endpoint)
    try:
        mock.control.inject("pstop_next_move", fraction=0.5)
        cell.detection = camera_detection(cfg)
        cell.deliver("d1")
        st = cell.wait_terminal("d1")
        assert st.state.value == "failed" and "protective stop during approach" in st.reason, st
        pstop = mock.control.events(types=["protective_stop"])[-1]
        t_reset = mono()
        assert dashboard(host, "unlock protective stop") == "Protective stop releasing"
        # After the reset: straight up from the actual (stopped) pose, slowly; never the old target.
        wait_for(lambda: moves_since(mock, t_reset), 15, what="the retreat")
        retreat = moves_since(mock, t_reset)[0]
        assert retreat["kind"] == "moveL"
        assert retreat["target"][:2] == pytest.approx(pstop["tcp_pose"][:2], abs=2e-3)
        assert retreat["target"][2] == pytest.approx(pstop["tcp_pose"][2] + cfg.robot.retreat_height_m, abs=2e-3)
        cell.deliver("d2")
        st = cell.wait_terminal("d2")
        assert st.state.value == "loaded", st
    finally:
        agent.close()


@pytest.mark.parametrize("which", ["receive", "control"])
def test_rtde_drop_mid_job_reconnects_and_next_job_succeeds(tmp_path, router_endpoint, cell, mock_ur_factory, which):
    host = "127.0.42.4" if which == "receive" else "127.0.42.5"
    cfg_path, cfg = write_config(tmp_path, host)
    mock = mock_ur_factory(host, config_path=cfg_path, control_port=free_port(host))
    mock.control.place_part("p1", "red-puck", [*PART_TOP_BASE, 0, 0, 0], width_m=0.04, thickness_m=0.02)
    agent = InProcessAgent(cfg, router_endpoint)
    try:
        gen0, pid0 = agent.arm.generation, agent.arm.pid
        cell.detection = camera_detection(cfg)
        cell.deliver("d1")
        wait_for(lambda: "picking" in cell.states("d1"), 10, what="picking")
        mock.control.inject("drop_rtde", which=which)
        st = cell.wait_terminal("d1")
        assert st.state.value == "failed", st
        if which == "receive":
            wait_for(lambda: agent.arm.connected and agent.arm.generation > gen0, 20, what="driver restarted")
            assert agent.arm.pid != pid0
        else:
            # ur_rtde's control client usually dies in its reconnect loop and the agent restarts the
            # driver; on a loaded machine it may ride the drop out and reconnect by itself (the race
            # tests/robot/test_mock_faults.py's canary records). Either way the arm must be back.
            wait_for(lambda: agent.arm.connected and (agent.arm.generation > gen0
                                                      or mock.control.world()["runtime_state"] == "PLAYING"), 20,
                     what="the arm back (driver restarted, or the library reconnected with its program running)")
        for p in mock.control.world()["parts"]:
            mock.control.remove_part(p["part_id"])
        mock.control.place_part("p2", "red-puck", [*PART_TOP_BASE, 0, 0, 0], width_m=0.04, thickness_m=0.02)
        cell.deliver("d2")
        st = cell.wait_terminal("d2", 40)
        assert st.state.value == "loaded", st
    finally:
        agent.close()


def test_kill_agent_mid_job_and_restart(tmp_path, router_endpoint, cell, mock_ur_factory):
    host = "127.0.42.6"
    cfg_path, cfg = write_config(tmp_path, host)
    mock = mock_ur_factory(host, config_path=cfg_path, control_port=free_port(host))
    mock.control.place_part("p1", "red-puck", [*PART_TOP_BASE, 0, 0, 0], width_m=0.04, thickness_m=0.02)
    cmd = [*pickcell_cmd(), "robot", "--config", cfg_path, "--connect", router_endpoint]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    log1 = open(tmp_path / "agent1.log", "wb")  # noqa: SIM115 - closed in finally
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=log1, env=env)
    try:
        cell.detection = camera_detection(cfg)
        wait_for(lambda: cell.deliver("d1") and cell.states("d1"), 30, interval_s=0.5, what="d1 acknowledged")
        wait_for(lambda: "loading" in cell.states("d1"), 20, what="loading")
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
        # The orphaned driver sees its pipe close, stops the arm and leaves: the control link goes.
        wait_for(lambda: not any(c.get("kind") == "control" for c in mock.control.connections()), 10,
                 what="driver gone")
        with sqlite3.connect(cfg.pick.journal_path) as db:
            state, step = db.execute("SELECT state, step FROM jobs WHERE delivery_id = 'd1'").fetchone()
        assert state == "loading", (state, step)
        t_restart = mono()
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=log1, env=env)
        st = cell.wait_terminal("d1", 40)
        assert st.state.value == "failed" and st.reason.startswith("interrupted: needs attention"), st
        # Only the safe retreat moved the arm after the restart: one slow moveL straight up.
        moves = moves_since(mock, t_restart)
        assert len(moves) == 1 and moves[0]["kind"] == "moveL", moves
        closes = [e for e in mock.control.events(types=["gripper"]) if e["state"] == "closed"]
        assert len(closes) == 1  # the part was picked once
        # A repeat of d1 is acknowledged with the failed state and not picked again.
        cell.deliver("d1")
        wait_for(lambda: cell.states("d1").count("failed") >= 2, 10, what="ack after restart")
        stop_process(proc)
        with Journal(cfg.pick.journal_path) as j:
            rows = j.all()
        assert [(r.delivery_id, r.state.value) for r in rows] == [("d1", "failed")]
        assert rows[0].reason.startswith("interrupted: needs attention")
        assert json.dumps(rows[0].grasp_pose)  # the grasp it was on is kept for the operator
    finally:
        stop_process(proc)
        log1.close()


def test_watchdog_stops_the_program_when_the_agent_hangs(tmp_path, router_endpoint, cell, mock_ur_factory):
    """SIGSTOP the agent (socket open, nothing kicks): the controller's watchdog ends the program;
    after SIGCONT the agent restores control and the next job loads."""
    host = "127.0.42.7"
    cfg_path, cfg = write_config(tmp_path, host)
    mock = mock_ur_factory(host, config_path=cfg_path, control_port=free_port(host))
    mock.control.place_part("p1", "red-puck", [*PART_TOP_BASE, 0, 0, 0], width_m=0.04, thickness_m=0.02)
    cmd = [*pickcell_cmd(), "robot", "--config", cfg_path, "--connect", router_endpoint]
    log1 = open(tmp_path / "agent.log", "wb")  # noqa: SIM115 - closed in finally
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=log1, env={**os.environ})
    try:
        wait_for(lambda: mock.control.events(types=["watchdog_set"]), 30, what="watchdog set by the agent")
        t0 = mono()
        proc.send_signal(signal.SIGSTOP)
        try:
            wait_for(lambda: mock.control.events(since=t0, types=["watchdog"]), 5, what="the watchdog to fire")
        finally:
            proc.send_signal(signal.SIGCONT)
        cell.detection = camera_detection(cfg)
        wait_for(lambda: cell.deliver("d1") and cell.states("d1"), 20, interval_s=0.5, what="d1 acknowledged")
        st = cell.wait_terminal("d1", 40)
        assert st.state.value == "loaded", st
    finally:
        stop_process(proc)
        log1.close()
