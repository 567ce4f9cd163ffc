"""Property-based test of the robot agent (hypothesis, SimArm + InMemoryBus).

Random sequences of DetectionFrames and DeliveryEvents — in and out of the pick zone, stale,
unsettled, low confidence, unknown labels, from the future, duplicates, non-finite and huge
numbers, empty frames — never produce a motion command for a target that fails a check, and every
delivery ends in exactly one terminal state (one journal row, one terminal JobStatus value).

The oracle is a whitelist: every move the agent commands is either a mill pose from the config, a
reduced-speed recovery retreat, or the approach/grasp point of a detection that passes every check
(label, finite, in the zone, settled, confident, fresh).
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robot.planner import grasp_point_base_m, in_zone, offset_pose_z
from schemas import keys
from schemas.base import now_ns
from schemas.cell import DeliveryEvent, JobState
from schemas.vision import Detection, DetectionFrame, PixelBox
from tests.conftest import wait_for
from tests.robot.test_agent import CELL, Rig, detection, make_cfg

EXAMPLES = 80
KINDS = ("good", "zone", "stale", "unsettled", "lowconf", "unknown", "nan", "inf", "huge", "empty", "future")

frames = st.tuples(st.just("frame"), st.sampled_from(KINDS), st.floats(-0.12, 0.12), st.floats(-0.1, 0.1),
                   st.floats(-3.1, 3.1))
deliveries = st.tuples(st.just("delivery"), st.integers(0, 3), st.sampled_from(["red-puck", None, "blue-bar"]))
# A step: maybe a delivery, then the frames that follow it, then maybe wait for that delivery's end
# (so the step's own last frame is the one its job sees; without the wait, steps overlap).
steps = st.tuples(st.one_of(st.none(), deliveries), st.lists(frames, max_size=2), st.booleans())
sequences = st.lists(steps, min_size=1, max_size=4)


def _frame(kind: str, x: float, y: float, yaw: float) -> tuple[bytes, Detection | None]:
    """The payload of one frame and, when it is one that passes every check, its detection."""
    stamp = now_ns()
    det = detection(x=x, y=y, yaw=yaw)
    raw: dict | None = None
    if kind == "zone":  # base x 0.64..0.76: outside the pick zone (0.6), inside the controller's box (0.9)
        det = detection(x=0.35 + x / 2, y=y, yaw=yaw)
    elif kind == "stale":
        stamp -= 5_000_000_000
    elif kind == "future":
        stamp += 5_000_000_000
    elif kind == "unsettled":
        det = detection(x=x, y=y, yaw=yaw, settled=False)
    elif kind == "lowconf":
        det = detection(x=x, y=y, yaw=yaw, conf=0.2)
    elif kind == "unknown":
        det = Detection(label="mystery", position_m=(x, y, 0.69), yaw_rad=yaw, confidence=0.9, settled=True,
                        pixel_box=PixelBox(u=1, v=1, w=1, h=1, angle_deg=0))
    elif kind == "huge":
        det = detection(x=1.7e308, y=-1.7e308, z=1e308, yaw=1e308)
    f = DetectionFrame(cell_id=CELL, stamp_ns=stamp, camera_id="cam-1", seq=1, frame_id="camera", source="p",
                       detections=() if kind == "empty" else (det,))
    if kind in ("nan", "inf"):
        raw = json.loads(f.model_dump_json())
        if kind == "nan":
            raw["detections"][0]["yaw_rad"] = math.nan
        else:
            raw["detections"][0]["position_m"][0] = math.inf
        return json.dumps(raw, allow_nan=True).encode(), None
    return f.model_dump_json().encode(), (det if kind == "good" else None)


def _classify(rig, cmd, allowed_xyz: list[np.ndarray]) -> str | None:
    """None when the move is allowed, else what is wrong with it."""
    pose, speed = cmd.args[0], cmd.args[1]
    if not all(math.isfinite(v) for v in pose):
        return f"non-finite target {pose}"
    rc, m, pick = rig.cfg.robot, rig.cfg.mill, rig.cfg.pick
    if cmd.op == "move_linear" and math.isclose(speed, rc.speed_mps * rc.reduced_speed_factor):
        return None  # the recovery retreat (straight up from the actual pose, tested elsewhere)
    mill = [p[:3] for p in m.waypoints_pose] + [m.vise_pose[:3], offset_pose_z(m.vise_pose, pick.approach_height_m)[:3]]
    xyz = np.asarray(pose[:3])
    if any(np.allclose(xyz, p, atol=1e-9) for p in mill):
        return None
    if any(np.allclose(xyz, p, atol=1e-6) for p in allowed_xyz):
        return None
    return f"{cmd.op} to {pose}: not the grasp or approach of a detection that passed every check"


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(sequences)
def test_no_motion_on_a_failed_check_and_one_terminal_state_each(events):
    with tempfile.TemporaryDirectory() as tmp:
        cfg = make_cfg(Path(tmp), pick={"detection_timeout_s": 0.15}, gripper={"close_timeout_s": 0.05})
        allowed: list[np.ndarray] = []
        delivered: dict[str, str | None] = {}
        with Rig(Path(tmp), cfg=cfg) as rig:
            for delivery, step_frames, wait in events:
                did = None
                if delivery is not None:
                    did = f"p{delivery[1]}"
                    delivered.setdefault(did, delivery[2])
                    rig.bus.publish(keys.delivery_key(CELL), DeliveryEvent(
                        cell_id=CELL, stamp_ns=now_ns(), delivery_id=did, label=delivered[did]), reliable=True)
                for fr in step_frames:
                    payload, good = _frame(*fr[1:])
                    if good is not None:
                        g = grasp_point_base_m(good, "camera", cfg)
                        assert in_zone(g, cfg.pick)
                        allowed += [g, g + np.array([0.0, 0.0, cfg.pick.approach_height_m])]
                    rig.bus.inject(keys.detections_key(CELL), payload)
                if wait and did is not None:
                    rig.wait_terminal(did, timeout_s=10)
            for did in delivered:
                rig.wait_terminal(did, timeout_s=10)
            assert rig.agent.wait_idle(10)
            wait_for(lambda: rig.agent.idle.is_set(), 5, what="worker idle")
            bad = [why for c in rig.arm.commands if c.op in ("move_linear", "move_joint_to_pose")
                   if (why := _classify(rig, c, allowed))]
            assert not bad, (events, bad)
            rows = rig.journal.all()
            assert sorted(r.delivery_id for r in rows) == sorted(delivered), "one journal row per delivery"
            for r in rows:
                terminal = {s for s in rig.states(r.delivery_id) if JobState(s).terminal}
                assert terminal == {r.state.value}, (r.delivery_id, rig.states(r.delivery_id), r.state)
