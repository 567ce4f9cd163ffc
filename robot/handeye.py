"""Hand-eye calibration, eye-to-hand (a static camera over the table, a target held by the gripper).

The solver is pure: from N pairs (the target's position in the camera frame, as the vision agent
measures it; the same point in the base frame, from the controller's actual TCP pose and the
target's offset in the TCP frame) it finds `T_base_camera` by least squares (Kabsch/Umeyama
without scale, proper rotation enforced), optionally refines the rotation about the camera axis
with yaw pairs, and reports the residual of every pose, their RMS and a held-out check.

`pickcell calibrate handeye` (`run_calibrate_handeye`) drives the arm through a grid of poses,
queries `vision/latest` at each, solves, applies the gate (`[handeye] max_rms_m`, `max_rot_rad`)
and writes `T_base_camera`, `calibration_id`, `calibration_status` and the residuals back into the
config with tomlkit (comments kept). A failed gate is written as `calibration_status = "failed"`
(the old transform kept): the robot agent then refuses to pick until a calibration passes.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robot import planner
from schemas import frames
from schemas.config_edit import edit_config, table

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HandEyeResult:
    T_base_camera: np.ndarray
    residuals_m: list[float]  # per pose used in the fit: |T · p_camera − p_base|
    rms_m: float
    max_m: float
    holdout_residuals_m: list[float] = field(default_factory=list)  # poses left out of the fit
    rot_spread_rad: float = 0.0  # leave-one-out spread of the rotation: its uncertainty
    yaw_residuals_rad: list[float] = field(default_factory=list)

    @property
    def holdout_max_m(self) -> float:
        return max(self.holdout_residuals_m, default=0.0)

    def passes(self, max_rms_m: float, max_rot_rad: float) -> bool:
        return (self.rms_m <= max_rms_m and self.holdout_max_m <= 2.0 * max_rms_m
                and self.rot_spread_rad <= max_rot_rad)

    def report(self) -> str:
        lines = [f"{'pose':>4}  {'residual_mm':>11}"]
        lines += [f"{i:>4}  {1e3 * r:>11.3f}" for i, r in enumerate(self.residuals_m)]
        lines += [f"{'hold':>4}  {1e3 * r:>11.3f}" for r in self.holdout_residuals_m]
        lines.append(f"rms {1e3 * self.rms_m:.3f} mm, max {1e3 * self.max_m:.3f} mm, held-out max "
                     f"{1e3 * self.holdout_max_m:.3f} mm, rotation spread {math.degrees(self.rot_spread_rad):.4f} deg")
        return "\n".join(lines)


def kabsch(p_from: np.ndarray, p_to: np.ndarray) -> np.ndarray:
    """The rigid T_to_from minimising sum |R p_from + t − p_to|² (Umeyama without scale, det +1)."""
    A = np.asarray(p_from, float)
    B = np.asarray(p_to, float)
    if A.shape != B.shape or A.ndim != 2 or A.shape[1] != 3:
        raise ValueError(f"need two (N, 3) point sets of the same shape, got {A.shape} and {B.shape}")
    if len(A) < 3:
        raise ValueError(f"need at least 3 point pairs, got {len(A)}")
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    H = (A - ca).T @ (B - cb)
    U, S, Vt = np.linalg.svd(H)
    if S[1] < 1e-9 * max(S[0], 1e-12):
        raise ValueError("the points are collinear: move the target through a 2-D or 3-D grid")
    D = np.diag([1.0, 1.0, 1.0 if np.linalg.det(Vt.T @ U.T) > 0 else -1.0])
    R = Vt.T @ D @ U.T
    return frames.make_T(R, cb - R @ ca)


def refine_yaw(T_base_camera: np.ndarray, p_camera: np.ndarray, p_base: np.ndarray,
               yaw_camera_rad: Sequence[float], yaw_base_rad: Sequence[float], weight_m: float = 0.01) -> np.ndarray:
    """Refine the rotation with yaw pairs: the target's width axis seen in the camera and known in the base.

    Adds, per pose, the width-axis direction scaled by `weight_m` as an extra point pair around the
    position, so positions and directions are fitted together (directions only rotate). Box yaws
    are ambiguous by a half turn: each pair is first aligned to within ±90° of the current solution.
    """
    p_camera = np.asarray(p_camera, float)
    p_base = np.asarray(p_base, float)
    A, B = [p_camera], [p_base]
    for pc, pb, yc, yb in zip(p_camera, p_base, yaw_camera_rad, yaw_base_rad, strict=True):
        d_cam = frames.yaw_to_direction(yc)
        d_pred = frames.transform_direction(T_base_camera, d_cam)
        yb_eq = planner.grasp_tool_yaw_rad(yb, frames.direction_to_yaw(d_pred), "box")
        A.append((pc + weight_m * d_cam)[None])
        B.append((pb + weight_m * frames.yaw_to_direction(yb_eq))[None])
    return kabsch(np.vstack(A), np.vstack(B))


def residuals(T_base_camera: np.ndarray, p_camera: np.ndarray, p_base: np.ndarray) -> np.ndarray:
    pred = (np.asarray(T_base_camera)[:3, :3] @ np.asarray(p_camera, float).T).T + np.asarray(T_base_camera)[:3, 3]
    return np.linalg.norm(pred - np.asarray(p_base, float), axis=1)


def solve(p_camera: Sequence[Sequence[float]], p_base: Sequence[Sequence[float]], *, holdout: int = 0,
          yaw_camera_rad: Sequence[float] | None = None, yaw_base_rad: Sequence[float] | None = None) -> HandEyeResult:
    """Fit T_base_camera on all but the last `holdout` pairs; report per-pose and held-out residuals."""
    pc = np.asarray(p_camera, float)
    pb = np.asarray(p_base, float)
    n_fit = len(pc) - holdout
    if n_fit < 3:
        raise ValueError(f"need at least 3 poses in the fit, got {n_fit} (of {len(pc)}, {holdout} held out)")
    T = kabsch(pc[:n_fit], pb[:n_fit])
    yaw_res: list[float] = []
    if yaw_camera_rad is not None and yaw_base_rad is not None:
        T = refine_yaw(T, pc[:n_fit], pb[:n_fit], list(yaw_camera_rad)[:n_fit], list(yaw_base_rad)[:n_fit])
        for yc, yb in zip(yaw_camera_rad, yaw_base_rad, strict=True):
            pred = frames.direction_to_yaw(frames.transform_direction(T, frames.yaw_to_direction(yc)))
            yaw_res.append(abs(frames.wrap_pi(planner.grasp_tool_yaw_rad(yb, pred, "box") - pred)))
    res = residuals(T, pc[:n_fit], pb[:n_fit])
    hold = residuals(T, pc[n_fit:], pb[n_fit:]) if holdout else np.zeros(0)
    # Rotation uncertainty: how far leave-one-out fits turn away from the full fit.
    spread = 0.0
    if n_fit >= 4:
        for i in range(n_fit):
            keep = np.arange(n_fit) != i
            Ti = kabsch(pc[:n_fit][keep], pb[:n_fit][keep])
            spread = max(spread, frames.rotation_angle_rad(Ti[:3, :3], T[:3, :3]))
    return HandEyeResult(T_base_camera=T, residuals_m=[float(r) for r in res],
                         rms_m=float(math.sqrt(np.mean(res ** 2))), max_m=float(res.max()),
                         holdout_residuals_m=[float(r) for r in hold], rot_spread_rad=spread,
                         yaw_residuals_rad=yaw_res)


def grid_poses(zone_min_m: Sequence[float], zone_max_m: Sequence[float], n: int, *, z_levels_m: Sequence[float],
               tool_yaw_rad: float = 0.0, rng: np.random.Generator | None = None) -> list[list[float]]:
    """`n` TCP poses (tool down) spread over an xy box at several heights, for a well-conditioned fit."""
    if n < 4:
        raise ValueError(f"need at least 4 poses, got {n}")
    k = math.ceil(math.sqrt(n / max(len(z_levels_m), 1)))
    xs = np.linspace(zone_min_m[0], zone_max_m[0], max(k, 2))
    ys = np.linspace(zone_min_m[1], zone_max_m[1], max(k, 2))
    pts = [(x, y, z) for z in z_levels_m for x in xs for y in ys]
    if rng is not None:
        rng.shuffle(pts)
    idx = np.linspace(0, len(pts) - 1, n).round().astype(int)
    return [planner.tool_down_pose(pts[i], tool_yaw_rad) for i in idx]


def target_in_base(tcp_pose: Sequence[float], target_offset_m: Sequence[float]) -> np.ndarray:
    """The target's point in the base frame: the TCP pose applied to its offset in the TCP frame."""
    return frames.transform_point(frames.pose_to_T(tcp_pose), target_offset_m)


# ----------------------------------------------------------------------------- config write-back


def write_handeye(config_path: str | Path, result: HandEyeResult, *, calibration_id: str, passed: bool) -> None:
    """Write the result into the config's [handeye] table: comments kept, the result validated as a
    config (a T_base_camera that is not a rigid transform is refused), replaced atomically."""
    import tomlkit

    def edit(doc: Any) -> None:
        he = table(doc, "handeye")
        if passed:
            rows = tomlkit.array()
            for row in result.T_base_camera.tolist():
                rows.append([round(float(v), 9) for v in row])
            he["T_base_camera"] = rows
        he["calibration_id"] = calibration_id
        he["calibration_status"] = "passed" if passed else "failed"
        he["residual_rms_m"] = round(result.rms_m, 9)
        he["residual_rot_rad"] = round(result.rot_spread_rad, 9)

    edit_config(config_path, edit)


# ----------------------------------------------------------------------------- the command


def run_calibrate_handeye(config_path: Path, connect: list[str], *, poses: int = 12, holdout: int = 2,
                          settle_s: float = 0.3, dry_run: bool = False) -> int:
    """Move the arm (holding the target) through a grid, query vision/latest at each, solve, write back."""
    from robot.arm import ArmError
    from robot.driver import UrDriverArm, WatchdogKicker
    from schemas import keys
    from schemas.base import now_ns
    from schemas.bus import ZenohBus
    from schemas.config import load_config
    from schemas.errors import PickcellError
    from schemas.vision import DetectionFrame

    cfg = load_config(config_path)
    he, pick, rc = cfg.handeye, cfg.pick, cfg.robot
    targets = grid_poses(he.grid_min_m, he.grid_max_m, poses + holdout,
                         z_levels_m=[he.grid_min_m[2], he.grid_max_m[2]])
    arm = UrDriverArm(cfg)
    p_cam: list[np.ndarray] = []
    p_base: list[np.ndarray] = []
    with ZenohBus.from_config(cfg.zenoh, connect) as bus:
        if not arm.ensure_connected():
            raise PickcellError(f"cannot reach the controller at {rc.host}: is `pickcell mock-ur` running?")
        try:
            with WatchdogKicker(arm, rc.watchdog_min_hz):
                for i, pose in enumerate(targets):
                    if dry_run:
                        log.info("pose %d: %s (dry run)", i, pose)
                        continue
                    (safe, ik), = arm.check_targets([pose])
                    if not (safe and ik):
                        log.warning("pose %d %s skipped (safe=%s, ik=%s)", i, pose, safe, ik)
                        continue
                    # Joint-space transfers: the first pose may be far from where the arm stands.
                    arm.move_joint_to_pose(pose, rc.joint_speed_radps, rc.joint_accel_radps2)
                    deadline = time.monotonic() + rc.move_timeout_s
                    while True:
                        st = arm.state()
                        if st.protective_stopped:
                            raise PickcellError(f"protective stop at calibration pose {i}")
                        if not st.program_running:
                            raise PickcellError(f"the control program stopped at calibration pose {i}")
                        if not st.async_running and math.dist(st.tcp_pose[:3], pose[:3]) < rc.position_tolerance_m:
                            break
                        if time.monotonic() > deadline:
                            arm.stop_linear(rc.accel_mps2)
                            raise PickcellError(f"calibration pose {i} not reached in {rc.move_timeout_s} s")
                        time.sleep(0.02)
                    arrived_ns = now_ns() + int(settle_s * 1e9)
                    found = None
                    deadline = time.monotonic() + pick.detection_timeout_s
                    while found is None and time.monotonic() < deadline:
                        for f in bus.query(keys.latest_key(cfg.cell.id), DetectionFrame, timeout_s=1.0):
                            if f.stamp_ns >= arrived_ns and f.frame_id == "camera":
                                d = [x for x in f.detections if x.settled]
                                if d:
                                    found = max(d, key=lambda x: x.confidence)
                        if found is None:
                            time.sleep(0.1)
                    if found is None:
                        log.warning("pose %d: no settled detection of the target", i)
                        continue
                    p_cam.append(np.asarray(found.position_m))
                    p_base.append(target_in_base(arm.state().tcp_pose, he.target_offset_m))
                    log.info("pose %d: camera %s base %s", i, p_cam[-1].round(4), p_base[-1].round(4))
        except ArmError as e:
            raise PickcellError(f"calibration stopped: {e}") from None
        finally:
            arm.close()
    if dry_run:
        return 0
    if len(p_cam) < 3 + holdout:
        raise PickcellError(f"only {len(p_cam)} usable poses: need at least {3 + holdout}")
    result = solve(p_cam, p_base, holdout=holdout)
    passed = result.passes(he.max_rms_m, he.max_rot_rad)
    cal_id = time.strftime("he-%Y%m%dT%H%M%S")
    print(result.report())  # noqa: T201 - the command's data output
    write_handeye(config_path, result, calibration_id=cal_id, passed=passed)
    print(f"{cal_id}: {'passed' if passed else 'FAILED'} the gate (rms <= {1e3 * he.max_rms_m:.2f} mm, "  # noqa: T201
          f"rotation <= {math.degrees(he.max_rot_rad):.3f} deg); written to {config_path}")
    return 0 if passed else 1
