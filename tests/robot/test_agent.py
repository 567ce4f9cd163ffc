"""RobotAgent state machine with SimArm + InMemoryBus: jobs, rejections, faults, restart recovery."""

from __future__ import annotations

import json
import math

import pytest

from robot.arm import SimArm, SimWorld
from robot.journal import Journal
from robot.node import RobotAgent
from robot.planner import grasp_point_base_m
from schemas import keys
from schemas.base import now_ns
from schemas.bus import InMemoryBus
from schemas.cell import DeliveryEvent, JobState
from schemas.config import load_config, parse_config
from schemas.vision import Detection, DetectionFrame, PixelBox
from tests.conftest import EXAMPLE_CONFIG, wait_for

CELL = "cell-1"


def make_cfg(tmp_path, **over):
    data = load_config(EXAMPLE_CONFIG).model_dump()
    data["pick"].update(detection_timeout_s=0.4, journal_path=str(tmp_path / "jobs.sqlite3"))
    data["robot"].update(reconnect_initial_s=0.01, reconnect_max_s=0.05, reconnect_timeout_s=2.0,
                         move_poll_hz=500.0)
    data["mill"].update(door_timeout_s=0.5, step_timeout_s=0.5, cycle_timeout_s=0.5)
    data["gripper"].update(close_timeout_s=0.3)
    for section, values in over.items():
        data[section].update(values)
    return parse_config(data)


def detection(x=0.05, y=0.02, z=0.69, yaw=0.2, conf=0.9, settled=True):
    return Detection(label="red-puck", position_m=(x, y, z), yaw_rad=yaw, confidence=conf, settled=settled,
                     pixel_box=PixelBox(u=640, v=360, w=40, h=40, angle_deg=0))


class Rig:
    def __init__(self, tmp_path, cfg=None, part_at=None, journal_path=None):
        self.cfg = cfg or make_cfg(tmp_path)
        self.bus = InMemoryBus()
        d = detection()
        grasp = grasp_point_base_m(d, "camera", self.cfg) if part_at is None else part_at
        self.world = SimWorld(part_xyz_m=tuple(grasp))
        self.arm = SimArm(self.cfg, world=self.world)
        self.journal = Journal(journal_path or self.cfg.pick.journal_path)
        self.agent = RobotAgent(self.cfg, self.bus, self.arm, self.journal)

    def __enter__(self):
        self.agent.start()
        wait_for(lambda: self.arm.connected, 5, what="arm connected")
        return self

    def __exit__(self, *exc):
        self.agent.stop()
        self.journal.close()

    def deliver(self, delivery_id, stamp_ns=None):
        ev = DeliveryEvent(cell_id=CELL, stamp_ns=stamp_ns or now_ns(), delivery_id=delivery_id, label="red-puck")
        self.bus.publish(keys.delivery_key(CELL), ev, reliable=True)
        return ev

    def see(self, d=None, stamp_ns=None, frame_id="camera"):
        f = DetectionFrame(cell_id=CELL, stamp_ns=stamp_ns or now_ns(), camera_id="cam-1", seq=1, frame_id=frame_id,
                           source="test", detections=(d or detection(),))
        self.bus.publish(keys.detections_key(CELL), f)

    def states(self, delivery_id):
        key = keys.job_key(CELL, f"job-{delivery_id}")
        return [json.loads(b)["state"] for k, b in self.bus.published if k == key]

    def last(self, delivery_id):
        key = keys.job_key(CELL, f"job-{delivery_id}")
        return [json.loads(b) for k, b in self.bus.published if k == key][-1]

    def wait_terminal(self, delivery_id, timeout_s=5.0):
        wait_for(lambda: self.states(delivery_id) and JobState(self.states(delivery_id)[-1]).terminal, timeout_s,
                 what=f"{delivery_id} terminal")
        return self.last(delivery_id)


def test_delivery_to_loaded_with_grasp_and_mill_order(tmp_path):
    with Rig(tmp_path) as rig:
        rig.deliver("d1")
        rig.see()
        st = rig.wait_terminal("d1")
        assert rig.states("d1") == ["queued", "picking", "loading", "loaded"], st
        expected = grasp_point_base_m(detection(), "camera", rig.cfg)
        assert len(rig.arm.grasp_tcp) == 1
        assert math.dist(rig.arm.grasp_tcp[0][:3], expected) < 1e-3
        assert rig.world.part_in_vise
        m = rig.cfg.mill
        outs = [(c.args[0], c.args[1]) for c in rig.arm.commands if c.op == "set_output"]
        order = [outs.index((m.door_open_output_bit, True)), outs.index((rig.cfg.gripper.close_output_bit, False)),
                 outs.index((m.vise_clamp_output_bit, True)), outs.index((m.door_open_output_bit, False)),
                 outs.index((m.cycle_start_output_bit, True))]
        assert order == sorted(order)
        assert st["grasp_pose_base"] is not None and st["cycle_s"] > 0
        # journal agrees
        assert rig.journal.get("d1").state == JobState.LOADED


@pytest.mark.parametrize("kind, needle", [
    ("zone", "outside pick zone"),
    ("stale", "stale detection"),
    ("unsettled", "unsettled"),
    ("confidence", "low confidence"),
    ("old", "newer than the delivery"),
])
def test_rejections_move_nothing(tmp_path, kind, needle):
    with Rig(tmp_path) as rig:
        t = now_ns()
        if kind == "zone":
            rig.deliver("d1", t)
            rig.see(detection(x=0.5))
        elif kind == "stale":
            rig.deliver("d1", t - 3 * 10**9)
            rig.see(stamp_ns=t - 2 * 10**9)
        elif kind == "unsettled":
            rig.deliver("d1", t)
            rig.see(detection(settled=False))
        elif kind == "confidence":
            rig.deliver("d1", t)
            rig.see(detection(conf=0.1))
        else:
            rig.see(stamp_ns=t - 10**8)
            rig.deliver("d1", t)
        st = rig.wait_terminal("d1")
        assert st["state"] == "rejected" and needle in st["reason"], st
        assert rig.arm.moves() == []
        assert not any(c.op == "set_output" for c in rig.arm.commands)


def test_controller_safety_rejection(tmp_path):
    with Rig(tmp_path) as rig:
        rig.deliver("d0")
        rig.see()
        assert rig.wait_terminal("d0")["state"] == "loaded"  # mill poses checked (once per connection)
        rig.world.part_in_vise = False
        n_moves = len(rig.arm.moves())
        rig.arm.reject_safety = {1}  # the grasp pose: the second of the poses not answered yet
        rig.deliver("d1")
        rig.see(detection(x=0.06))  # a pose the controller has not been asked about
        st = rig.wait_terminal("d1")
        assert st["state"] == "rejected" and "grasp pose" in st["reason"] and "safety limits" in st["reason"], st
        assert len(rig.arm.moves()) == n_moves


def test_arm_not_ready_rejects(tmp_path):
    with Rig(tmp_path) as rig:
        rig.arm.remote = False
        rig.deliver("d1")
        rig.see()
        st = rig.wait_terminal("d1")
        assert st["state"] == "rejected" and "remote control" in st["reason"]
        assert rig.arm.moves() == []


def test_malformed_payload_counted_and_ignored(tmp_path):
    with Rig(tmp_path) as rig:
        rig.bus.inject(keys.delivery_key(CELL), b'{"delivery_id": 5}')
        rig.bus.inject(keys.detections_key(CELL), b"not json")
        assert rig.agent.rejected_payloads == 2
        assert rig.agent.wait_idle(2)
        assert rig.journal.all() == [] and rig.arm.moves() == []


def test_duplicate_delivery_picks_once_and_acknowledges(tmp_path):
    with Rig(tmp_path) as rig:
        ev = rig.deliver("d1")
        rig.see()
        rig.wait_terminal("d1")
        n_before = len(rig.states("d1"))
        rig.bus.publish(keys.delivery_key(CELL), ev, reliable=True)  # the same event again
        wait_for(lambda: len(rig.states("d1")) > n_before, 2, what="acknowledgement")
        assert rig.states("d1")[-1] == "loaded"
        assert rig.agent.wait_idle(2)
        assert len(rig.arm.grasp_tcp) == 1 and len(rig.journal.all()) == 1
        assert rig.agent.counters["duplicate_deliveries"] == 1


def test_protective_stop_fails_job_then_waits_for_reset(tmp_path):
    with Rig(tmp_path) as rig:
        rig.arm.pstop_on_move = 2  # the descent
        rig.deliver("d1")
        rig.see()
        st = rig.wait_terminal("d1")
        assert st["state"] == "failed" and "protective stop during descend" in st["reason"]
        # A second delivery waits (queued) while the arm is stopped.
        rig.deliver("d2")
        wait_for(lambda: rig.states("d2") == ["queued"], 2, what="d2 queued")
        n_moves = len(rig.arm.moves())
        rig.arm.unlock_protective_stop()  # the operator resets
        # After the reset: re-upload, then a straight-up retreat at reduced speed from the actual pose.
        wait_for(lambda: len(rig.arm.moves()) > n_moves, 3, what="retreat")
        retreat = [c for c in rig.arm.commands if c.op in ("move_linear", "move_joint_to_pose")][n_moves]
        assert retreat.args[1] == pytest.approx(rig.cfg.robot.speed_mps * rig.cfg.robot.reduced_speed_factor)
        assert any(c.op == "restart_control" for c in rig.arm.commands)
        rig.world.part_xyz_m = tuple(grasp_point_base_m(detection(), "camera", rig.cfg))
        rig.see()
        assert rig.wait_terminal("d2")["state"] == "loaded"


def test_auto_unlock_when_configured(tmp_path):
    cfg = make_cfg(tmp_path, robot={"auto_unlock_protective_stop": True})
    with Rig(tmp_path, cfg=cfg) as rig:
        rig.arm.pstop_on_move = 1
        rig.deliver("d1")
        rig.see()
        assert rig.wait_terminal("d1")["state"] == "failed"
        wait_for(lambda: any(c.op == "unlock_protective_stop" for c in rig.arm.commands), 3, what="auto unlock")


def test_connection_drop_reconnects_and_next_job_succeeds(tmp_path):
    with Rig(tmp_path) as rig:
        rig.arm.drop_on_move = 3  # the lift
        rig.deliver("d1")
        rig.see()
        st = rig.wait_terminal("d1")
        assert st["state"] == "failed" and "connection lost" in st["reason"], st
        wait_for(lambda: rig.arm.reconnects >= 2, 3, what="reconnect")
        rig.world.part_xyz_m = tuple(grasp_point_base_m(detection(), "camera", rig.cfg))
        rig.arm.world.part_xyz_m = rig.world.part_xyz_m
        rig.arm._held = False
        rig.deliver("d2")
        rig.see()
        assert rig.wait_terminal("d2")["state"] == "loaded"
        moves = [c for c in rig.arm.commands if c.op == "move_linear"]
        slow = [c for c in moves if c.args[1] < rig.cfg.robot.speed_mps]
        assert slow, "the first motion after the reconnect is a reduced-speed retreat"


def test_restart_recovery_marks_interrupted_and_runs_queued(tmp_path):
    cfg = make_cfg(tmp_path)
    path = cfg.pick.journal_path
    with Journal(path) as j:
        j.create("d1", "red-puck", now_ns())
        j.update("d1", state=JobState.PICKING, step="descend", started=True)
        j.create("d2", "red-puck", now_ns())  # queued, acknowledged, never started
    with Rig(tmp_path, cfg=cfg) as rig:
        st = rig.wait_terminal("d1")
        assert st["state"] == "failed" and st["reason"].startswith("interrupted: needs attention")
        assert rig.arm.grasp_tcp == []  # never closed the gripper on d1 again
        first = rig.arm.commands[[c.op for c in rig.arm.commands].index("move_linear")]
        start = (0.3, 0.0, 0.3)  # SimArm's start pose: straight up from there, slowly
        assert first.args[0][:3] == pytest.approx([start[0], start[1], start[2] + cfg.robot.retreat_height_m])
        assert first.args[1] < cfg.robot.speed_mps
        rig.see()
        assert rig.wait_terminal("d2")["state"] == "loaded"
        # a repeat of the interrupted delivery is acknowledged, not re-run
        n = len(rig.states("d1"))
        rig.deliver("d1")
        wait_for(lambda: len(rig.states("d1")) > n, 2, what="ack")
        assert rig.states("d1")[-1] == "failed" and len(rig.arm.grasp_tcp) == 1


def test_recovery_unambiguous_loaded(tmp_path):
    cfg = make_cfg(tmp_path)
    with Journal(cfg.pick.journal_path) as j:
        j.create("d1", "red-puck", now_ns())
        j.update("d1", state=JobState.LOADING, step="cycle_start", started=True)
    rig = Rig(tmp_path, cfg=cfg)
    rig.world.busy = True
    rig.world.mill_responds = False
    with rig:
        assert rig.wait_terminal("d1")["state"] == "loaded"
        assert rig.arm.moves() == []


def test_dry_run_moves_nothing(tmp_path):
    rig = Rig(tmp_path)
    rig.agent.dry_run = True
    with rig:
        rig.deliver("d1")
        rig.see()
        st = rig.wait_terminal("d1")
        assert st["state"] == "rejected" and "dry run" in st["reason"]
        assert rig.arm.moves() == []


def test_failed_calibration_gate_refuses(tmp_path):
    cfg = make_cfg(tmp_path, handeye={"calibration_status": "failed", "calibration_id": "he-1"})
    with Rig(tmp_path, cfg=cfg) as rig:
        rig.deliver("d1")
        rig.see()
        st = rig.wait_terminal("d1")
        assert st["state"] == "rejected" and "he-1" in st["reason"]
        assert rig.arm.moves() == []


def test_gripper_miss_fails_without_loading(tmp_path):
    with Rig(tmp_path, part_at=(0.0, 0.5, 0.0)) as rig:
        rig.deliver("d1")
        rig.see()
        st = rig.wait_terminal("d1")
        assert st["state"] == "failed" and "gripper did not confirm" in st["reason"]
        assert rig.states("d1") == ["queued", "picking", "failed"]


def test_robot_state_published(tmp_path):
    with Rig(tmp_path) as rig:
        key = keys.robot_state_key(CELL)
        wait_for(lambda: any(k == key for k, _ in rig.bus.published), 2, what="robot state")
        assert keys.alive_key(CELL, "robot", "arm") in rig.bus.tokens
