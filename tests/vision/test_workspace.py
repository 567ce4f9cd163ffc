"""ArUco workspace pose: tilted camera, four markers, 60x20 mm bars at random yaw."""

from __future__ import annotations

import numpy as np
import pytest

from agent.vision.camera.synthetic import random_scene, render_scene
from agent.vision.evaluate import evaluate_synthetic
from agent.vision.pipeline import Pipeline
from schemas.config import parse_config
from tests.vision._vision_helpers import load_toml, workspace_cfg


def test_bar_accuracy_workspace_frame():
    cfg = workspace_cfg()
    t = evaluate_synthetic(cfg, 20, "workspace", seed=424242)  # camera pose jittered per scene too
    assert t["found"] == t["objects"] and t["false"] == 0
    assert t["position_err_m"]["mean"] <= 0.0010
    assert t["position_err_m"]["max"] <= 0.0025
    assert np.degrees(t["orientation_err_rad"]["mean"]) <= 0.3
    assert np.degrees(t["orientation_err_rad"]["max"]) <= 1.0


def test_surface_offset_corrects_parallax():
    right, wrong = workspace_cfg(), workspace_cfg(surface_offset_m=0.0)
    rng = np.random.default_rng(99)
    scene = random_scene(right, rng, 3)
    img, truth = render_scene(right, scene, rng=rng)
    for cfg, limit in ((right, 0.001), (wrong, None)):
        found = Pipeline(cfg).measure(img)
        errs = [min(np.hypot(m.position_m[0] - o.position_table_m[0], m.position_m[1] - o.position_table_m[1])
                    for m in found) for o in truth.objects]
        if limit:
            assert max(errs) < limit
        else:
            assert max(errs) > 0.002  # 10 mm of parallax ignored: millimetres off


def test_one_marker_missing_of_five_and_too_few_markers():
    data = load_toml("workspace.example.toml")
    data["workspace"]["markers"].append({"id": 4, "x_m": 0.2, "y_m": -0.02})
    five = parse_config(data, "<test>")
    rng = np.random.default_rng(12)
    scene = random_scene(five, rng, 2)
    data4 = load_toml("workspace.example.toml")  # marker 3 not printed: render with markers 0-2 and 4
    data4["workspace"]["markers"] = [m for m in data["workspace"]["markers"] if m["id"] != 3]
    img, truth = render_scene(parse_config(data4, "<test>"), scene, rng=rng)
    found = Pipeline(five).measure(img)
    assert len(found) == 2
    # with only three of the four configured markers visible there is no workspace pose
    data3 = load_toml("workspace.example.toml")
    data3["workspace"]["markers"] = data3["workspace"]["markers"][:3] + [{"id": 7, "x_m": 0.0, "y_m": 0.3}]
    three = parse_config(data3, "<test>")
    pipe = Pipeline(three)
    assert pipe.measure(img) == [] and pipe.last_pose is None


@pytest.mark.parametrize("seed,scene,lost_id", [(37, 1, 3), (37, 15, 1), (30, 84, 0), (36, 44, 3)])
def test_a_small_skewed_marker_is_a_candidate(seed, scene, lost_id):
    """Rendered bin scenes where OpenCV's default threshold constant (7) lost one marker (its black
    square not a candidate), and so every part: all four are found, at the true pose."""
    import cv2

    from agent.vision.camera.scene import render_random
    from agent.vision.workspace import WorkspaceLocator
    from schemas.config import load_config
    from tests.conftest import REPO

    cfg = load_config(REPO / "config" / "bin.example.toml")
    img, truth = render_random(cfg, np.random.default_rng([seed, scene]))
    loc = WorkspaceLocator(cfg, track=False)
    default = cv2.aruco.ArucoDetector(loc.detector.getDictionary(), cv2.aruco.DetectorParameters())
    _, ids, _ = default.detectMarkers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    assert lost_id not in ids.ravel().tolist()  # the case: the defaults lose this one
    assert sorted(loc._detect(img)) == [0, 1, 2, 3]
    pose = loc.locate(img)
    assert pose is not None  # where the camera is, in the workspace (= the render's table) frame
    camera_m = np.linalg.inv(pose.T_camera_workspace)[:3, 3]
    assert np.linalg.norm(camera_m - np.asarray(truth.T_table_camera, float)[:3, 3]) < 0.002


@pytest.mark.parametrize("seed,scene", [(7, 5), (7, 61), (14, 18)])
def test_a_blurred_marker_has_its_bits_read(seed, scene):
    """Rendered bin scenes blurred by a further sigma of 1.5 px (more than the family's 1 px, as a
    camera out of focus or another renderer's blur): read at OpenCV's 4 pixels per cell, marker 0's
    bits come out wrong and the scene is lost; at 8, all four markers are found, with the same
    corners where both find one, at the true pose."""
    import cv2

    from agent.vision.camera.scene import render_random
    from agent.vision.workspace import WorkspaceLocator
    from schemas.config import load_config
    from tests.conftest import REPO

    cfg = load_config(REPO / "config" / "bin.example.toml")
    img, truth = render_random(cfg, np.random.default_rng([seed, scene]))
    blurred = cv2.GaussianBlur(img, (0, 0), 1.5)
    loc = WorkspaceLocator(cfg, track=False)
    params = loc.detector.getDetectorParameters()
    params.perspectiveRemovePixelPerCell = 4
    at_four = cv2.aruco.ArucoDetector(loc.detector.getDictionary(), params)
    corners4, ids4, _ = at_four.detectMarkers(cv2.cvtColor(blurred, cv2.COLOR_BGR2GRAY))
    ids4 = [] if ids4 is None else ids4.ravel().tolist()
    assert 0 not in ids4  # the case: read at 4 pixels per cell, marker 0 is lost
    found = loc._detect(blurred)
    assert sorted(found) == [0, 1, 2, 3]
    for c4, i in zip(corners4, ids4, strict=True):
        if i in found:
            np.testing.assert_array_equal(found[i], c4.reshape(4, 2).astype(np.float64))
    pose = loc.locate(blurred)
    assert pose is not None
    camera_m = np.linalg.inv(pose.T_camera_workspace)[:3, 3]
    assert np.linalg.norm(camera_m - np.asarray(truth.T_table_camera, float)[:3, 3]) < 0.002
