"""agent.vision.metrics: rotated IoU, DOTA/VOC AP, the score table, pose errors and counts, on
cases small enough to work out by hand (the expected value's derivation is beside each)."""

from __future__ import annotations

import math

import pytest

from agent.vision.metrics import (
    Evaluation,
    Footprint,
    average_precision,
    footprint_iou,
    voc11_average_precision,
)


def rect(x=0.0, y=0.0, yaw=0.0, length=0.06, width=0.02, label="bar", score=1.0):
    return Footprint(label, x, y, yaw, length, width, "rect", score)


def circle(x=0.0, y=0.0, d=0.04, label="puck", score=1.0):
    return Footprint(label, x, y, 0.0, d, d, "circle", score)


# ----------------------------------------------------------------------------- IoU


def test_rectangles_identical_disjoint_and_half_turn():
    assert footprint_iou(rect(), rect()) == pytest.approx(1.0, abs=1e-12)
    assert footprint_iou(rect(), rect(x=0.2)) == 0.0
    assert footprint_iou(rect(yaw=0.3), rect(yaw=0.3 + math.pi)) == pytest.approx(1.0, abs=1e-12)


def test_rectangles_shifted_along_length():
    # 2 x 1 boxes shifted by 1 along the length: overlap 1 x 1, union 3
    assert footprint_iou(rect(length=2, width=1), rect(x=1, length=2, width=1)) == pytest.approx(1 / 3, abs=1e-12)
    # the same in a rotated frame
    c, s = math.cos(0.7), math.sin(0.7)
    a, b = rect(yaw=0.7, length=2, width=1), rect(x=c, y=s, yaw=0.7, length=2, width=1)
    assert footprint_iou(a, b) == pytest.approx(1 / 3, abs=1e-12)


def test_square_rotated_45_degrees():
    # unit squares, one turned 45° about the common centre: the overlap is the regular octagon
    # of area 2(√2 − 1), the union 2 − that: IoU = 1/√2
    a, b = rect(length=1, width=1), rect(yaw=math.pi / 4, length=1, width=1)
    assert footprint_iou(a, b) == pytest.approx(1 / math.sqrt(2), abs=1e-12)


def test_crossed_bars():
    # 60 x 20 mm bars crossed at 90°: overlap 20 x 20 = 400, union 1200 + 1200 − 400 = 2000
    assert footprint_iou(rect(), rect(yaw=math.pi / 2)) == pytest.approx(0.2, abs=1e-12)


def test_circles_exact():
    assert footprint_iou(circle(), circle()) == pytest.approx(1.0, abs=1e-12)
    assert footprint_iou(circle(), circle(x=0.05)) == 0.0
    # radius 1 circles one radius apart: lens 2π/3 − √3/2
    lens = 2 * math.pi / 3 - math.sqrt(3) / 2
    assert footprint_iou(circle(d=2), circle(x=1, d=2)) == pytest.approx(lens / (2 * math.pi - lens), abs=1e-12)
    # one inside the other: area ratio
    assert footprint_iou(circle(d=2), circle(d=1)) == pytest.approx(0.25, abs=1e-12)


def test_circle_and_rectangle():
    # a 40 mm puck inside a 100 x 100 mm box: π·20² / 100²
    assert footprint_iou(circle(), rect(length=0.1, width=0.1)) == pytest.approx(math.pi * 4e-4 / 1e-2, rel=1e-9)
    # the square circumscribing it: π/4 (to 1e-4: the circle is an equal-area 256-gon)
    assert footprint_iou(circle(), rect(length=0.04, width=0.04)) == pytest.approx(math.pi / 4, abs=1e-4)
    # half of the circle under a half-plane-like box: the box [0, 1] x [-1, 1] on a unit circle
    half = footprint_iou(circle(d=2), rect(x=0.5, length=1, width=2))
    assert half == pytest.approx((math.pi / 2) / (math.pi + 2 - math.pi / 2), abs=1e-4)


# ----------------------------------------------------------------------------- AP


def test_all_point_and_11_point_ap_by_hand():
    # TP, FP, TP over 2 truths: recall .5 .5 1, precision 1 .5 .667
    r, p = [0.5, 0.5, 1.0], [1.0, 0.5, 2 / 3]
    assert average_precision(r, p) == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    # t = 0 … 0.5: 1; t = 0.6 … 1: 2/3
    assert voc11_average_precision(r, p) == pytest.approx((6 + 5 * 2 / 3) / 11)


def _scene_tp_fp_tp() -> Evaluation:
    ev = Evaluation()
    truths = [rect(0.1, 0.1), rect(0.3, 0.1)]
    dets = [rect(0.1, 0.1, score=0.9), rect(0.2, 0.25, score=0.8), rect(0.3, 0.1, score=0.7)]
    ev.add(truths, dets)
    return ev


def test_report_ap_and_score_table():
    rep = _scene_tp_fp_tp().report()
    bar = rep["classes"]["bar"]
    assert bar["objects"] == 2 and bar["detections"] == 3
    assert bar["ap50"] == pytest.approx(5 / 6)
    assert bar["ap75"] == pytest.approx(5 / 6)  # the true positives are exact
    assert bar["ap50_95"] == pytest.approx(5 / 6)
    assert bar["voc11_ap50"] == pytest.approx((6 + 5 * 2 / 3) / 11)
    assert rep["mean"]["ap50"] == pytest.approx(5 / 6)
    table = {row["min_score"]: row for row in rep["score_table"]}
    assert table[0.1]["ap50"] == pytest.approx(5 / 6) and table[0.1]["recall"] == 1.0
    # from 0.8 the 0.7 TP is dropped: TP, FP -> recall .5, AP .5; precision 1/2
    assert table[0.7]["ap50"] == pytest.approx(5 / 6)
    assert table[0.8]["ap50"] == pytest.approx(0.5) and table[0.8]["precision"] == pytest.approx(0.5)
    assert table[0.9]["ap50"] == pytest.approx(0.5) and table[0.9]["precision"] == 1.0
    assert rep["found"] == 2 and rep["false"] == 1 and rep["missed"] == 0


def test_iou_threshold_range_and_duplicates():
    ev = Evaluation()
    # 30 x 10 box shifted 6 along its length: overlap 24 x 10, union 36 x 10 -> IoU 2/3
    t = rect(0, 0, length=0.03, width=0.01)
    d = rect(0.006, 0, length=0.03, width=0.01, score=0.9)
    dup = rect(0.001, 0, length=0.03, width=0.01, score=0.5)
    ev.add([t], [d, dup])
    rep = ev.report()
    bar = rep["classes"]["bar"]
    # the 0.9 box takes the part at 0.5 … 0.65 (the duplicate is then a false positive): AP 1;
    # at 0.7 … 0.9 the 0.9 box is a FP and the duplicate (IoU 29/31 = 0.935) a TP: AP 1/2;
    # at 0.95 neither: AP 0
    assert bar["ap50"] == pytest.approx(1.0)
    assert bar["ap75"] == pytest.approx(0.5)
    assert bar["ap50_95"] == pytest.approx((4 * 1.0 + 5 * 0.5 + 0.0) / 10)
    assert rep["duplicates"] == 1 and rep["false"] == 1 and rep["found"] == 1


def test_ap_over_images_pools_scores():
    ev = Evaluation()
    ev.add([rect(0, 0)], [rect(0, 0, score=0.6)])  # TP at 0.6
    ev.add([rect(0, 0)], [rect(0.5, 0.5, score=0.9)])  # FP at 0.9, its part missed
    rep = ev.report()
    # ranked FP(0.9), TP(0.6): recall 0 .5, precision 0 .5 -> AP 0.5 · 0.5
    assert rep["classes"]["bar"]["ap50"] == pytest.approx(0.25)
    assert rep["missed"] == 1 and rep["false"] == 1


def test_mean_over_classes_with_truth_only():
    ev = Evaluation()
    ev.add([rect(0, 0), circle(0.2, 0)], [rect(0, 0, score=0.9), circle(0.5, 0.5, label="ghost", score=0.8)])
    rep = ev.report()
    assert rep["classes"]["ghost"]["ap50"] is None and rep["classes"]["ghost"]["detections"] == 1
    assert rep["classes"]["puck"]["ap50"] == 0.0
    assert rep["mean"]["ap50"] == pytest.approx(0.5)  # bar 1, puck 0


def test_pose_errors_over_true_positives():
    ev = Evaluation()
    yaw_err = math.radians(0.5)
    ev.add([rect(0.1, 0.1, yaw=0.2), circle(0.3, 0.1), rect(0.1, 0.25)],
           [rect(0.1 + 0.001, 0.1, yaw=0.2 + math.pi + yaw_err, score=0.9),  # half turn: same box
            circle(0.3, 0.1 + 0.002, score=0.8),
            rect(0.1 + 0.03, 0.25, score=0.7)])  # IoU 1/3 at 30 mm: not a TP, not in the errors
    rep = ev.report()
    assert rep["position_err_m"]["n"] == 2
    assert rep["position_err_m"]["mean"] == pytest.approx(0.0015)
    assert rep["position_err_m"]["max"] == pytest.approx(0.002)
    assert rep["orientation_err_rad"]["n"] == 1  # the puck has no yaw
    assert rep["orientation_err_rad"]["max"] == pytest.approx(yaw_err)


def test_class_confusion_counted():
    ev = Evaluation()
    # a puck reported as a 40 x 40 bar at its place (IoU π/4), a rod missed, a detection on nothing
    ev.add([circle(0.1, 0.1), rect(0.3, 0.1, length=0.12, width=0.016, label="marker")],
           [rect(0.1, 0.1, length=0.04, width=0.04, label="bar", score=0.9), rect(0.3, 0.25, score=0.4)])
    rep = ev.report()
    assert rep["confused"] == 1 and rep["confusion"] == {"puck": {"bar": 1}}
    assert rep["missed"] == 1 and rep["false"] == 1 and rep["found"] == 0
    assert rep["classes"]["puck"]["ap50"] == 0.0


def test_empty_evaluation():
    rep = Evaluation().report()
    assert rep["images"] == 0 and rep["mean"]["ap50"] is None
    assert rep["position_err_m"]["mean"] is None


def test_pose_errors_and_counts_at_the_cells_min_score():
    ev = Evaluation()
    ev.add([rect(0.1, 0.1), rect(0.3, 0.1)], [rect(0.1 + 0.002, 0.1, score=0.9), rect(0.3, 0.1, score=0.2)])
    everything, cell = ev.report(), ev.report(pose_min_score=0.5)
    assert everything["classes"]["bar"]["ap50"] == cell["classes"]["bar"]["ap50"] == pytest.approx(1.0)
    assert everything["position_err_m"]["n"] == 2 and everything["found"] == 2
    assert cell["position_err_m"]["n"] == 1 and cell["position_err_m"]["mean"] == pytest.approx(0.002)
    assert (cell["found"], cell["missed"]) == (1, 1)
