"""The per-frame vision pipeline: detect → pose (pinhole or ArUco workspace) → calibration →
temporal filter → `DetectionFrame`. Used by `pickcell vision`, `detect`, `eval` and `bench`.

`frame_id` is "workspace" when the config has a `[workspace]` table (poses in the marker frame),
else "camera" (pinhole poses in the OpenCV optical frame). The linear calibration (seed eq. 2) is
applied per axis of that frame.
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from agent.vision import geometry
from agent.vision.camera.base import Frame
from agent.vision.detect import ColourDetector, Measurement
from agent.vision.filter import Observation, TemporalFilter
from agent.vision.tracking import BlobTracker, MeasurementCache
from schemas.config import CellConfig
from schemas.vision import Detection, DetectionFrame

log = logging.getLogger(__name__)

_COLOURS = [(0, 255, 0), (255, 128, 0), (0, 200, 255), (255, 0, 255), (255, 255, 0)]


class Pipeline:
    """`process(frame) -> DetectionFrame`; `annotate(image, msg) -> image`. Build once per config:
    kernels, thresholds and the marker detector are prepared here."""

    def __init__(self, cfg: CellConfig, track: bool = True) -> None:
        self.cfg = cfg
        self.detector = ColourDetector(cfg) if cfg.detector.kind == "hsv" else None
        # the fixed camera: unchanged blobs are not measured again (agent.vision.tracking); track=False: every frame afresh
        self.tracker = BlobTracker(self.detector) if track and self.detector is not None else None
        self.measured = MeasurementCache()
        self.filter = TemporalFilter(cfg.filter)
        self.frame_id = "workspace" if cfg.workspace is not None else "camera"
        self.K = cfg.camera.camera_matrix()
        self.dist = cfg.camera.dist_coeffs()
        self.workspace = None
        if cfg.workspace is not None:
            from agent.vision.workspace import WorkspaceLocator

            self.workspace = WorkspaceLocator(cfg, track=track)
        self.learned = None
        if cfg.detector.kind == "learned":
            self.learned = _learned_detector(cfg, self.workspace, track)
        self.last_pose = None  # WorkspacePose of the last frame (workspace mode)
        self._labels = {o.name: i for i, o in enumerate(cfg.objects)}

    def reset(self) -> None:
        """Forget the filter's tracks and the cached workspace pose (a new, unrelated scene)."""
        self.filter.reset()
        self.last_pose = None
        self.measured.reset()
        if self.tracker is not None:
            self.tracker.reset()
        if self.workspace is not None:
            self.workspace.reset()
        if self.learned is not None:
            self.learned.reset()

    def measure(self, image_bgr: np.ndarray) -> list[Measurement]:
        """Detect and measure every configured object (no filter), best first."""
        if self.learned is not None:
            found = self.learned.measure(image_bgr)
            self.last_pose = self.learned.last_pose
            return sorted(found, key=lambda m: -m.confidence)
        cands = self.tracker.find(image_bgr) if self.tracker is not None else self.detector.find(image_bgr)
        if self.workspace is None:
            found = self.measured.measure(cands, None, self.detector.measure_camera)
        else:
            pose = self.workspace.locate(image_bgr)
            self.last_pose = pose
            if pose is None:
                return []
            found = self.measured.measure(cands, pose, lambda c: self.workspace.measure(c, pose))
        return sorted((m for m in found if m is not None), key=lambda m: -m.confidence)

    def process(self, frame: Frame) -> DetectionFrame:
        ms = self.measure(frame.image_bgr)
        cal = self.cfg.calibration
        obs = []
        for m in ms:
            pos = geometry.apply_calibration(m.position_m, cal)
            obs.append(Observation(label=m.label, position_m=pos, yaw_rad=m.yaw_rad,
                                   yaw_periodic=m.shape in ("box", "rod")))
        filtered = self.filter.update(frame.stamp_ns, obs)
        dets = []
        for m, f in zip(ms, filtered, strict=True):
            dets.append(Detection(label=m.label, position_m=f.position_m, yaw_rad=f.yaw_rad,
                                  confidence=m.confidence, settled=f.settled, pixel_box=m.pixel_box,
                                  width_m=m.width_m, height_m=getattr(m, "height_m", None),
                                  track_id=f.track_id))
        return DetectionFrame(cell_id=self.cfg.cell.id, camera_id=self.cfg.camera.id, seq=max(frame.seq, 0),
                              stamp_ns=frame.stamp_ns, frame_id=self.frame_id, source=frame.source,
                              detections=tuple(dets))

    # ------------------------------------------------------------------ overlay

    def annotate(self, image_bgr: np.ndarray, msg: DetectionFrame) -> np.ndarray:
        """A copy of the image with each detection's rotated box, centre, width axis and label."""
        out = image_bgr.copy()
        T_cam_ws = None
        if msg.frame_id == "workspace" and self.last_pose is not None:
            T_cam_ws = self.last_pose.T_camera_workspace
            for mid, uv in self.last_pose.marker_px.items():
                cv2.drawMarker(out, (int(round(uv[0])), int(round(uv[1]))), (255, 0, 0), cv2.MARKER_CROSS, 12, 2)
                cv2.putText(out, str(mid), (int(uv[0]) + 6, int(uv[1]) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                            (255, 0, 0), 1, cv2.LINE_AA)
        for d in msg.detections:
            colour = _COLOURS[self._labels.get(d.label, 0) % len(_COLOURS)]
            b = d.pixel_box
            box = cv2.boxPoints(((b.u, b.v), (b.w, b.h), b.angle_deg))
            cv2.polylines(out, [np.round(box).astype(np.int32)], True, colour, 2, cv2.LINE_AA)
            centre, tip = self._centre_and_axis(d, T_cam_ws, msg.frame_id)
            if centre is not None:
                c = (int(round(centre[0])), int(round(centre[1])))
                cv2.circle(out, c, 3, (255, 255, 255), -1, cv2.LINE_AA)
                if tip is not None:
                    cv2.arrowedLine(out, c, (int(round(tip[0])), int(round(tip[1]))), (255, 255, 255), 1,
                                    cv2.LINE_AA, tipLength=0.2)
            x, y, z = d.position_m
            text = f"{d.label} {x * 1000:.1f},{y * 1000:.1f},{z * 1000:.1f} mm {math.degrees(d.yaw_rad):.1f}deg"
            text += f" {d.confidence:.2f}" + (" settled" if d.settled else "")
            cv2.putText(out, text, (int(b.u - b.w / 2), int(b.v - max(b.w, b.h) / 2 - 8)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
        return out

    def _centre_and_axis(self, d: Detection, T_cam_ws, frame_id: str):
        try:
            spec = self.cfg.object(d.label)
        except KeyError:
            return (d.pixel_box.u, d.pixel_box.v), None
        p = np.array(d.position_m, float)
        axis = np.array([math.cos(d.yaw_rad), math.sin(d.yaw_rad), 0.0]) * spec.width_m * 0.75
        pts = np.stack([p, p + axis])
        if frame_id == "workspace":
            if T_cam_ws is None:
                return (d.pixel_box.u, d.pixel_box.v), None
            pts = pts @ T_cam_ws[:3, :3].T + T_cam_ws[:3, 3]
        if np.any(pts[:, 2] <= 0):
            return (d.pixel_box.u, d.pixel_box.v), None
        px = geometry.project_camera_points(pts, self.K, self.dist)
        return px[0], (px[1] if spec.resolved_shape in ("box", "rod") else None)


def _learned_detector(cfg: CellConfig, locator, track: bool = True):  # noqa: ANN202
    """`[detector] kind = "learned"`: the rotated-box network (its model checked here, at start)."""
    from agent.vision.learned.detector import LearnedDetector
    from schemas.errors import ConfigError

    if locator is None:
        raise ConfigError('[detector] kind = "learned" needs a [workspace] table (the markers)')
    return LearnedDetector(cfg, locator, track=track)
