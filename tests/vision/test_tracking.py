"""Tracking for the fixed camera (agent.vision.tracking): unchanged blobs and markers are reused,
a moved one is measured again, a lost one falls back to the full search — and the answers stay
those of a full search."""

from __future__ import annotations

import numpy as np
import pytest

from agent.vision.camera.base import Frame
from agent.vision.camera.synthetic import SceneObject, random_scene, render_scene
from agent.vision.pipeline import Pipeline
from agent.vision.workspace import WorkspaceLocator
from schemas import frames as F
from tests.vision._vision_helpers import camera_cfg, workspace_cfg


def pucks(cfg, xy):
    return [SceneObject(cfg.objects[0], x, y) for x, y in xy]


def render(cfg, scene, k, T=None):
    return render_scene(cfg, scene, T, rng=np.random.default_rng([31, k]))


def match_err(found, truth):
    """The largest x-y distance of a true object to its nearest measurement (camera frame)."""
    assert len(found) == len(truth.objects)
    return max(min(np.hypot(m.position_m[0] - o.position_camera_m[0], m.position_m[1] - o.position_camera_m[1])
                   for m in found) for o in truth.objects)


def test_still_stream_reuses_the_blobs_and_matches_the_full_search():
    cfg = camera_cfg()
    scene = pucks(cfg, [(0.25, 0.10), (0.40, -0.15), (0.50, 0.12)])
    tracked, full = Pipeline(cfg), Pipeline(cfg, track=False)
    for k in range(6):  # the same scene, fresh sensor noise each frame
        img, truth = render(cfg, scene, k)
        a, b = tracked.measure(img), full.measure(img)
        if k == 0:
            assert [m.position_m for m in a] == [m.position_m for m in b]  # the same search
        assert match_err(a, truth) < 0.0015
    st = tracked.tracker.stats
    assert (st.full_searches, st.refined, st.reused) == (1, 0, 3 * 5)
    # the same measurement objects come back: nothing was measured again
    img, _ = render(cfg, scene, 99)
    assert all(x is y for x, y in zip(tracked.measure(img), tracked.measure(render(cfg, scene, 98)[0]), strict=True))


def test_moved_added_and_removed_parts_are_measured_again():
    cfg = camera_cfg()
    pipe = Pipeline(cfg)
    st = pipe.tracker.stats
    layout = [(0.25, 0.10), (0.40, -0.15), (0.50, 0.12)]
    img, truth = render(cfg, pucks(cfg, layout), 0)
    assert match_err(pipe.measure(img), truth) < 0.0015
    # one part nudged 3 mm (4 px): re-found in its window, the others reused
    layout[1] = (0.403, -0.15)
    img, truth = render(cfg, pucks(cfg, layout), 1)
    assert match_err(pipe.measure(img), truth) < 0.0015
    assert (st.full_searches, st.refined, st.reused) == (1, 1, 2)
    # moved 80 mm: its track is lost -> full search, found at its new place
    layout[1] = (0.32, -0.08)
    img, truth = render(cfg, pucks(cfg, layout), 2)
    assert match_err(pipe.measure(img), truth) < 0.0015
    assert st.full_searches == 2
    # a part dropped beside the still ones: seen at once (the whole-image check)
    layout.append((0.55, -0.20))
    img, truth = render(cfg, pucks(cfg, layout), 3)
    assert match_err(pipe.measure(img), truth) < 0.0015
    assert st.full_searches == 3
    # and taken away again
    layout.pop(0)
    img, truth = render(cfg, pucks(cfg, layout), 4)
    assert match_err(pipe.measure(img), truth) < 0.0015
    assert st.full_searches == 4
    # reset: a new scene starts with a full search
    pipe.reset()
    pipe.measure(img)
    assert st.full_searches == 5


def test_tracked_stream_is_as_accurate_as_the_full_search():
    """Random scenes, several noisy frames each: the published (filtered) poses of the tracked
    pipeline are as close to the truth as those of the untracked one."""
    cfg = camera_cfg()
    errs = {True: [], False: []}
    for s in range(4):
        rng = np.random.default_rng([4711, s])
        scene = random_scene(cfg, rng, 3)
        for track in (True, False):
            pipe = Pipeline(cfg, track=track)
            for k in range(5):
                img, truth = render(cfg, scene, 10 * s + k)
                msg = pipe.process(Frame(image_bgr=img, seq=k, stamp_ns=k, source="test"))
            errs[track].append(match_err(msg.detections, truth))
    assert max(errs[True]) < 0.0015
    assert np.mean(errs[True]) <= np.mean(errs[False]) + 0.0002


# ----------------------------------------------------------------------------- markers


def _moved(T, dx_m):
    return F.make_T(np.eye(3), [dx_m, 0.0, 0.0]) @ T


def pose_err_m(pose, T_table_camera):
    """Distance between the located camera centre and the true one (workspace = table frame)."""
    return float(np.linalg.norm(pose.T_workspace_camera[:3, 3] - np.asarray(T_table_camera)[:3, 3]))


def test_markers_tracked_refound_and_lost():
    cfg = workspace_cfg()
    rng = np.random.default_rng(5)
    scene = random_scene(cfg, rng, 2)
    T0 = np.asarray(cfg.synthetic.T_table_camera, float)
    loc = WorkspaceLocator(cfg)
    p0 = loc.locate(render(cfg, scene, 0, T0)[0])
    assert pose_err_m(p0, T0) < 0.002
    # noise only: the same pose object
    assert loc.locate(render(cfg, scene, 1, T0)[0]) is p0
    assert (loc.stats.full_searches, loc.stats.reused) == (1, 1)
    # the camera nudged 1 mm: every marker moves ~1.5 px and is re-detected near its last place
    T1 = _moved(T0, dx_m=0.001)
    img1 = render(cfg, scene, 2, T1)[0]
    p1 = loc.locate(img1)
    assert loc.stats.refound == 1 and loc.stats.full_searches == 1
    fresh = WorkspaceLocator(cfg, track=False).locate(img1)
    np.testing.assert_allclose(p1.T_camera_workspace, fresh.T_camera_workspace, atol=1e-6)
    assert pose_err_m(p1, T1) < 0.002
    # moved 80 mm (~130 px, more than a marker's side): lost near their old places -> full search
    T2 = _moved(T0, dx_m=0.08)
    p2 = loc.locate(render(cfg, scene, 3, T2)[0])
    assert loc.stats.full_searches == 2 and pose_err_m(p2, T2) < 0.002
    # no markers at all: no pose (and the next frame searches in full again)
    img_none, _ = render_scene(cfg, scene, T2, rng=np.random.default_rng(4), markers=False)
    assert loc.locate(img_none) is None
    assert loc.locate(render(cfg, scene, 5, T2)[0]) is not None
    assert loc.stats.full_searches == 4


@pytest.mark.parametrize("track", [True, False])
def test_workspace_pipeline_stream(track):
    cfg = workspace_cfg()
    scene = random_scene(cfg, np.random.default_rng(8), 3)
    pipe = Pipeline(cfg, track=track)
    for k in range(4):
        img, truth = render(cfg, scene, k)
        found = pipe.measure(img)
        assert len(found) == 3
        assert max(min(np.hypot(m.position_m[0] - o.position_table_m[0], m.position_m[1] - o.position_table_m[1])
                       for m in found) for o in truth.objects) < 0.0015
    assert pipe.workspace.stats.full_searches == (1 if track else 4)
