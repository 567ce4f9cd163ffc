"""Colour detector and pinhole pose on synthetic scenes the detector was not tuned on."""

from __future__ import annotations

import numpy as np

from agent.vision.camera.base import Frame
from agent.vision.camera.synthetic import SceneObject, random_scene, render_scene
from agent.vision.detect import ColourDetector
from agent.vision.evaluate import Scores, TruthItem
from agent.vision.pipeline import Pipeline
from schemas.config import ObjectSpec
from tests.vision._vision_helpers import camera_cfg, detect_camera

RED = [[0, 120, 70, 10, 255, 255], [170, 120, 70, 179, 255, 255]]


def spec(name, w, h, hsv, bgr, shape=None, thickness=0.02):
    return {"name": name, "width_m": w, "height_m": h, "hsv": hsv, "color_bgr": bgr,
            "thickness_m": thickness, "z_range_m": [0.55, 0.85], **({"shape": shape} if shape else {})}


def test_puck_accuracy_camera_frame():
    """Camera 0.69 m above the table, 1280x720, 40 mm red puck, noise, mild distortion."""
    cfg = camera_cfg()
    pipe = Pipeline(cfg)
    scores = Scores()
    for i in range(25):
        rng = np.random.default_rng([20260, i])  # not a seed anything was tuned on
        scene = random_scene(cfg, rng, 3)
        img, truth = render_scene(cfg, scene, rng=rng)
        pipe.reset()
        msg = pipe.process(Frame(image_bgr=img, seq=i, stamp_ns=i, source="test"))
        assert msg.frame_id == "camera"
        scores.add([TruthItem(o.label, o.shape, o.position_camera_m, o.yaw_camera_rad) for o in truth.objects],
                   msg.detections)
    t = scores.table()
    assert t["found"] == t["objects"] == 75 and t["missed"] == 0 and t["false"] == 0
    assert t["position_err_m"]["mean"] <= 0.0005
    assert t["position_err_m"]["max"] <= 0.0015
    assert t["axis"]["z"]["mean_abs_m"] <= 0.003


def test_several_objects_of_different_colours_ordered_by_confidence():
    cfg = camera_cfg(objects=[
        spec("red-puck", 0.04, 0.04, RED, [30, 30, 200]),
        spec("green-bar", 0.06, 0.02, [[45, 100, 60, 75, 255, 255]], [40, 170, 40], shape="box", thickness=0.01),
        spec("blue-puck", 0.03, 0.03, [[100, 120, 60, 125, 255, 255]], [200, 90, 30]),
    ])
    by = {o.name: o for o in cfg.objects}
    scene = [SceneObject(by["red-puck"], 0.25, 0.10), SceneObject(by["green-bar"], 0.45, -0.08, 0.6),
             SceneObject(by["blue-puck"], 0.55, 0.15), SceneObject(by["red-puck"], 0.40, -0.2)]
    img, truth = render_scene(cfg, scene, rng=np.random.default_rng(77))
    found = detect_camera(img, cfg)
    assert sorted(m.label for m in found) == ["blue-puck", "green-bar", "red-puck", "red-puck"]
    assert [m.confidence for m in found] == sorted((m.confidence for m in found), reverse=True)
    for o in truth.objects:
        m = min((m for m in found if m.label == o.label),
                key=lambda m: np.linalg.norm(np.subtract(m.position_m, o.position_camera_m)))
        assert np.linalg.norm(np.subtract(m.position_m[:2], o.position_camera_m[:2])) < 0.0015
        if o.shape == "box":
            assert abs(np.sin(m.yaw_rad - o.yaw_camera_rad)) < np.radians(1.0)


def test_red_hue_wraps_with_two_ranges():
    # two reds either side of hue 0: (B,G,R) = (60, 20, 200) has hue ~175, (20, 60, 200) hue ~6
    cfg = camera_cfg(objects=[spec("red-puck", 0.04, 0.04, RED, [60, 20, 200])])
    other = ObjectSpec(**spec("red-puck", 0.04, 0.04, RED, [20, 60, 200]))
    scene = [SceneObject(cfg.objects[0], 0.25, 0.05), SceneObject(other, 0.45, -0.05)]
    img, _ = render_scene(cfg, scene, rng=np.random.default_rng(4))
    assert len(detect_camera(img, cfg)) == 2
    low_only = camera_cfg(objects=[spec("red-puck", 0.04, 0.04, [RED[0]], [60, 20, 200])])
    assert len(detect_camera(img, low_only)) == 1  # one range misses the red above hue 170


def test_false_detections_wrong_aspect_and_outside_z_range():
    cfg = camera_cfg()
    puck = cfg.objects[0]
    strip = ObjectSpec(**spec("strip", 0.08, 0.02, RED, [30, 30, 200], shape="box"))  # 4:1, puck colour
    big = ObjectSpec(**spec("big", 0.06, 0.06, RED, [30, 30, 200]))  # Z = 0.67*40/60 = 0.45 m < 0.55
    small = ObjectSpec(**spec("small", 0.022, 0.022, RED, [30, 30, 200]))  # Z = 1.22 m > 0.85
    scene = [SceneObject(puck, 0.35, 0.0), SceneObject(strip, 0.2, 0.15, 0.4),
             SceneObject(big, 0.55, -0.15), SceneObject(small, 0.55, 0.15)]
    img, truth = render_scene(cfg, scene, rng=np.random.default_rng(8))
    det = ColourDetector(cfg)
    assert len(det.find(img)) == 4  # four red blobs ...
    found = detect_camera(img, cfg, det)
    assert len(found) == 1  # ... one puck
    assert np.linalg.norm(np.subtract(found[0].position_m, truth.objects[0].position_camera_m)) < 0.002
