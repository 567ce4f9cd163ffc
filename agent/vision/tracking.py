"""Tracking for a fixed camera: what did not change since the last frame is not measured again.

The camera of a cell does not move and a delivered part lies still, so consecutive frames differ
by sensor noise only, most of the time. Both searches of the HSV pipeline are tracked:

- **Blobs** (`BlobTracker`, the colour detector's candidates). After a full search
  (`ColourDetector.blobs` + `refine`, exactly today's detector) each blob keeps its refinement
  window and the image patch in it. On the next frame:
  1. the whole image, sampled every `CELL_PX` pixels, is compared with the reference of the last
     search *outside* the tracked windows: more than `MAX_CHANGED_PX` samples off by more than
     `PIXEL_TOL` (a new part, a part gone, a part moved far, the light) mean a full search;
  2. each tracked window whose patch has changed (more than `MAX_CHANGED_PX` pixel channels off
     by more than `PIXEL_TOL` levels — sensor noise of σ ≤ 3 levels stays well inside) is searched
     again in that window grown by `MOTION_PX`: exactly one blob, clear of the grown window's
     edge, is refined again (the part moved a little); none, several, or one cut by the edge is a
     lost track, and a lost track means a full search, this frame;
  3. an unchanged window gives back the *same* candidate object, so the pipeline reuses its
     measurement (`MeasurementCache`).
  A shift of a part's edge below about 0.15 px changes no pixel by `PIXEL_TOL`: such a creep is
  re-measured once it adds up (the reference is the patch of the last refinement, not the last
  frame).
- **ArUco markers** (`agent.vision.workspace.WorkspaceLocator`): each marker's patch is compared
  the same way; unchanged markers keep their corners, a changed one is re-detected in a window
  around its last position, and the full-image search runs only when one is lost.

`reset()` (a new, unrelated scene) forgets everything: the next frame is a full search.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from agent.vision.detect import Candidate, ColourDetector

log = logging.getLogger(__name__)

PIXEL_TOL = 24  # levels: a pixel channel this far off its reference has changed (σ ≤ 3 noise: > 5.6 σ of a difference)
MAX_CHANGED_PX = 3  # pixel channels allowed past PIXEL_TOL in an unchanged patch
CELL_PX = 4  # the whole-image check samples every 4th pixel of every 4th row (a part covers dozens)
MOTION_PX = 8  # a tracked blob is searched for again this far around its window


Roi = tuple[int, int, int, int]  # x0, y0, x1, y1


def patch_changed(patch: np.ndarray, ref: np.ndarray, tol: int = PIXEL_TOL, max_px: int = MAX_CHANGED_PX) -> bool:
    """True when more than `max_px` pixel channels of `patch` differ from `ref` by more than `tol`."""
    if patch.shape != ref.shape:
        return True
    d = cv2.absdiff(patch, ref)
    return int(np.count_nonzero(d > tol)) > max_px


def grow(roi: Roi, by_px: int, width: int, height: int) -> Roi:
    x0, y0, x1, y1 = roi
    return max(x0 - by_px, 0), max(y0 - by_px, 0), min(x1 + by_px, width), min(y1 + by_px, height)


@dataclass
class _Track:
    k: int  # object index in the detector
    roi: Roi  # the refinement window
    ref: np.ndarray  # the image in it when last refined
    cand: Candidate | None  # what the refinement made of it (None: a blob that is no candidate)


@dataclass
class TrackStats:
    frames: int = 0
    full_searches: int = 0
    refined: int = 0  # tracked blobs refined again (they moved)
    reused: int = 0  # tracked blobs unchanged


class BlobTracker:
    """`find(image)` with the contract of `ColourDetector.find` (every candidate, same order as a
    full search), tracked between frames; see the module docstring."""

    def __init__(self, detector: ColourDetector) -> None:
        self.detector = detector
        self.stats = TrackStats()
        self.reset()

    def reset(self) -> None:
        self._tracks: list[_Track] = []
        self._ref_cells: np.ndarray | None = None
        self._shape: tuple[int, ...] | None = None

    # ------------------------------------------------------------------ public

    def find(self, image_bgr: np.ndarray) -> list[Candidate]:
        self.stats.frames += 1
        cells = _cells(image_bgr)
        if self._ref_cells is None or image_bgr.shape != self._shape or self._changed_outside(cells, image_bgr):
            return self._full(image_bgr, cells)
        H, W = image_bgr.shape[:2]
        moved = False
        for t in self._tracks:
            x0, y0, x1, y1 = t.roi
            if not patch_changed(image_bgr[y0:y1, x0:x1], t.ref):
                self.stats.reused += 1
                continue
            roi = self._refind(image_bgr, t, W, H)
            if roi is None:
                log.debug("blob track of %s lost: full search", self.detector.ranges[t.k][0].name)
                return self._full(image_bgr, cells)
            self.stats.refined += 1
            moved = True
            x0, y0, x1, y1 = roi
            t.roi, t.ref = roi, image_bgr[y0:y1, x0:x1].copy()
            t.cand = self.detector.refine(image_bgr, roi, t.k)
        if moved:
            self._ref_cells = cells  # outside the windows nothing changed: this frame is the reference now
            self._mask = self._window_cells(W, H)
        return [t.cand for t in self._tracks if t.cand is not None]

    # ------------------------------------------------------------------ inside

    def _full(self, image_bgr: np.ndarray, cells: np.ndarray) -> list[Candidate]:
        self.stats.full_searches += 1
        H, W = image_bgr.shape[:2]
        self._tracks = []
        for k, roi in self.detector.blobs(image_bgr):
            x0, y0, x1, y1 = roi
            self._tracks.append(_Track(k, roi, image_bgr[y0:y1, x0:x1].copy(), self.detector.refine(image_bgr, roi, k)))
        self._ref_cells, self._shape = cells, image_bgr.shape
        self._mask = self._window_cells(W, H)
        return [t.cand for t in self._tracks if t.cand is not None]

    def _window_cells(self, W: int, H: int) -> np.ndarray:
        """255 on the samples outside the tracked windows (grown by MOTION_PX), 0 inside: the
        whole-image check looks outside only (the windows are checked one by one)."""
        outside = np.full(self._ref_cells.shape, 255, np.uint8)
        for t in self._tracks:
            x0, y0, x1, y1 = grow(t.roi, MOTION_PX, W, H)
            outside[y0 // CELL_PX:-(-y1 // CELL_PX), x0 // CELL_PX:-(-x1 // CELL_PX)] = 0
        return outside

    def _changed_outside(self, cells: np.ndarray, image_bgr: np.ndarray) -> bool:
        d = cv2.bitwise_and(cv2.absdiff(cells, self._ref_cells), self._mask)
        _, over = cv2.threshold(d, PIXEL_TOL, 255, cv2.THRESH_BINARY)
        return cv2.countNonZero(over.reshape(over.shape[0], -1)) > MAX_CHANGED_PX

    def _refind(self, image_bgr: np.ndarray, t: _Track, W: int, H: int) -> Roi | None:
        """The new refinement window of a tracked blob that changed, or None when it is lost."""
        det = self.detector
        wx0, wy0, wx1, wy1 = grow(t.roi, MOTION_PX, W, H)
        window = image_bgr[wy0:wy1, wx0:wx1]
        mask = det._mask(cv2.cvtColor(window, cv2.COLOR_BGR2HSV), det.ranges[t.k][1])
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        big = [c for c in contours if cv2.contourArea(c) >= det.cfg.detector.min_area_px * 0.5]
        if len(big) != 1:
            return None
        x, y, w, h = cv2.boundingRect(big[0])
        # cut by the window's edge (where that is not the image's edge): it moved too far
        if (x <= 0 < wx0) or (y <= 0 < wy0) or (x + w >= wx1 - wx0 and wx1 < W) or (y + h >= wy1 - wy0 and wy1 < H):
            return None
        x, y = x + wx0, y + wy0
        return max(x - det.pad, 0), max(y - det.pad, 0), min(x + w + det.pad, W), min(y + h + det.pad, H)


def _cells(image_bgr: np.ndarray) -> np.ndarray:
    """Every `CELL_PX`-th pixel of every `CELL_PX`-th row (a nearest-neighbour resize: cheap)."""
    H, W = image_bgr.shape[:2]
    return cv2.resize(image_bgr, (W // CELL_PX, H // CELL_PX), interpolation=cv2.INTER_NEAREST)


@dataclass
class MeasurementCache:
    """The measurement of a candidate (and pose) seen in the last frame, reused while both are the
    same objects (`BlobTracker` and the marker tracking hand back the same ones when unchanged)."""

    _last: dict[int, tuple[Any, Any, Any]] = field(default_factory=dict)

    def measure(self, cands: list[Candidate], pose: Any, fn: Callable[[Candidate], Any]) -> list[Any]:
        out, keep = [], {}
        for c in cands:
            hit = self._last.get(id(c))
            m = hit[2] if hit is not None and hit[0] is c and hit[1] is pose else fn(c)
            keep[id(c)] = (c, pose, m)
            out.append(m)
        self._last = keep
        return out

    def reset(self) -> None:
        self._last = {}
