"""Every check before a job's first motion, as pure functions (no I/O, no clock of their own).

`check_pick` is the one check of a detection: the frame, the detection chosen in it (`robot.grasp`:
clear of its neighbours, closing across its narrow side), its
confidence, settling and age, the hand-eye gate, the grasp plan (finite, in the pick zone). It
returns the `Pick` to make or the `Refusal` that says why not, and whether waiting for a newer
frame could help (`final` = no). `arm_problem` and `target_problem` judge what the controller
answered in the last round trip before the motion.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from robot.arm import Readiness
from robot.grasp import NoGrasp, choose_grasp
from robot.motion import finite, fmt_pose
from robot.planner import GraspPlan, in_zone, plan_grasp
from schemas.config import CellConfig
from schemas.vision import Detection, DetectionFrame


@dataclass(frozen=True)
class Pick:
    frame: DetectionFrame
    detection: Detection
    plan: GraspPlan


@dataclass(frozen=True)
class Refusal:
    reason: str
    final: bool  # True: a newer frame cannot change the answer (reject now)


def check_pick(frame: DetectionFrame | None, label: str | None, min_stamp_ns: int, now_ns: int,
               tcp_pose: Sequence[float], cfg: CellConfig) -> Pick | Refusal:
    """The pick a frame allows for a delivery of `label` (None: any configured object), or why not."""
    pick, what = cfg.pick, label or "any object"
    if frame is None:
        return Refusal(f"no detection of {what}", False)
    if frame.stamp_ns < min_stamp_ns:
        return Refusal(f"no detection of {what} newer than the delivery", False)
    choice = choose_grasp(frame, label, cfg, tcp_pose)  # clear of neighbours, across the narrow side
    if choice is None:
        return Refusal(f"no detection of {what}", False)
    if isinstance(choice, NoGrasp):
        return Refusal(choice.reason, choice.final)
    det = choice.detection
    if det.confidence < pick.min_confidence:
        return Refusal(f"low confidence: {det.confidence:.2f} < min_confidence {pick.min_confidence:.2f}", False)
    if not det.settled:
        return Refusal("unsettled detection: the part is still moving or the filter has not converged", False)
    age_s = (now_ns - frame.stamp_ns) / 1e9
    if age_s > pick.max_detection_age_s:
        return Refusal(f"stale detection: {age_s:.2f} s old > max_detection_age_s {pick.max_detection_age_s:.2f}",
                       False)
    he = cfg.handeye
    if frame.frame_id == "camera" and he.calibration_status == "failed":
        return Refusal(f"hand-eye calibration {he.calibration_id or '?'} failed its gate: not picking", True)
    try:
        plan = plan_grasp(det, frame, cfg, tcp_pose, closing_yaw_rad=choice.closing_yaw_rad)
    except ValueError as e:  # unknown object, a vertical width axis, a non-finite result
        return Refusal(str(e), True)
    reason = plan_problem(plan, cfg)
    if reason:
        return Refusal(reason, True)
    return Pick(frame, det, plan)


def plan_problem(plan: GraspPlan, cfg: CellConfig) -> str | None:
    """What is wrong with the poses of a plan (non-finite, outside the pick zone), or None."""
    pick = cfg.pick
    for name, pose in (("grasp", plan.grasp_pose), ("approach", plan.approach_pose)):
        if len(pose) != 6 or not finite(pose):
            return f"non-finite {name} pose {list(pose)}: not moving to it"
    if not math.isfinite(plan.confidence):
        return f"non-finite confidence {plan.confidence}"
    grasp = plan.grasp_pose[:3]
    if not in_zone(grasp, pick):
        xyz = ", ".join(f"{v:.3f}" for v in grasp)
        return (f"outside pick zone: grasp at [{xyz}] m is not within zone_min_m {list(pick.zone_min_m)} "
                f"… zone_max_m {list(pick.zone_max_m)}")
    return None


def arm_problem(rd: Readiness) -> str | None:
    """Why the arm is not ready for a motion, from one readiness reading, or None."""
    st = rd.state
    if not st.connected:
        return "arm not ready: controller not connected"
    if st.protective_stopped:
        return "arm not ready: protective stop"
    if st.emergency_stopped:
        return "arm not ready: emergency stop"
    if not st.program_running:
        return "arm not ready: control program not running"
    if st.tcp_pose is None or not finite(st.tcp_pose):
        return f"arm not ready: no usable TCP pose ({st.tcp_pose})"
    if not rd.remote:
        return "arm not ready: not in remote control"
    return None


def target_problem(named_poses: Sequence[tuple[str, Sequence[float]]],
                   results: Sequence[tuple[bool, bool]]) -> str | None:
    """The first pose the controller refused: outside its safety limits, or with no IK solution."""
    for (name, pose), (safe, ik) in zip(named_poses, results, strict=True):
        if not safe:
            return f"{name} pose {fmt_pose(pose)} is not within the controller's safety limits"
        if not ik:
            return f"{name} pose {fmt_pose(pose)} has no inverse-kinematics solution"
    return None
