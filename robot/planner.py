"""Pure grasp planning: a detection (camera or workspace frame) -> grasp and approach poses in the base frame.

No I/O here: everything takes models and arrays and returns values, so it is tested without fakes.

Conventions (docs/wire.md, units and frames):
- `T_base_camera` / `T_base_workspace` map points of the detection's frame into the UR base frame
  (+z up). The seen face centre is transformed as a point; the part's yaw is transformed as a
  direction (its width axis is rotated, then `atan2` again), never by adding angles.
- The grasp point is the seen face centre in the base frame lowered by `grasp_depth_m`.
- The tool's +z (approach direction) points down (-z base); the tool's +x (the gripper's closing
  axis) lies along the part's width axis. A box is symmetric under a half turn, so of the two
  equivalent yaws the one nearest the current wrist yaw is taken; a cylinder accepts any yaw, so
  the current wrist yaw is kept (no wrist rotation at all).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from schemas import frames
from schemas.config import CellConfig, HandEyeConfig, PickConfig
from schemas.vision import Detection, DetectionFrame

# Tool z down: a half turn about base x, then the yaw about base z.
_R_DOWN = frames.rot_x(math.pi)


@dataclass(frozen=True)
class GraspPlan:
    """Where the TCP closes on the part and where it comes from, in the base frame."""

    label: str
    p_base_m: np.ndarray  # seen face centre, base frame
    part_yaw_base_rad: float  # the part's width axis about base +z
    tool_yaw_base_rad: float  # the gripper's closing axis (tool +x) about base +z
    grasp_pose: list[float]  # UR pose [x, y, z, rx, ry, rz] of the TCP at the grasp
    approach_pose: list[float]  # the same orientation, approach_height_m above
    confidence: float
    settled: bool
    frame_stamp_ns: int


def T_base_frame(frame_id: str, handeye: HandEyeConfig) -> np.ndarray:
    """The transform of a detection frame ("camera" or "workspace") into the base frame."""
    if frame_id == "camera":
        return np.asarray(handeye.T_base_camera, dtype=float)
    if frame_id == "workspace":
        return np.asarray(handeye.T_base_workspace, dtype=float)
    raise ValueError(f"unknown detection frame {frame_id!r} (camera | workspace)")


def detection_to_base(det: Detection, frame_id: str, handeye: HandEyeConfig) -> tuple[np.ndarray, float]:
    """(seen face centre in the base frame [m], the part's width-axis yaw about base +z [rad])."""
    T = T_base_frame(frame_id, handeye)
    p_base_m = frames.transform_point(T, det.position_m)
    d_base = frames.transform_direction(T, frames.yaw_to_direction(det.yaw_rad))
    if math.hypot(d_base[0], d_base[1]) < 1e-6:
        raise ValueError("the part's width axis is vertical in the base frame: check T_base_camera")
    return p_base_m, frames.direction_to_yaw(d_base)


def wrist_yaw_rad(tcp_pose: Sequence[float]) -> float:
    """Yaw about base +z of the tool's +x axis (the gripper's closing axis) at a TCP pose."""
    R = frames.rotvec_to_R(tcp_pose[3:])
    x_axis = R[:, 0]
    if math.hypot(x_axis[0], x_axis[1]) < 1e-6:  # tool x vertical: no meaningful yaw, take the y axis
        y_axis = R[:, 1]
        return frames.wrap_pi(frames.direction_to_yaw(y_axis) - math.pi / 2.0)
    return frames.direction_to_yaw(x_axis)


def grasp_tool_yaw_rad(part_yaw_rad: float, current_wrist_yaw_rad: float, shape: str) -> float:
    """The tool yaw to close on a part: along its width axis, the equivalent yaw nearest the wrist."""
    if shape == "cylinder":
        return frames.wrap_pi(current_wrist_yaw_rad)
    # A parallel gripper on a box: yaw and yaw + pi close on the same faces.
    candidates = [part_yaw_rad + k * math.pi for k in range(-3, 4)]
    best = min(candidates, key=lambda y: abs(frames.wrap_pi(y - current_wrist_yaw_rad)))
    # Express it as the angle nearest the wrist (not wrapped), so the wrist turns the short way.
    return current_wrist_yaw_rad + frames.wrap_pi(best - current_wrist_yaw_rad)


def tool_down_pose(p_base_m: Sequence[float] | np.ndarray, tool_yaw_rad: float) -> list[float]:
    """UR pose with the tool +z pointing down (-z base) and the tool +x at `tool_yaw_rad`."""
    R = frames.rot_z(tool_yaw_rad) @ _R_DOWN
    return frames.T_to_pose(frames.make_T(R, p_base_m))


def offset_pose_z(pose: Sequence[float], dz_m: float) -> list[float]:
    """The same orientation, `dz_m` higher along base +z (a straight-up retreat)."""
    out = [float(v) for v in pose]
    out[2] += dz_m
    return out


def select_detection(frame: DetectionFrame, label: str | None) -> Detection | None:
    """The best candidate in a frame: the label (if given), settled first, then the most confident."""
    cands = [d for d in frame.detections if label is None or d.label == label]
    if not cands:
        return None
    return max(cands, key=lambda d: (d.settled, d.confidence))


def plan_grasp(det: Detection, frame: DetectionFrame, cfg: CellConfig,
               current_tcp_pose: Sequence[float], closing_yaw_rad: float | None = None) -> GraspPlan:
    """Grasp and approach poses for a detection; raises ValueError for an unknown label or frame.

    `closing_yaw_rad` (`robot.grasp.choose_grasp`): the gripper's closing direction in the
    detection's frame (across the part's narrow side), turned into the base frame as a direction;
    None: along the part's width axis, or the wrist's yaw kept for a cylinder."""
    if not all(math.isfinite(float(v)) for v in (*det.position_m, det.yaw_rad)):
        raise ValueError(f"non-finite detection (position_m {list(det.position_m)}, yaw_rad {det.yaw_rad}): "
                         "refusing to plan a motion from it")
    try:
        spec = cfg.object(det.label)
    except KeyError:
        raise ValueError(f"unknown object {det.label!r}: not among the configured objects") from None
    p_base_m, part_yaw = detection_to_base(det, frame.frame_id, cfg.handeye)
    if closing_yaw_rad is None:
        tool_yaw = grasp_tool_yaw_rad(part_yaw, wrist_yaw_rad(current_tcp_pose), spec.resolved_shape)
    else:
        closing = det.model_copy(update={"yaw_rad": float(closing_yaw_rad)})
        _, closing_base = detection_to_base(closing, frame.frame_id, cfg.handeye)
        tool_yaw = grasp_tool_yaw_rad(closing_base, wrist_yaw_rad(current_tcp_pose), "box")  # a line: π-periodic
    p_grasp = p_base_m - np.array([0.0, 0.0, cfg.pick.grasp_depth_m])
    grasp_pose = tool_down_pose(p_grasp, tool_yaw)
    approach_pose = offset_pose_z(grasp_pose, cfg.pick.approach_height_m)
    for name, pose in (("grasp", grasp_pose), ("approach", approach_pose)):
        if not all(math.isfinite(v) for v in pose):
            raise ValueError(f"non-finite {name} pose {pose}: refusing to plan a motion to it")
    return GraspPlan(label=det.label, p_base_m=p_base_m, part_yaw_base_rad=part_yaw,
                     tool_yaw_base_rad=tool_yaw, grasp_pose=grasp_pose, approach_pose=approach_pose,
                     confidence=det.confidence, settled=det.settled, frame_stamp_ns=frame.stamp_ns)


def in_zone(p_base_m: Sequence[float] | np.ndarray, pick: PickConfig) -> bool:
    return all(lo <= float(v) <= hi for v, lo, hi in zip(p_base_m, pick.zone_min_m, pick.zone_max_m, strict=True))


def grasp_point_base_m(det: Detection, frame_id: str, cfg: CellConfig) -> np.ndarray:
    """The expected TCP position at the grasp: T_base_frame · position, lowered by grasp_depth_m."""
    p_base_m, _ = detection_to_base(det, frame_id, cfg.handeye)
    return p_base_m - np.array([0.0, 0.0, cfg.pick.grasp_depth_m])
