"""The ArUco workspace (seed 001): the marker plane as the measurement frame.

`WorkspaceLocator.locate(image)` finds the configured markers (cv2.aruco.ArucoDetector, sub-pixel
corners; tracked between frames of the fixed camera, see `agent.vision.tracking`), takes each
marker's centre as the intersection of its undistorted diagonals (the exact image of the centre
under perspective, unlike the mean of the corners), fits the homography from
the marker centres (workspace metres) to the image (four or more markers; RANSAC when five or more
are found, so one bad or missing marker of five is tolerated) and recovers the camera pose from it
(decomposition, then refinement by `cv2.solvePnP`).

`measure(candidate, pose)` maps the object's sub-pixel outline through that pose onto the plane
z = `surface_offset_m` — the plane of the seen face, so the parallax of a face raised above the
markers is corrected by intersecting each pixel's ray with the right plane — and fits the face
there, in metres: a circle for a cylinder, a rectangle of the configured size for a box (its
orientation from all its edges: the yaw of the rotated box). Side walls are handled as in
`agent.vision.detect`, with the foot of the camera on the plane in place of the principal point.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from agent.vision import geometry
from agent.vision.detect import MIN_WALL_PX, WALL_FACING_COS, Candidate, Measurement, confidence
from agent.vision.tracking import grow, patch_changed
from schemas.config import CellConfig
from schemas.frames import wrap_half_turn

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WorkspacePose:
    """Where the workspace is: `T_camera_workspace` maps workspace points into the camera frame;
    `H_norm_workspace` maps workspace (x, y, 1) on z = 0 to undistorted normalized image points."""

    T_camera_workspace: np.ndarray
    H_norm_workspace: np.ndarray
    marker_px: dict[int, tuple[float, float]] = field(default_factory=dict)  # detected centres (image)
    reprojection_rms_px: float = 0.0

    @property
    def T_workspace_camera(self) -> np.ndarray:
        return np.linalg.inv(self.T_camera_workspace)


@dataclass
class MarkerStats:
    full_searches: int = 0
    refound: int = 0  # frames where a changed marker was re-detected near its last position
    reused: int = 0  # frames where no marker changed: the last pose


def _line_intersection(a0, a1, b0, b1) -> np.ndarray:
    la = np.cross([*a0, 1.0], [*a1, 1.0])
    lb = np.cross([*b0, 1.0], [*b1, 1.0])
    p = np.cross(la, lb)
    return p[:2] / p[2]


def pose_from_homography(H: np.ndarray) -> np.ndarray:
    """Camera pose T_camera_plane from a plane->normalized-image homography (K = I)."""
    h1, h2, h3 = H[:, 0], H[:, 1], H[:, 2]
    lam = 2.0 / (np.linalg.norm(h1) + np.linalg.norm(h2))
    if (lam * h3)[2] < 0:
        lam = -lam
    r1, r2, t = lam * h1, lam * h2, lam * h3
    R = np.column_stack([r1, r2, np.cross(r1, r2)])
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


class WorkspaceLocator:
    def __init__(self, cfg: CellConfig, track: bool = True) -> None:
        if cfg.workspace is None:
            raise ValueError("WorkspaceLocator needs a [workspace] table")
        self.cfg = cfg
        self.ws = cfg.workspace
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.ws.aruco_dict))
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 4
        params.cornerRefinementMinAccuracy = 0.01
        params.cornerRefinementMaxIterations = 50
        # How much darker than its neighbourhood a pixel must be to start a marker's contour (OpenCV's
        # default 7 grey levels). At 7, a marker seen small and skewed in a corner of the view was
        # sometimes not a candidate at all (its black square split into pieces): 7 of 2000 rendered
        # scenes lost one of the four markers, so every part in them. At 15: none, and no false id
        # (at 12: 1; 20: none). Only the candidates change: the bits and corners are read as before.
        params.adaptiveThreshConstant = 15
        # A candidate's bits are read from it warped to this many pixels per cell (OpenCV's default 4),
        # each cell's 13 % margin left out. At 4, an image blurred more than the family's 1 px read
        # marker 0's bits wrong: of 2000 rendered bin scenes blurred by a further sigma of 1.5 px,
        # 27 lost it (and so every part); at 8, none, and none of 100 at 2.0 px (31 at 4). The same
        # 2000 unblurred scenes: no scene lost, no false id, the corners to the bit (they are found
        # before the bits are read).
        params.perspectiveRemovePixelPerCell = 8
        self.detector = cv2.aruco.ArucoDetector(dictionary, params)
        self.plane_xy = {m.id: (m.x_m, m.y_m) for m in self.ws.markers}
        self.K = cfg.camera.camera_matrix()
        self.dist = cfg.camera.dist_coeffs()
        self.fx = float(self.K[0, 0])
        self.track = track  # False: a full search on every frame
        self.stats = MarkerStats()
        self.reset()

    def reset(self) -> None:
        """Forget the tracked markers (a new, unrelated scene): the next frame is a full search."""
        self._tracks: dict[int, tuple[tuple[int, int, int, int], np.ndarray, np.ndarray]] = {}
        self._last: WorkspacePose | None = None
        self._shape: tuple[int, ...] | None = None

    # ------------------------------------------------------------------ markers

    def locate(self, image_bgr: np.ndarray) -> WorkspacePose | None:
        """The workspace pose from the markers in this image, or None with fewer than four.

        The markers are tracked (`agent.vision.tracking`): when none of their patches changed, the
        last pose is given back (the same object); a changed marker is re-detected near its last
        position; the full-image search runs on the first frame and whenever a marker is lost."""
        if self.track and self._last is not None and image_bgr.shape == self._shape:
            markers = self._tracked(image_bgr)
            if markers is None:
                self.stats.reused += 1
                return self._last
            if markers:
                self.stats.refound += 1
                return self._remember(image_bgr, markers)
            log.debug("workspace: a tracked marker is lost: full search")
        self.stats.full_searches += 1
        return self._remember(image_bgr, self._detect(image_bgr))

    def _detect(self, image: np.ndarray) -> dict[int, np.ndarray]:
        """Every configured marker in the image: id -> its 4 corners (px), in detection order."""
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _ = self.detector.detectMarkers(gray)
        out: dict[int, np.ndarray] = {}
        if ids is None:
            return out
        for c, i in zip(corners, ids.ravel(), strict=True):
            i = int(i)
            if i in self.plane_xy and i not in out:
                out[i] = c.reshape(4, 2).astype(np.float64)
        return out

    def _tracked(self, image: np.ndarray) -> dict[int, np.ndarray] | None:
        """None: no marker changed. Else the markers with the changed ones re-detected near their
        last position ({} when one of them is lost there)."""
        changed = [i for i, (roi, ref, _) in self._tracks.items()
                   if patch_changed(image[roi[1]:roi[3], roi[0]:roi[2]], ref)]
        if not changed:
            return None
        H, W = image.shape[:2]
        out = {i: c4 for i, (_, _, c4) in self._tracks.items()}
        for i in changed:
            roi, _, c4 = self._tracks[i]
            side = int(np.ceil(np.ptp(c4, axis=0).max()))
            x0, y0, x1, y1 = grow(roi, side, W, H)
            found = self._detect(image[y0:y1, x0:x1])
            if i not in found:
                return {}
            out[i] = found[i] + np.array([x0, y0], float)
        return out

    def _remember(self, image: np.ndarray, markers: dict[int, np.ndarray]) -> WorkspacePose | None:
        pose = self._pose(markers)
        self._last, self._shape, self._tracks = pose, image.shape, {}
        if pose is None:
            return None
        H, W = image.shape[:2]
        for i, c4 in markers.items():
            lo, hi = c4.min(axis=0), c4.max(axis=0)
            pad = int(np.ceil(0.25 * (hi - lo).max())) + 2  # the white border around the code
            roi = grow((int(lo[0]), int(lo[1]), int(np.ceil(hi[0])) + 1, int(np.ceil(hi[1])) + 1), pad, W, H)
            self._tracks[i] = (roi, image[roi[1]:roi[3], roi[0]:roi[2]].copy(), c4)
        return pose

    def _pose(self, markers: dict[int, np.ndarray]) -> WorkspacePose | None:
        if not markers:
            log.debug("workspace: no markers found")
            return None
        plane, img, px = [], [], {}
        for i, c4 in markers.items():
            n4 = geometry.undistort_normalized(c4, self.K, self.dist)
            centre = _line_intersection(n4[0], n4[2], n4[1], n4[3])
            plane.append(self.plane_xy[i])
            img.append(centre)
            px[i] = tuple(float(v) for v in _line_intersection(c4[0], c4[2], c4[1], c4[3]))
        if len(plane) < 4:
            log.debug("workspace: %d of %d markers found, need 4", len(plane), len(self.plane_xy))
            return None
        plane_a = np.array(plane, float)
        img_a = np.array(img, float)
        if len(plane) >= 5:
            H, inl = cv2.findHomography(plane_a, img_a, cv2.RANSAC, 2.0 / self.fx)
            inl = inl.ravel().astype(bool) if inl is not None else np.ones(len(plane), bool)
        else:
            H, _ = cv2.findHomography(plane_a, img_a, 0)
            inl = np.ones(len(plane), bool)
        if H is None or inl.sum() < 4:
            return None
        T = pose_from_homography(H)
        obj = np.column_stack([plane_a[inl], np.zeros(int(inl.sum()))])
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        ok, rvec, tvec = cv2.solvePnP(obj, img_a[inl], np.eye(3), None, rvec, T[:3, 3].copy(),
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        if ok:
            T[:3, :3] = cv2.Rodrigues(rvec)[0]
            T[:3, 3] = tvec.ravel()
        proj = (T[:3, :3] @ obj.T).T + T[:3, 3]
        res = proj[:, :2] / proj[:, 2:3] - img_a[inl]
        rms = float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))) * self.fx
        return WorkspacePose(T_camera_workspace=T, H_norm_workspace=H / H[2, 2], marker_px=px,
                             reprojection_rms_px=rms)

    # ------------------------------------------------------------------ objects

    def to_plane(self, pts_norm: np.ndarray, pose: WorkspacePose, z_m: float) -> np.ndarray:
        """Undistorted normalized image points (N, 2) -> workspace (x, y) on the plane z = z_m."""
        T_wc = pose.T_workspace_camera
        R, C = T_wc[:3, :3], T_wc[:3, 3]
        d = np.column_stack([pts_norm, np.ones(len(pts_norm))]) @ R.T
        lam = (z_m - C[2]) / d[:, 2]
        return C[:2] + lam[:, None] * d[:, :2]

    def measure(self, cand: Candidate, pose: WorkspacePose) -> Measurement | None:
        """The candidate's seen face in the workspace frame, or None when a check rejects it."""
        spec = cand.spec
        det = self.cfg.detector
        s = self.ws.surface_offset_m
        T_wc = pose.T_workspace_camera
        C = T_wc[:3, 3]
        h = C[2] - s
        if h <= 0:
            return None
        P = self.to_plane(cand.edge_norm, pose, s)
        eps = 0.5 / self.fx
        P2 = self.to_plane(cand.edge_norm + eps * cand.normal_norm, pose, s)
        Nn = P2 - P
        Nn /= np.maximum(np.hypot(Nn[:, 0], Nn[:, 1]), 1e-15)[:, None]
        foot = C[:2]
        to_foot = foot - P
        r_foot = np.hypot(to_foot[:, 0], to_foot[:, 1])
        facing = np.einsum("ij,ij->i", Nn, to_foot / np.maximum(r_foot, 1e-12)[:, None])
        t_m = spec.thickness_m
        centre0 = P.mean(axis=0)
        p_cam0 = pose.T_camera_workspace[:3, :3] @ np.array([*centre0, s]) + pose.T_camera_workspace[:3, 3]
        px_per_m = self.fx / max(p_cam0[2], 1e-6)
        wall_px = float(np.mean(r_foot) * t_m / (h + t_m) * px_per_m)
        walls = wall_px > MIN_WALL_PX
        # a cylinder keeps the rim facing away from the wall (its tangent lines face sideways);
        # a box keeps every edge not facing the wall (an edge parallel to it stays on its line)
        if spec.resolved_shape == "cylinder":
            clean = facing < -WALL_FACING_COS if walls else np.ones(len(P), bool)
        else:
            clean = facing < WALL_FACING_COS if walls else np.ones(len(P), bool)
        w_long, w_short = max(spec.width_m, spec.height_m), min(spec.width_m, spec.height_m)
        expected_aspect = w_long / w_short

        if spec.resolved_shape == "cylinder":
            fit = geometry.fit_circle(P[clean])
            if fit is None:
                return None
            res = np.abs(np.hypot(P[:, 0] - fit.cx, P[:, 1] - fit.cy) - fit.r)
            keep = clean & (res < max(3 * fit.rms, 0.3 / px_per_m))
            if 12 <= keep.sum() < clean.sum():
                fit = geometry.fit_circle(P[keep]) or fit
            cx, cy, yaw = fit.cx, fit.cy, 0.0
            width_meas = 2 * fit.r
            aspect_err = 0.0
            rms_m, n_used = fit.rms, fit.n
            expected_n = math.pi * spec.width_m * px_per_m * 0.35
            size_ratio = spec.width_m / width_meas
        else:
            cov = np.cov((P - centre0).T)
            evals, evecs = np.linalg.eigh(cov)
            hint = math.atan2(evecs[1, 1], evecs[0, 1])  # the blob's long axis
            rect = geometry.fit_rectangle(P, Nn, clean, theta_hint=hint, half_u=w_long / 2, half_v=w_short / 2)
            if rect is None:
                return None
            cx, cy = rect.cx, rect.cy
            theta_width = rect.theta if spec.width_m >= spec.height_m else rect.theta + math.pi / 2
            yaw = wrap_half_turn(theta_width)
            if rect.len_u is not None and rect.len_v is not None:
                aspect_err = abs(rect.len_u / rect.len_v - expected_aspect) / expected_aspect
                size_ratio = (w_long + w_short) / (rect.len_u + rect.len_v)
            elif rect.len_u is not None:
                aspect_err, size_ratio = 0.0, w_long / rect.len_u
            elif rect.len_v is not None:
                aspect_err, size_ratio = 0.0, w_short / rect.len_v
            else:
                aspect_err, size_ratio = 0.0, 1.0
            lengths = {"u": rect.len_u, "v": rect.len_v}
            width_meas = lengths["u" if spec.width_m >= spec.height_m else "v"]
            rms_m, n_used = rect.rms, rect.n
            expected_n = (w_long + w_short) * px_per_m * 0.8
        p_cam = pose.T_camera_workspace[:3, :3] @ np.array([cx, cy, s]) + pose.T_camera_workspace[:3, 3]
        depth = float(p_cam[2] * size_ratio)  # the pinhole depth the measured size implies
        rms_px = rms_m * self.fx / max(p_cam[2], 1e-6)
        if rms_px > det.max_fit_rms_px or aspect_err > det.max_aspect_error:
            log.debug("%s: rejected, fit rms %.2f px, aspect error %.2f", spec.name, rms_px, aspect_err)
            return None
        if abs(size_ratio - 1.0) > det.max_aspect_error:
            log.debug("%s: rejected, measured size off by a factor %.2f", spec.name, 1 / size_ratio)
            return None
        if spec.z_range_m is not None and not spec.z_range_m[0] <= depth <= spec.z_range_m[1]:
            log.debug("%s: rejected, depth %.3f m outside z_range_m", spec.name, depth)
            return None
        conf = confidence(aspect_err, det.max_aspect_error, rms_px, det.max_fit_rms_px, n_used, expected_n)
        if conf < det.min_confidence:
            return None
        return Measurement(label=spec.name, position_m=(float(cx), float(cy), float(s)), yaw_rad=float(yaw),
                           width_m=None if width_meas is None else float(width_meas), confidence=conf,
                           pixel_box=cand.pixel_box, shape=spec.resolved_shape, depth_m=depth)
