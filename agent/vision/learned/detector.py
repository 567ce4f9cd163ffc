"""The learned detector, per frame: markers → rectification → network → decoding and rotated
NMS → edge refinement → pose in the workspace frame.

Built once per config (`LearnedDetector(cfg, locator)`): the model is loaded and checked there
(`agent.vision.learned.runner`), so a bad model is an error at start. The markers are found by
the pipeline's `agent.vision.workspace.WorkspaceLocator`; a frame without them has no detections
and the reason is logged (once per change, not per frame).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from agent.vision.learned import kernels
from agent.vision.learned.decode import Box, decode, nms
from agent.vision.learned.ends import EndsCheck, EndsModel
from agent.vision.learned.rectify import Rectifier, project_workspace
from agent.vision.learned.refine import EdgeSampler, Refined, refine
from agent.vision.learned.runner import OnnxModel
from schemas.config import CellConfig
from schemas.errors import ConfigError
from schemas.vision import PixelBox

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LearnedMeasurement:
    """One part found by the learned detector (fields as `agent.vision.detect.Measurement`, plus
    `height_m`: the footprint's width; `width_m` is its length, `yaw_rad` the long axis)."""

    label: str
    position_m: tuple[float, float, float]
    yaw_rad: float
    width_m: float
    height_m: float
    confidence: float
    pixel_box: PixelBox
    shape: str
    depth_m: float
    refined: bool


CHANGE_LEVEL = 4.0  # grey levels: a 5 x 5 mean of the rectified image's change above this is a change


def unchanged(a: np.ndarray, b: np.ndarray, level: float = CHANGE_LEVEL) -> bool:
    """Do two rectified images show the same scene? The largest 5 x 5 mean of the absolute change
    (any channel) is below `level` — sensor noise averages out, a part that moved or came does not."""
    if a.shape != b.shape:
        return False
    d = cv2.absdiff(a, b).max(axis=2)
    return float(cv2.blur(d, (5, 5)).max()) < level


class LearnedDetector:
    """`track=True` (a fixed camera): when the rectified workspace did not change since the frame
    last measured (`unchanged`), that frame's measurements are given back without running the
    network and the refinement again (`reused` counts them); any change measures afresh."""

    def __init__(self, cfg: CellConfig, locator, track: bool = True) -> None:  # noqa: ANN001 (a WorkspaceLocator)
        if cfg.workspace is None:
            raise ConfigError('[detector] kind = "learned" needs a [workspace] table (the markers)')
        if cfg.detector.model is None:
            raise ConfigError('[detector] kind = "learned" needs model = "<path to the .onnx file>"')
        self.cfg = cfg
        self.locator = locator
        self.model = OnnxModel.load(cfg.resolve_path(cfg.detector.model), cfg)
        self.ends: EndsCheck | None = None
        if cfg.detector.ends_model is not None:
            self.ends = EndsCheck(EndsModel.load(cfg.resolve_path(cfg.detector.ends_model), cfg))
        kernels.warm_up()  # the refinement's compiled loops: built (or read from their cache) now, not on a frame
        self.grid = self.model.grid
        self.rectifier = Rectifier(cfg, self.grid)
        self.K = cfg.camera.camera_matrix()
        self.dist = cfg.camera.dist_coeffs()
        self.specs = list(cfg.objects)
        self.last_pose = None
        self.last_boxes: list[Box] = []
        self.last_rectified: np.ndarray | None = None
        self._reason: str | None = None
        self.track = track
        self.reused = 0
        self._measured: tuple[np.ndarray, list[LearnedMeasurement]] | None = None

    def reset(self) -> None:
        """A new, unrelated scene: measure the next frame afresh."""
        self._measured = None

    def _say(self, reason: str | None) -> None:
        if reason != self._reason:
            if reason is None:
                log.info("learned detector: workspace markers found again")
            else:
                log.warning("learned detector: %s: frames have no detections until they are found", reason)
            self._reason = reason

    def measure(self, image_bgr: np.ndarray) -> list[LearnedMeasurement]:
        pose = self.locator.locate(image_bgr)
        self.last_pose = pose
        if pose is None:
            self._say("the workspace markers are not in view (fewer than 4 found)")
            self.last_boxes = []
            return []
        self._say(None)
        return self.measure_at(image_bgr, pose.T_camera_workspace)

    def measure_at(self, image_bgr: np.ndarray, T_camera_workspace: np.ndarray) -> list[LearnedMeasurement]:
        """Everything after the markers, for a known workspace pose."""
        det = self.cfg.detector
        rect = self.rectifier.rectify(image_bgr, T_camera_workspace)
        self.last_rectified = rect
        if self.track and self._measured is not None and unchanged(rect, self._measured[0]):
            self.reused += 1
            return list(self._measured[1])
        out = self.model.infer(rect)
        boxes = nms(decode(out, self.grid, self.model.stride, len(self.specs), det.min_score), det.nms_iou)
        self.last_boxes = boxes
        found = self.refine_boxes(image_bgr, T_camera_workspace, boxes)
        self._measured = (rect, found)
        return found

    def refine_boxes(self, image_bgr: np.ndarray, T_camera_workspace: np.ndarray, boxes: list[Box]
                     ) -> list[LearnedMeasurement]:
        sp = EdgeSampler(image_bgr, T_camera_workspace, self.K, self.dist)
        found = []
        for i, b in enumerate(boxes):
            spec = self.specs[b.class_index]
            others = tuple(boxes[:i] + boxes[i + 1:])
            r = refine(sp, b, spec, others)
            if self.ends is not None:
                r = self.ends.check(sp, r, spec, others)
            found.append(self._measurement(b, r, spec, sp, T_camera_workspace))
        return found

    def _measurement(self, b: Box, r: Refined, spec, sp: EdgeSampler, T_cw: np.ndarray) -> LearnedMeasurement:
        c, s = math.cos(r.yaw_rad), math.sin(r.yaw_rad)
        u = np.array([c, s]) * r.length_m / 2
        v = np.array([-s, c]) * r.width_m / 2
        p = np.array([r.x_m, r.y_m])
        corners = np.array([p + u + v, p - u + v, p - u - v, p + u - v])
        pts = np.column_stack([corners, np.full(4, r.z_m)])
        px = project_workspace(pts, T_cw, self.K, self.dist).astype(np.float32)
        (bu, bv), (bw, bh), ang = cv2.minAreaRect(px)
        depth = float((T_cw[:3, :3] @ np.array([r.x_m, r.y_m, r.z_m]) + T_cw[:3, 3])[2])
        shape = spec.resolved_shape
        return LearnedMeasurement(
            label=spec.name, position_m=(r.x_m, r.y_m, r.z_m), yaw_rad=0.0 if shape == "cylinder" else r.yaw_rad,
            width_m=r.length_m, height_m=r.width_m, confidence=float(min(max(b.score, 0.0), 1.0)),
            pixel_box=PixelBox(u=float(bu), v=float(bv), w=float(bw), h=float(bh), angle_deg=float(ang)),
            shape=shape, depth_m=depth, refined=r.refined)
