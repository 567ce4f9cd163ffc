"""The synthetic camera: deterministic, faithful projection, ground truth, FrameSource."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.vision.camera.synthetic import SceneObject, SyntheticCamera, random_scene, render_scene
from schemas.errors import CameraError
from tests.vision._vision_helpers import camera_cfg, workspace_cfg


def test_render_is_deterministic_and_truth_projects_onto_the_object():
    cfg = camera_cfg()
    spec = cfg.objects[0]
    scene = [SceneObject(spec, 0.55, 0.12, 0.3)]
    a, truth = render_scene(cfg, scene, rng=np.random.default_rng(3))
    b, _ = render_scene(cfg, scene, rng=np.random.default_rng(3))
    assert np.array_equal(a, b)
    assert a.shape == (720, 1280, 3) and a.dtype == np.uint8
    (o,) = truth.objects
    # camera 0.69 m above the table, puck 20 mm high: the face is 0.67 m away
    assert o.position_camera_m[2] == pytest.approx(0.67, abs=1e-9)
    assert o.position_camera_m[0] == pytest.approx(0.20, abs=1e-9)
    assert o.position_camera_m[1] == pytest.approx(-0.12, abs=1e-9)
    u, v = (int(round(x)) for x in o.pixel_uv)
    b_, g_, r_ = a[v, u].astype(int)
    assert r_ > 150 and b_ < 80 and g_ < 80  # the face centre is red
    assert o.visible


def test_distortion_moves_the_image_as_project_points_does():
    straight = camera_cfg(dist=(0, 0, 0, 0, 0), noise_std=0.0)
    barrel = camera_cfg(dist=(-0.05, 0.02, 0, 0, 0), noise_std=0.0)
    scene = [SceneObject(straight.objects[0], 0.75, 0.2, 0.0)]  # far off axis
    _, t0 = render_scene(straight, scene)
    _, t1 = render_scene(barrel, scene)
    r0 = math.hypot(t0.objects[0].pixel_uv[0] - 640, t0.objects[0].pixel_uv[1] - 360)
    r1 = math.hypot(t1.objects[0].pixel_uv[0] - 640, t1.objects[0].pixel_uv[1] - 360)
    assert r1 < r0 - 5  # barrel distortion pulls off-axis points towards the centre


def test_random_scene_is_in_view_and_does_not_overlap():
    cfg = workspace_cfg()
    rng = np.random.default_rng(5)
    scene = random_scene(cfg, rng, 5)
    assert len(scene) == 5
    for i, a in enumerate(scene):
        for b in scene[i + 1:]:
            assert math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) > 0.06
    _, truth = render_scene(cfg, scene, rng=rng)
    assert all(o.visible for o in truth.objects)
    assert set(truth.markers_px) == {0, 1, 2, 3}


def test_synthetic_camera_is_a_frame_source():
    cfg = camera_cfg()
    with SyntheticCamera(cfg, max_frames=2) as cam:
        f0, f1 = cam.read(), cam.read()
        assert (f0.seq, f1.seq) == (0, 1)
        assert f1.stamp_ns >= f0.stamp_ns
        assert f0.truth.objects[0].label == "red-puck"
        assert not np.array_equal(f0.image_bgr, f1.image_bgr)  # fresh noise every frame
        with pytest.raises(StopIteration):
            cam.read()
    with pytest.raises(CameraError):
        cam.read()
