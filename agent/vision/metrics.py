"""Detection metrics in the workspace plane (pure: footprints in, numbers out; no I/O, no OpenCV).

A part and a detection are compared by their **footprints** on the table, in the workspace frame:

- a rotated rectangle (`shape = "rect"`: bars, rods) with centre (`x_m`, `y_m`), `length_m` along
  `yaw_rad` and `width_m` across it;
- a circle (`shape = "circle"`: pucks, any cylinder standing on its face) of diameter
  `length_m` (`width_m` is ignored; its yaw means nothing).

IoU (`footprint_iou`):
- rectangle ∩ rectangle: exact, by clipping one convex polygon with the other (Sutherland–Hodgman);
- circle ∩ circle: exact, the area of the lens;
- circle ∩ rectangle (a puck detected as a bar, a class confusion): the circle is replaced by a
  regular polygon of `CIRCLE_VERTICES` vertices *with the circle's area* (its circumradius scaled by
  sqrt(2π / (n·sin(2π/n)))), then clipped as above. Its area is exact, and its outline is within
  r·5e-5 of the circle's, so the IoU is off by < 1e-4 — far below any threshold that matters.

Average precision (`Evaluation.report`), DOTA style: per class, all detections of the class over
all images in descending score; each is a true positive when its IoU with a not-yet-matched
truth of its class in its image is the highest and at least the threshold, else a false positive
(a second detection of a matched part is a false positive). Precision/recall over that list;
AP is the area under the precision envelope, all-point interpolation (DOTA, VOC 2010+), at IoU
0.5, 0.75 and the mean over 0.5:0.05:0.95 (COCO-style). The VOC 2007 11-point AP at 0.5 is also
given, for the seed's comparison. Mean AP: the mean over the classes with at least one truth.

The seed's Table 1 (`score_table`): detections below each score threshold 0.1 … 0.9 dropped,
then AP@0.5 (all-point and 11-point), precision and recall.

Pose errors over the true positives at IoU ≥ 0.5 (the AP@0.5 matching): position error, the x-y
Euclidean distance of the centres; orientation error asin(|sin(θ̂ − θ)|) (seed 001 eq. 10) for
rectangles only (rods and bars; a circle has no yaw); mean and max.

`report(pose_min_score)`: the pose errors and the counts below over the detections scoring at
least that (what a cell acts on); the APs always over every detection given.

Counts, class-agnostic, at IoU ≥ 0.5 (each image greedily, detections in descending score, each
to the unmatched truth it overlaps most): a detection on a part of its own class is found; on a
part of another class, a class confusion (`confusion[truth][detected]`); on no part (or only on
parts already taken: a duplicate), a false detection; a part no detection took is missed.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from agent.vision.geometry import orientation_error_rad  # seed 001 eq. (10), π-periodic

CIRCLE_VERTICES = 256
IOU_THRESHOLDS = tuple(round(0.5 + 0.05 * k, 2) for k in range(10))  # 0.5:0.05:0.95
SCORE_THRESHOLDS = tuple(round(0.1 * k, 1) for k in range(1, 10))  # the seed's Table 1
POSE_IOU = 0.5

Shape = Literal["rect", "circle"]


@dataclass(frozen=True)
class Footprint:
    """A part's (or a detection's) outline on the table, workspace frame, metres and radians.

    `score`: the detector's confidence (1 for ground truth)."""

    label: str
    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    shape: Shape = "rect"
    score: float = 1.0

    def polygon(self) -> np.ndarray:
        """The outline as a counter-clockwise convex polygon (N, 2)."""
        if self.shape == "circle":
            n = CIRCLE_VERTICES
            r = self.length_m / 2 * math.sqrt(2 * math.pi / (n * math.sin(2 * math.pi / n)))
            a = np.arange(n) * (2 * math.pi / n)
            return np.column_stack([self.x_m + r * np.cos(a), self.y_m + r * np.sin(a)])
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        hl, hw = self.length_m / 2, self.width_m / 2
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        if hl * hw == 0:
            return np.zeros((0, 2))
        R = np.array([[c, -s], [s, c]])
        return local @ R.T + np.array([self.x_m, self.y_m])

    @property
    def area_m2(self) -> float:
        if self.shape == "circle":
            return math.pi * (self.length_m / 2) ** 2
        return self.length_m * self.width_m


# ----------------------------------------------------------------------------- IoU


def polygon_area(poly: np.ndarray) -> float:
    """Signed area of a polygon (N, 2), positive when counter-clockwise."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland–Hodgman: `subject` ∩ `clip`, both convex and counter-clockwise."""
    out = [tuple(p) for p in subject]
    m = len(clip)
    for i in range(m):
        if not out:
            break
        ax, ay = clip[i]
        bx, by = clip[(i + 1) % m]
        ex, ey = bx - ax, by - ay
        inp, out = out, []

        def side(p, ax=ax, ay=ay, ex=ex, ey=ey) -> float:
            return ex * (p[1] - ay) - ey * (p[0] - ax)  # > 0: left of the edge (inside)

        prev = inp[-1]
        s_prev = side(prev)
        for cur in inp:
            s_cur = side(cur)
            if s_cur >= 0:
                if s_prev < 0:
                    t = s_prev / (s_prev - s_cur)
                    out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
                out.append(cur)
            elif s_prev >= 0:
                t = s_prev / (s_prev - s_cur)
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
            prev, s_prev = cur, s_cur
    return np.array(out, float).reshape(-1, 2)


def _circle_lens_area(r1: float, r2: float, d: float) -> float:
    if d >= r1 + r2:
        return 0.0
    if d <= abs(r1 - r2):
        return math.pi * min(r1, r2) ** 2
    a1 = r1 * r1 * math.acos((d * d + r1 * r1 - r2 * r2) / (2 * d * r1))
    a2 = r2 * r2 * math.acos((d * d + r2 * r2 - r1 * r1) / (2 * d * r2))
    k = 0.5 * math.sqrt(max(0.0, (-d + r1 + r2) * (d + r1 - r2) * (d - r1 + r2) * (d + r1 + r2)))
    return a1 + a2 - k


def intersection_area(a: Footprint, b: Footprint) -> float:
    """Area (m²) of the overlap of two footprints (see the module docstring for circles)."""
    if a.shape == "circle" and b.shape == "circle":
        return _circle_lens_area(a.length_m / 2, b.length_m / 2, math.hypot(a.x_m - b.x_m, a.y_m - b.y_m))
    # a cheap reject: the circumscribed circles do not meet
    ra = math.hypot(a.length_m, a.width_m if a.shape == "rect" else a.length_m) / 2
    rb = math.hypot(b.length_m, b.width_m if b.shape == "rect" else b.length_m) / 2
    if math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) >= ra + rb:
        return 0.0
    pa, pb = a.polygon(), b.polygon()
    if len(pa) < 3 or len(pb) < 3:
        return 0.0
    if len(pa) > len(pb):  # clip the many-sided one by the few-sided one (fewer passes)
        pa, pb = pb, pa
    return max(0.0, polygon_area(clip_convex(pb, pa)))


def footprint_iou(a: Footprint, b: Footprint) -> float:
    """Intersection over union of two footprints in the workspace plane, in [0, 1]."""
    inter = intersection_area(a, b)
    union = a.area_m2 + b.area_m2 - inter
    return float(inter / union) if union > 0 else 0.0


def iou_matrix(dets: Sequence[Footprint], truths: Sequence[Footprint]) -> np.ndarray:
    """(len(dets), len(truths)) IoU of every detection with every truth."""
    out = np.zeros((len(dets), len(truths)))
    for i, d in enumerate(dets):
        for j, t in enumerate(truths):
            out[i, j] = footprint_iou(d, t)
    return out


# ----------------------------------------------------------------------------- AP


def average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    """All-point interpolated AP: the area under the monotone envelope of precision(recall)."""
    r = np.concatenate([[0.0], np.asarray(recall, float), [1.0]])
    p = np.concatenate([[0.0], np.asarray(precision, float), [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    i = np.nonzero(r[1:] != r[:-1])[0]
    return float(np.sum((r[i + 1] - r[i]) * p[i + 1]))


def voc11_average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC 2007 11-point AP: the mean over t = 0, 0.1, …, 1 of the best precision at recall ≥ t."""
    r, p = np.asarray(recall, float), np.asarray(precision, float)
    total = 0.0
    for t in np.linspace(0.0, 1.0, 11):
        sel = p[r >= t - 1e-12]
        total += float(sel.max()) if sel.size else 0.0
    return total / 11.0


def pr_curve(tp_flags: Sequence[bool], n_truth: int) -> tuple[np.ndarray, np.ndarray]:
    """Recall and precision after each detection of a list already in descending score."""
    tp = np.cumsum(np.asarray(tp_flags, bool), dtype=float)
    k = np.arange(1, len(tp) + 1, dtype=float)
    recall = tp / n_truth if n_truth > 0 else np.zeros_like(tp)
    precision = tp / np.maximum(k, 1.0)
    return recall, precision


@dataclass
class _Image:
    truths: list[Footprint]
    dets: list[Footprint]
    iou: np.ndarray  # (dets, truths)


def _greedy_same_class(img: _Image, det_idx: Sequence[int], thr: float) -> dict[int, int]:
    """DOTA/VOC matching in one image: detections (of one class, descending score) to truths of
    that class; returns det index -> truth index for the true positives."""
    taken: set[int] = set()
    out: dict[int, int] = {}
    for i in det_idx:
        label = img.dets[i].label
        best_j, best = -1, -1.0
        for j, t in enumerate(img.truths):
            if t.label == label and img.iou[i, j] > best:
                best_j, best = j, img.iou[i, j]
        # VOC: the det goes to the truth it overlaps most; a taken one makes it a false positive
        if best_j >= 0 and best >= thr and best_j not in taken:
            taken.add(best_j)
            out[i] = best_j
    return out


@dataclass
class Evaluation:
    """Accumulates images (truth and detection footprints), then `report()` (a JSON-able dict)."""

    images: list[_Image] = field(default_factory=list)

    def add(self, truths: Iterable[Footprint], dets: Iterable[Footprint]) -> None:
        t, d = list(truths), list(dets)
        self.images.append(_Image(t, d, iou_matrix(d, t)))

    # -- pieces

    def labels(self) -> list[str]:
        seen: dict[str, None] = {}
        for img in self.images:
            for f in (*img.truths, *img.dets):
                seen.setdefault(f.label, None)
        return list(seen)

    def _class_tp(self, label: str, thr: float, min_score: float = 0.0) -> tuple[list[bool], int, list[tuple[int, int, int]]]:
        """TP flags of the class's detections in descending score over all images, the number of
        truths of the class, and the (image, det, truth) true-positive matches."""
        ranked: list[tuple[float, int, int]] = []
        n_truth = 0
        for k, img in enumerate(self.images):
            n_truth += sum(1 for t in img.truths if t.label == label)
            for i, d in enumerate(img.dets):
                if d.label == label and d.score >= min_score:
                    ranked.append((d.score, k, i))
        # a stable order: score, then image, then detection
        ranked.sort(key=lambda x: (-x[0], x[1], x[2]))
        per_image: dict[int, list[int]] = {}
        for _, k, i in ranked:
            per_image.setdefault(k, []).append(i)
        matches = {k: _greedy_same_class(self.images[k], idx, thr) for k, idx in per_image.items()}
        flags = [i in matches[k] for _, k, i in ranked]
        tps = [(k, i, j) for k, m in matches.items() for i, j in m.items()]
        return flags, n_truth, tps

    def ap(self, label: str, thr: float, min_score: float = 0.0) -> dict[str, float | None]:
        flags, n_truth, _ = self._class_tp(label, thr, min_score)
        if n_truth == 0:
            return {"ap": None, "voc11": None, "precision": None, "recall": None}
        if not flags:
            return {"ap": 0.0, "voc11": 0.0, "precision": None, "recall": 0.0}
        r, p = pr_curve(flags, n_truth)
        return {"ap": average_precision(r, p), "voc11": voc11_average_precision(r, p),
                "precision": float(p[-1]), "recall": float(r[-1])}

    def pose_errors(self, min_score: float = 0.0) -> dict[str, object]:
        pos, ori = [], []
        for label in self.labels():
            for k, i, j in self._class_tp(label, POSE_IOU, min_score)[2]:
                d, t = self.images[k].dets[i], self.images[k].truths[j]
                pos.append(math.hypot(d.x_m - t.x_m, d.y_m - t.y_m))
                if t.shape == "rect":
                    ori.append(orientation_error_rad(d.yaw_rad, t.yaw_rad))

        def stats(v: list[float]) -> dict[str, float | int | None]:
            return {"n": len(v), "mean": float(np.mean(v)) if v else None, "max": float(np.max(v)) if v else None}

        return {"position_err_m": stats(pos), "orientation_err_rad": stats(ori)}

    def counts(self, thr: float = POSE_IOU, min_score: float = 0.0) -> dict[str, object]:
        found = missed = false = duplicates = confused = 0
        confusion: dict[str, dict[str, int]] = {}
        for img in self.images:
            order = sorted((i for i in range(len(img.dets)) if img.dets[i].score >= min_score),
                           key=lambda i: -img.dets[i].score)
            taken: set[int] = set()
            for i in order:
                cand = [(img.iou[i, j], j) for j in range(len(img.truths)) if j not in taken and img.iou[i, j] >= thr]
                if not cand:
                    false += 1
                    if any(img.iou[i, j] >= thr for j in taken):
                        duplicates += 1
                    continue
                # prefer a part of its own class among those it overlaps enough, then the most overlap
                _, j = max(cand, key=lambda c: (img.truths[c[1]].label == img.dets[i].label, c[0]))
                taken.add(j)
                t_label, d_label = img.truths[j].label, img.dets[i].label
                if t_label == d_label:
                    found += 1
                else:
                    confused += 1
                    row = confusion.setdefault(t_label, {})
                    row[d_label] = row.get(d_label, 0) + 1
            missed += len(img.truths) - len(taken)
        return {"found": found, "missed": missed, "false": false, "duplicates": duplicates,
                "confused": confused, "confusion": confusion}

    # -- the report

    def report(self, pose_min_score: float = 0.0) -> dict[str, object]:
        """Everything above; the pose errors and the counts over the detections scoring at least
        `pose_min_score` (the score a cell acts on), the APs over all of them."""
        labels = self.labels()
        classes: dict[str, dict[str, object]] = {}
        for label in labels:
            ap50 = self.ap(label, 0.5)
            ap75 = self.ap(label, 0.75)
            ap_range = [self.ap(label, thr)["ap"] for thr in IOU_THRESHOLDS]
            n_truth = sum(1 for img in self.images for t in img.truths if t.label == label)
            n_det = sum(1 for img in self.images for d in img.dets if d.label == label)
            classes[label] = {
                "objects": n_truth, "detections": n_det,
                "ap50": ap50["ap"], "ap75": ap75["ap"],
                "ap50_95": None if n_truth == 0 else float(np.mean(ap_range)),
                "voc11_ap50": ap50["voc11"],
            }
        scored = [c for c in classes.values() if c["objects"]]

        def mean(key: str) -> float | None:
            return float(np.mean([c[key] for c in scored])) if scored else None

        table = []
        for s in SCORE_THRESHOLDS:
            per = [self.ap(label, 0.5, s) for label in labels if classes[label]["objects"]]
            n_tp = n_det = n_truth = 0
            for label in labels:
                flags, nt, _ = self._class_tp(label, 0.5, s)
                n_tp += sum(flags)
                n_det += len(flags)
                n_truth += nt
            table.append({"min_score": s,
                          "ap50": float(np.mean([p["ap"] for p in per])) if per else None,
                          "voc11_ap50": float(np.mean([p["voc11"] for p in per])) if per else None,
                          "precision": n_tp / n_det if n_det else None,
                          "recall": n_tp / n_truth if n_truth else None})
        return {
            "images": len(self.images),
            "objects": sum(len(img.truths) for img in self.images),
            "detections": sum(len(img.dets) for img in self.images),
            "classes": classes,
            "mean": {"ap50": mean("ap50"), "ap75": mean("ap75"), "ap50_95": mean("ap50_95"),
                     "voc11_ap50": mean("voc11_ap50")},
            "score_table": table,
            **self.pose_errors(pose_min_score),
            **self.counts(min_score=pose_min_score),
        }
