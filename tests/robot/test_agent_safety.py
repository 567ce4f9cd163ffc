"""The robot agent against hostile and broken input (SimArm + InMemoryBus): refused at the boundary,
counted, nothing moves; recovery runs at once, never inside the next delivery; threads restart."""

from __future__ import annotations

import json

import pytest

from robot.arm import ArmState
from robot.journal import Journal
from schemas import keys
from schemas.base import now_ns
from schemas.cell import DeliveryEvent, JobState
from schemas.operator import CLEAR_ATTENTION, OperatorReply, OperatorRequest
from schemas.robot import RobotState
from schemas.vision import DetectionFrame
from tests.conftest import wait_for
from tests.robot.test_agent import CELL, Rig, detection, make_cfg

MOVES = ("move_linear", "move_joint_to_pose")


def moves(rig) -> list:
    return [c for c in rig.arm.commands if c.op in MOVES]


def frame_json(**det_over) -> str:
    f = DetectionFrame(cell_id=CELL, stamp_ns=now_ns(), camera_id="cam-1", seq=1, frame_id="camera", source="t",
                       detections=(detection(),))
    data = json.loads(f.model_dump_json())
    data["detections"][0].update(det_over)
    return json.dumps(data, allow_nan=True)


def last_state(rig) -> RobotState:
    """The newest RobotState (waiting for the first one)."""
    key = keys.robot_state_key(CELL)
    wait_for(lambda: any(k == key for k, _ in rig.bus.published), 2, what="a RobotState")
    return RobotState.model_validate_json([b for k, b in rig.bus.published if k == key][-1])


def test_nan_yaw_frame_is_refused_and_nothing_moves(tmp_path):
    with Rig(tmp_path) as rig:
        rig.deliver("d1")
        rig.bus.inject(keys.detections_key(CELL), frame_json(yaw_rad=float("nan")).encode())
        rig.bus.inject(keys.detections_key(CELL), frame_json(position_m=[float("inf"), 0.0, 0.69]).encode())
        st = rig.wait_terminal("d1")
        assert st["state"] == "rejected" and "no detection" in st["reason"]
        assert moves(rig) == []
        assert rig.bus.rejected[keys.detections_key(CELL)] == 2


@pytest.mark.parametrize("bad_id", ["a/b", "*", "x" * 65, "", "a b", "$*"])
def test_bad_delivery_id_is_a_counted_rejection_and_intake_keeps_serving(tmp_path, bad_id):
    with Rig(tmp_path) as rig:
        raw = json.dumps({"schema_version": 1, "cell_id": CELL, "stamp_ns": now_ns(), "delivery_id": bad_id})
        rig.bus.inject(keys.delivery_key(CELL), raw.encode())
        assert rig.bus.rejected[keys.delivery_key(CELL)] == 1
        rig.deliver("d-ok")
        rig.see()
        assert rig.wait_terminal("d-ok")["state"] == "loaded"
        assert rig.journal.all()[0].delivery_id == "d-ok" and len(rig.journal.all()) == 1


def test_oversize_and_overfull_frames_are_refused_before_use(tmp_path):
    cfg = make_cfg(tmp_path, limits={"max_detections": 4})
    with Rig(tmp_path, cfg=cfg) as rig:
        big = b'{"pad": "' + b"x" * (cfg.limits.detection_frame_bytes + 1) + b'"}'
        rig.bus.inject(keys.detections_key(CELL), big)
        assert rig.bus.rejected[keys.detections_key(CELL)] == 1
        five = DetectionFrame(cell_id=CELL, stamp_ns=now_ns(), camera_id="cam-1", seq=1, frame_id="camera",
                              source="t", detections=(detection(),) * 5)
        rig.deliver("d1")
        rig.bus.publish(keys.detections_key(CELL), five)  # valid for the model, over the cell's limit
        future = DetectionFrame(cell_id=CELL, stamp_ns=now_ns() + 3_000_000_000, camera_id="cam-1", seq=2,
                                frame_id="camera", source="t", detections=(detection(),))
        rig.bus.publish(keys.detections_key(CELL), future)  # a clock from the future would never go stale
        other = DetectionFrame(cell_id="cell-2", stamp_ns=now_ns(), camera_id="cam-1", seq=3, frame_id="camera",
                               source="t", detections=(detection(),))
        rig.bus.publish(keys.detections_key(CELL), other)
        assert rig.wait_terminal("d1")["state"] == "rejected"
        assert moves(rig) == []
        assert rig.agent.counters["rejected_frames"] == 3
        assert rig.agent.rejected_payloads == 4
        wait_for(lambda: last_state(rig).rejected_payloads == 4, 2, what="RobotState counts the rejections")


def test_deliveries_beyond_max_queued_are_rejected_queue_full_and_acknowledged(tmp_path):
    cfg = make_cfg(tmp_path, pick={"max_queued": 2, "detection_timeout_s": 30.0})
    with Rig(tmp_path, cfg=cfg) as rig:
        rig.deliver("d0")  # taken by the worker: waits for a detection that never comes
        wait_for(lambda: rig.agent.current_job_id == "job-d0", 2, what="d0 running")
        for k in range(1, 6):
            rig.deliver(f"d{k}")
        wait_for(lambda: all(rig.states(f"d{k}") for k in range(1, 6)), 2, what="every delivery answered")
        assert [rig.states(f"d{k}")[-1] for k in range(1, 6)] == ["queued", "queued", "rejected", "rejected",
                                                                   "rejected"]
        assert rig.last("d3")["reason"].startswith("queue full")
        rig.deliver("d4")  # a repeat of a rejected delivery gets the same answer again
        wait_for(lambda: len(rig.states("d4")) == 2, 2, what="repeat acknowledged")
        assert rig.states("d4") == ["rejected", "rejected"]


def test_repeated_copies_waiting_for_intake_are_coalesced(tmp_path):
    with Rig(tmp_path) as rig:
        rig.agent.intake.offer(DeliveryEvent(cell_id=CELL, stamp_ns=now_ns(), delivery_id="dup"))
        before = rig.agent.counters["coalesced_deliveries"]
        for _ in range(50):
            rig.agent.intake.offer(DeliveryEvent(cell_id=CELL, stamp_ns=now_ns(), delivery_id="dup"))
        wait_for(lambda: rig.states("dup"), 2, what="acknowledged")
        assert len(rig.journal.all()) == 1
        assert rig.agent.counters["coalesced_deliveries"] + rig.agent.counters["duplicate_deliveries"] >= 50 + before


def test_rejected_delivery_moves_nothing_after_a_failed_grasp(tmp_path):
    """The failed job retreats at once (slowly, straight up); the next, rejected, delivery moves nothing."""
    with Rig(tmp_path, part_at=(0.9, 0.9, 0.0)) as rig:  # the gripper closes on nothing
        rig.deliver("d1")
        rig.see()
        st = rig.wait_terminal("d1")
        assert st["state"] == "failed" and "gripper did not confirm" in st["reason"]
        assert rig.agent.wait_idle(5)
        after_fail = moves(rig)
        rc = rig.cfg.robot
        assert after_fail[-1].op == "move_linear" and after_fail[-1].args[1] == pytest.approx(
            rc.speed_mps * rc.reduced_speed_factor), "the slow retreat runs in the failing job"
        lift = after_fail[-2].args[0]
        assert after_fail[-1].args[0][2] == pytest.approx(lift[2] + rc.retreat_height_m)
        rig.deliver("d2")
        rig.see(detection(x=5.0))  # out of the pick zone
        st2 = rig.wait_terminal("d2")
        assert st2["state"] == "rejected" and "outside pick zone" in st2["reason"]
        assert moves(rig) == after_fail


def test_program_ended_while_idle_is_restored_between_jobs_without_motion(tmp_path):
    with Rig(tmp_path) as rig:
        rig.arm.program_running = False  # the controller watchdog fired while idle
        wait_for(lambda: any(c.op == "restart_control" for c in rig.arm.commands), 3, what="restored while idle")
        rig.deliver("d1")
        rig.see(detection(conf=0.1))
        assert rig.wait_terminal("d1")["state"] == "rejected"
        assert moves(rig) == []
        rig.deliver("d2")
        rig.see()
        assert rig.wait_terminal("d2")["state"] == "loaded"


def test_no_safe_retreat_latches_attention_until_an_operator_clears_it(tmp_path):
    cfg = make_cfg(tmp_path)
    with Journal(cfg.pick.journal_path) as j:  # an agent that died mid-pick
        j.create("d0", "red-puck", now_ns())
        j.update("d0", state=JobState.PICKING, step="descend", started=True)
    rig = Rig(tmp_path, cfg=cfg)
    rig.arm.pose[2] = cfg.mock.safety_max_m[2] - 0.01  # straight up leaves the safety box: no safe retreat
    with rig:
        st0 = rig.wait_terminal("d0")
        assert st0["state"] == "failed" and "needs attention" in st0["reason"] and "no safe retreat" in st0["reason"]
        wait_for(lambda: last_state(rig).attention, 2, what="attention on RobotState")
        assert "no safe retreat" in last_state(rig).attention
    rig = Rig(tmp_path, cfg=cfg)  # a restart (the service manager's, say) does not forget it
    with rig:
        assert "no safe retreat" in last_state(rig).attention
        rig.deliver("d1")
        rig.see()
        st1 = rig.wait_terminal("d1")
        assert st1["state"] == "rejected" and st1["reason"].startswith("arm needs attention")
        assert moves(rig) == []
        key = keys.operator_key(CELL, CLEAR_ATTENTION)
        other = rig.bus.query(key, OperatorReply, payload=OperatorRequest(cell_id="cell-9", stamp_ns=1))
        assert other and not other[0].ok and "cell-9" in other[0].detail and last_state(rig).attention
        reply = rig.bus.query(key, OperatorReply, payload=OperatorRequest(cell_id=CELL, stamp_ns=now_ns(),
                                                                          identity="test", note="jogged clear"))
        assert reply and reply[0].ok and "no safe retreat" in reply[0].detail
        wait_for(lambda: last_state(rig).attention is None, 2, what="attention cleared")
        rig.arm.pose[2] = 0.3  # the operator jogged the arm clear
        rig.deliver("d2")
        rig.see()
        assert rig.wait_terminal("d2")["state"] == "loaded"


def test_a_crashing_intake_is_restarted_and_reported(tmp_path):
    with Rig(tmp_path) as rig:
        real_create, calls = rig.journal.create, []

        def flaky(*a, **kw):
            calls.append(a)
            if len(calls) == 1:
                raise RuntimeError("disk hiccup")
            return real_create(*a, **kw)

        rig.journal.create = flaky
        token = keys.alive_key(CELL, "robot", "arm")
        rig.deliver("d1")  # crashes the intake: it is restarted after the back-off
        wait_for(lambda: rig.agent.counters["thread_crashes.robot-intake"] == 1, 2, what="crash counted")
        rig.deliver("d1")  # the sender's re-send
        wait_for(lambda: rig.states("d1"), 3, what="acknowledged after the restart")
        wait_for(lambda: token in rig.bus.tokens, 2, what="token back")
        assert last_state(rig).intake_running and last_state(rig).threads_down == ()


def test_intake_down_withdraws_token_and_says_so(tmp_path):
    cfg = make_cfg(tmp_path, robot={"reconnect_initial_s": 1.0, "reconnect_max_s": 1.0})
    with Rig(tmp_path, cfg=cfg) as rig:
        rig.journal.create = lambda *a, **kw: (_ for _ in ()).throw(RuntimeError("broken journal"))
        token = keys.alive_key(CELL, "robot", "arm")
        rig.deliver("d1")
        wait_for(lambda: token not in rig.bus.tokens, 2, what="token withdrawn")
        wait_for(lambda: not last_state(rig).intake_running, 2, what="RobotState says intake is down")
        assert "robot-intake" in last_state(rig).threads_down


def test_link_lost_while_gripping_is_a_lost_link_not_a_miss(tmp_path):
    """No full-speed move to the planned approach after a reconnect: the slow retreat from the actual pose."""
    with Rig(tmp_path) as rig:
        close_bit = rig.cfg.gripper.close_output_bit
        real_set_output, real_state = rig.arm.set_output, rig.arm.state
        blink = []

        def set_output(bit, value):
            real_set_output(bit, value)
            if bit == close_bit and value:
                blink.append(True)  # the link blinks while the gripper closes

        def state():
            if blink:  # one reading says "lost"; the driver is back at once (as a restarted driver is)
                blink.clear()
                return ArmState(connected=False)
            return real_state()

        rig.arm.set_output, rig.arm.state = set_output, state
        rig.deliver("d1")
        rig.see()
        st = rig.wait_terminal("d1")
        assert st["state"] == "failed" and "connection lost during grip" in st["reason"], st
        assert rig.agent.wait_idle(5)
        rc = rig.cfg.robot
        after_grip = moves(rig)[2:]  # approach (joint), descend, then only the recovery
        assert len(after_grip) == 1 and after_grip[0].op == "move_linear", after_grip
        assert after_grip[0].args[1] == pytest.approx(rc.speed_mps * rc.reduced_speed_factor)
