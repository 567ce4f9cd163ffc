"""Colour detector (pure: an image and the config in, candidates and camera-frame poses out).

Per configured object: BGR→HSV, the object's threshold ranges OR-ed (red wraps: two ranges),
erode/dilate, outer contours — first at 1/`coarse_step` resolution to find the blobs fast, then
again at full resolution in a small window around each blob. Every blob is a candidate (not only
the largest); the seeds' false-detection checks follow (aspect ratio against the configured object
— the square check of a cylinder —, the fit of the seen face's shape, `z_range_m`), and the
survivors are ordered by confidence.

Where accuracy is won (the seeds' bounding box is where it is lost):

- **Sub-pixel edges.** Every contour point is moved along its normal to where a 1-D profile of a
  linear colour signal (the pixel's projection on the object−background colour difference, which
  is linear in an anti-aliased pixel's coverage) crosses half-way between the inside and the
  outside plateau.
- **Lens distortion** is removed from these edge points (never from the whole image) before any
  measurement: all fits run in undistorted normalized coordinates.
- **Side walls.** Off the optical axis a puck's side wall shows beside its top face, on the side
  towards the principal point (the image of the table normal). Edge points whose outward normal
  faces that point may belong to the wall; a cylinder's face is fitted on the other points only (a
  circle fit on the clean arc), so the wall biases neither the centre nor the width. For a box seen
  by the pinhole model, the wall's outline is the bottom face, which the pinhole model maps back
  onto the top face by scaling about the principal point by (Z + thickness)/Z.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from agent.vision import geometry
from schemas.config import CellConfig, ObjectSpec
from schemas.frames import wrap_half_turn
from schemas.vision import PixelBox

log = logging.getLogger(__name__)

WALL_FACING_COS = 0.3  # edge points whose normal faces the wall direction beyond this are not "clean"
MIN_WALL_PX = 0.3  # predicted wall width below which every edge point counts as clean


@dataclass(frozen=True)
class Candidate:
    """A blob of one object's colour with its sub-pixel outline.

    `edge_px`/`normal_px`: outline points and outward unit normals in the (distorted) image;
    `edge_norm`/`normal_norm`: the same, undistorted, in normalized camera coordinates.
    """

    spec: ObjectSpec
    pixel_box: PixelBox
    area_px: float
    blob_aspect: float  # long/short side of the blob's rotated box
    edge_px: np.ndarray
    normal_px: np.ndarray
    edge_norm: np.ndarray
    normal_norm: np.ndarray


@dataclass(frozen=True)
class Measurement:
    """A candidate that passed the checks, with its pose in the measurement frame."""

    label: str
    position_m: tuple[float, float, float]
    yaw_rad: float
    width_m: float | None
    confidence: float
    pixel_box: PixelBox
    shape: str
    depth_m: float  # pinhole depth (m) implied by the measured size: the z_range_m check


class ColourDetector:
    """Finds candidates of every configured object. Kernels and thresholds are built once."""

    def __init__(self, cfg: CellConfig) -> None:
        self.cfg = cfg
        det = cfg.detector
        self.step = det.coarse_step
        self.kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (det.morph_kernel_px, det.morph_kernel_px))
        self.ranges = [
            (spec, [(np.array(r[:3], np.uint8), np.array(r[3:], np.uint8)) for r in spec.hsv])
            for spec in cfg.objects
        ]
        self.K = cfg.camera.camera_matrix()
        self.dist = cfg.camera.dist_coeffs()
        L = det.edge_profile_px
        self.offsets = np.arange(-L, L + 1e-9, 0.25)
        self.pad = int(math.ceil(L)) + 2 + self.step

    # ------------------------------------------------------------------ masks

    def _mask(self, hsv: np.ndarray, ranges) -> np.ndarray:
        mask = cv2.inRange(hsv, ranges[0][0], ranges[0][1])
        for lo, hi in ranges[1:]:
            mask |= cv2.inRange(hsv, lo, hi)
        det = self.cfg.detector
        if det.erode_iterations:
            mask = cv2.erode(mask, self.kernel, iterations=det.erode_iterations)
        if det.dilate_iterations:
            mask = cv2.dilate(mask, self.kernel, iterations=det.dilate_iterations)
        return mask

    def find(self, image_bgr: np.ndarray) -> list[Candidate]:
        """All candidates of all objects in a BGR image as captured (distorted)."""
        out = []
        for k, roi in self.blobs(image_bgr):
            cand = self.refine(image_bgr, roi, k)
            if cand is not None:
                out.append(cand)
        return out

    def blobs(self, image_bgr: np.ndarray) -> list[tuple[int, tuple[int, int, int, int]]]:
        """The full search: (object index, refinement window x0, y0, x1, y1) of every blob large
        enough, found at 1/`coarse_step` resolution."""
        H, W = image_bgr.shape[:2]
        s = self.step
        small = image_bgr if s == 1 else cv2.resize(image_bgr, (W // s, H // s), interpolation=cv2.INTER_NEAREST)
        hsv_small = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
        min_area = self.cfg.detector.min_area_px
        out = []
        for k, (_, ranges) in enumerate(self.ranges):
            mask = self._mask(hsv_small, ranges)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            for c in contours:
                if cv2.contourArea(c) * s * s < min_area * 0.5:
                    continue
                x, y, w, h = cv2.boundingRect(c)
                out.append((k, (max(x * s - self.pad, 0), max(y * s - self.pad, 0),
                                min((x + w) * s + self.pad, W), min((y + h) * s + self.pad, H))))
        return out

    def refine(self, image_bgr: np.ndarray, roi: tuple[int, int, int, int], k: int) -> Candidate | None:
        """The candidate of object `k` in a refinement window (its sub-pixel outline), or None."""
        spec, ranges = self.ranges[k]
        return self._refine(image_bgr, roi, spec, ranges)

    # ------------------------------------------------------------------ sub-pixel outline

    def _refine(self, image_bgr: np.ndarray, roi, spec: ObjectSpec, ranges) -> Candidate | None:
        x0, y0, x1, y1 = roi
        patch = image_bgr[y0:y1, x0:x1]
        mask = self._mask(cv2.cvtColor(patch, cv2.COLOR_BGR2HSV), ranges)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return None
        c = max(contours, key=cv2.contourArea)
        area = float(cv2.contourArea(c))
        if area < self.cfg.detector.min_area_px or len(c) < 16:
            return None
        (bu, bv), (bw, bh), bang = cv2.minAreaRect(c)
        box = PixelBox(u=bu + x0, v=bv + y0, w=bw, h=bh, angle_deg=bang)
        aspect = max(bw, bh) / max(min(bw, bh), 1e-6)
        # touching the image border: the outline is cut, the pose would be wrong
        Hh, Ww = image_bgr.shape[:2]
        bx, by, bw_i, bh_i = cv2.boundingRect(c)
        if bx + x0 <= 1 or by + y0 <= 1 or bx + x0 + bw_i >= Ww - 1 or by + y0 + bh_i >= Hh - 1:
            return None

        # the linear colour signal: 0 on the background, 1 on the object
        inner = cv2.erode(mask, self.kernel, iterations=2)
        outer = cv2.dilate(mask, self.kernel, iterations=3)
        if cv2.countNonZero(inner) < 4 or cv2.countNonZero(outer) > outer.size - 4:
            return None
        obj = np.array(cv2.mean(patch, mask=inner)[:3])
        bg = np.array(cv2.mean(patch, mask=cv2.bitwise_not(outer))[:3])
        diff = obj - bg
        n2 = float(diff @ diff)
        if n2 < 100.0:  # < 10 levels of colour difference: no usable edge
            return None
        d = diff / n2
        m = np.array([[d[0], d[1], d[2], -float(bg @ d)]], np.float32)
        signal = cv2.transform(patch.astype(np.float32), m)

        pts = c.reshape(-1, 2).astype(np.float64)
        k = 2
        tang = np.roll(pts, -k, axis=0) - np.roll(pts, k, axis=0)
        nrm = np.column_stack([tang[:, 1], -tang[:, 0]])
        nn = np.hypot(nrm[:, 0], nrm[:, 1])
        good = nn > 0
        pts, nrm = pts[good], nrm[good] / nn[good, None]
        if _bilinear(signal, pts + 2 * nrm).mean() > _bilinear(signal, pts - 2 * nrm).mean():
            nrm = -nrm  # make the normals point outwards
        t = self.offsets
        samples = pts[:, None, :] + t[None, :, None] * nrm[:, None, :]
        prof = _bilinear(signal, samples.reshape(-1, 2)).reshape(len(pts), len(t))
        n_plateau = max(int(round(1.0 / 0.25)), 2)
        inside = prof[:, :n_plateau].mean(axis=1)
        outside = prof[:, -n_plateau:].mean(axis=1)
        contrast = inside - outside
        level = (inside + outside) / 2
        sgn = prof - level[:, None]
        cross = (sgn[:, :-1] >= 0) & (sgn[:, 1:] < 0)
        # the crossing nearest the contour point
        mid_t = (t[:-1] + t[1:]) / 2
        score = np.where(cross, np.abs(mid_t)[None, :], np.inf)
        j = np.argmin(score, axis=1)
        ok = np.isfinite(score[np.arange(len(j)), j]) & (contrast > 0.25)
        if ok.sum() < 12:
            return None
        rows = np.nonzero(ok)[0]
        j = j[ok]
        s0, s1 = sgn[rows, j], sgn[rows, j + 1]
        tc = t[j] + s0 / (s0 - s1) * (t[1] - t[0])
        edge = pts[rows] + tc[:, None] * nrm[rows] + np.array([x0, y0], float)
        # normals again, from the sub-pixel outline (the pixel contour's are quantized to ~27°)
        k = 3
        tang = np.roll(edge, -k, axis=0) - np.roll(edge, k, axis=0)
        normal = np.column_stack([tang[:, 1], -tang[:, 0]])
        normal /= np.maximum(np.hypot(normal[:, 0], normal[:, 1]), 1e-12)[:, None]
        flip = np.einsum("ij,ij->i", normal, nrm[rows]) < 0
        normal[flip] = -normal[flip]
        en = geometry.undistort_normalized(edge, self.K, self.dist)
        en2 = geometry.undistort_normalized(edge + 0.5 * normal, self.K, self.dist)
        nn_norm = en2 - en
        nn_norm /= np.maximum(np.hypot(nn_norm[:, 0], nn_norm[:, 1]), 1e-15)[:, None]
        return Candidate(spec=spec, pixel_box=box, area_px=area, blob_aspect=aspect, edge_px=edge,
                         normal_px=normal, edge_norm=en, normal_norm=nn_norm)

    # ------------------------------------------------------------------ camera-frame pose

    def measure_camera(self, cand: Candidate) -> Measurement | None:
        """Pinhole pose of a candidate in the camera frame (the face assumed parallel to the image
        plane, as in seed 000), or None when a false-detection check rejects it."""
        spec = cand.spec
        det = self.cfg.detector
        fx = self.K[0, 0]
        P, Nn = cand.edge_norm, cand.normal_norm
        t_m = spec.thickness_m
        w_long, w_short = max(spec.width_m, spec.height_m), min(spec.width_m, spec.height_m)
        expected_aspect = w_long / w_short
        r_from_pp = np.hypot(P[:, 0], P[:, 1])
        towards_pp = -P / np.maximum(r_from_pp, 1e-12)[:, None]
        facing = np.einsum("ij,ij->i", Nn, towards_pp)
        # rough depth from the blob's short side, for the side-wall prediction
        z0 = fx * w_short / max(min(cand.pixel_box.w, cand.pixel_box.h), 1.0)
        wall_px = float(r_from_pp.mean() * t_m / (z0 + t_m) * fx)
        clean = facing < -WALL_FACING_COS if wall_px > MIN_WALL_PX else np.ones(len(P), bool)

        # the seeds' aspect check, allowing for the predicted side wall
        short_px = w_short * fx / z0
        allowed = (expected_aspect + wall_px / short_px) * (1 + det.max_aspect_error)
        if cand.blob_aspect > allowed or cand.blob_aspect < expected_aspect * (1 - det.max_aspect_error):
            log.debug("%s: rejected, blob aspect %.2f (expected %.2f)", spec.name, cand.blob_aspect, expected_aspect)
            return None

        if spec.resolved_shape == "cylinder":
            fit = geometry.fit_circle(P[clean])
            if fit is None or fit.r <= 0:
                return None
            # one robust pass: drop outline points far off the circle (wall outline, specks)
            res = np.abs(np.hypot(P[:, 0] - fit.cx, P[:, 1] - fit.cy) - fit.r)
            keep = clean & (res < max(3 * fit.rms, 0.3 / fx))
            if keep.sum() >= 12 and keep.sum() < clean.sum():
                fit = geometry.fit_circle(P[keep]) or fit
            z = spec.width_m / (2 * fit.r)
            x, y = fit.cx * z, fit.cy * z
            rms_px = fit.rms * fx
            yaw = 0.0
            aspect_err = max(0.0, cand.blob_aspect - (1 + wall_px / short_px)) / expected_aspect
            n_used = fit.n
            u_px, v_px = self.K[0, 2] + fx * fit.cx, self.K[1, 2] + self.K[1, 1] * fit.cy
            expected_n = math.pi * 2 * fit.r * fx * 0.35
        else:
            hint = math.radians(cand.pixel_box.angle_deg) + (0.0 if cand.pixel_box.w >= cand.pixel_box.h else math.pi / 2)
            z = z0
            rect = None
            contaminated = facing > WALL_FACING_COS if wall_px > MIN_WALL_PX else np.zeros(len(P), bool)
            for _ in range(3):
                Pc = P.copy()
                Pc[contaminated] *= (z + t_m) / z  # the wall's outline is the bottom face
                rect = geometry.fit_rectangle(Pc, Nn, np.ones(len(P), bool), theta_hint=hint)
                if rect is None or rect.len_u is None or rect.len_v is None:
                    return None
                lu, lv = max(rect.len_u, rect.len_v), min(rect.len_u, rect.len_v)
                z = (w_long + w_short) / (lu + lv)
            if rect.len_u < rect.len_v:  # u should be the long axis
                theta_long = rect.theta + math.pi / 2
            else:
                theta_long = rect.theta
            theta_width = theta_long if spec.width_m >= spec.height_m else theta_long + math.pi / 2
            yaw = wrap_half_turn(theta_width)
            x, y = rect.cx * z, rect.cy * z
            rms_px = rect.rms * fx
            measured_aspect = lu / lv
            aspect_err = abs(measured_aspect - expected_aspect) / expected_aspect
            n_used = rect.n
            u_px, v_px = self.K[0, 2] + fx * rect.cx, self.K[1, 2] + self.K[1, 1] * rect.cy
            expected_n = (lu + lv) * fx * 0.8
        if z <= 0 or not math.isfinite(z):
            return None
        if rms_px > det.max_fit_rms_px:
            log.debug("%s: rejected, shape fit rms %.2f px", spec.name, rms_px)
            return None
        if aspect_err > det.max_aspect_error:
            log.debug("%s: rejected, aspect error %.2f", spec.name, aspect_err)
            return None
        if spec.z_range_m is not None and not spec.z_range_m[0] <= z <= spec.z_range_m[1]:
            log.debug("%s: rejected, pinhole Z %.3f m outside z_range_m %s", spec.name, z, spec.z_range_m)
            return None
        conf = confidence(aspect_err, det.max_aspect_error, rms_px, det.max_fit_rms_px, n_used, expected_n)
        if conf < det.min_confidence:
            return None
        box = cand.pixel_box
        return Measurement(label=spec.name, position_m=(float(x), float(y), float(z)), yaw_rad=float(yaw),
                           width_m=float(spec.width_m), confidence=conf,
                           pixel_box=PixelBox(u=box.u, v=box.v, w=box.w, h=box.h, angle_deg=box.angle_deg),
                           shape=spec.resolved_shape, depth_m=float(z)) if math.isfinite(u_px + v_px) else None


def confidence(aspect_err: float, aspect_tol: float, rms_px: float, rms_tol: float, n_used: int,
               expected_n: float) -> float:
    """0..1: how well the blob matches the configured object (aspect, shape fit, support)."""
    q_aspect = max(0.0, 1.0 - aspect_err / aspect_tol)
    q_fit = max(0.0, 1.0 - rms_px / rms_tol)
    q_support = min(1.0, n_used / max(expected_n, 1.0))
    return float((q_aspect * q_fit * q_support) ** (1 / 3))


def _bilinear(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of a 2-D float image at (N, 2) points (x, y); clamped at the border."""
    h, w = img.shape
    x = np.clip(pts[:, 0], 0.0, w - 1.000001)
    y = np.clip(pts[:, 1], 0.0, h - 1.000001)
    ix, iy = x.astype(np.intp), y.astype(np.intp)
    ax, ay = x - ix, y - iy
    v00, v01 = img[iy, ix], img[iy, ix + 1]
    v10, v11 = img[iy + 1, ix], img[iy + 1, ix + 1]
    return (v00 * (1 - ax) + v01 * ax) * (1 - ay) + (v10 * (1 - ax) + v11 * ax) * ay
