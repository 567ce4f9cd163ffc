"""The scene renderer (several solids, nearest surface wins, rods with caps, exact anti-aliasing)
and the bin-picking scene family it is drawn from."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from agent.vision.camera import solids
from agent.vision.camera.render import (
    Lens,
    Lighting,
    Material,
    Part,
    Scene,
    TableLook,
    polygons_overlap,
    render,
)
from agent.vision.camera.scene import (
    FAMILY,
    MIN_CONTRAST,
    contrast,
    look_at_pose,
    sample_scene,
    workspace_rect,
)
from agent.vision.camera.synthetic import markers_in_view
from schemas.config import load_config
from tests.vision._vision_helpers import REPO

BIN = REPO / "config" / "bin.example.toml"
FLAT = Lighting(brightness=1.0, ambient=1.0)  # every surface shows exactly its albedo
WHITE, RED, GREEN = Material((255.0, 255.0, 255.0), 0.0), Material((0.0, 0.0, 255.0), 0.0), Material((0.0, 255.0, 0.0), 0.0)


@pytest.fixture(scope="module")
def cfg():
    return load_config(BIN)


def top_down(cfg, x=0.2, y=0.15, height_m=0.70):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, y, height_m]
    return T


def flat_scene(cfg, parts, T=None, **kw):
    return Scene(T_table_camera=top_down(cfg) if T is None else T, parts=tuple(parts), table=TableLook((0.0, 0.0, 0.0)),
                 light=FLAT, noise_std=0.0, blur_px=0.0, markers=kw.pop("markers", False), **kw)


def test_ray_solid_intersections_are_exact():
    d = np.array([0.0]), np.array([0.0]), np.array([-1.0])  # straight down from (0, 0, 0.7)
    t, *_n, face = solids.box(0.0, 0.0, 0.7, *d, 0.03, 0.01, 0.01)
    assert t[0] == pytest.approx(0.69) and face[0] == 0
    t, _nx, _ny, nz, face = solids.rod(0.0, 0.0, 0.7, *d, 0.06, 0.0085)
    assert t[0] == pytest.approx(0.7 - 0.017) and nz[0] == pytest.approx(1.0) and face[0] == 0
    t, *_ = solids.standing_cylinder(0.0, 0.0, 0.7, *d, 0.02, 0.015)
    assert t[0] == pytest.approx(0.685)
    # a horizontal ray from +x hits the puck's curved side, normal +x; one above it misses
    t, nx, *_rest, face = solids.standing_cylinder(np.array([0.5, 0.5]), 0.0, np.array([0.01, 0.02]),
                                                  np.array([-1.0, -1.0]), np.array([0.0, 0.0]), np.array([0.0, 0.0]),
                                                  0.02, 0.015)
    assert t[0] == pytest.approx(0.48) and nx[0] == pytest.approx(1.0) and face[0] == 1
    assert np.isinf(t[1])


def test_puck_area_is_exact_to_a_fraction_of_a_percent(cfg):
    # seen straight down at the principal point, no lens distortion: a disc of radius f*r/z px
    cfg0 = cfg.model_copy(update={"camera": cfg.camera.model_copy(update={"dist": (0.0, 0.0, 0.0, 0.0, 0.0)})})
    puck = Part("puck", "cylinder", 0.2, 0.15, 0.0, 0.040, 0.040, 0.015, WHITE)
    img, truth = render(cfg0, flat_scene(cfg0, [puck]))
    area_px = img[..., 0].astype(float).sum() / 255.0
    r_px = cfg0.camera.fx * 0.020 / (0.70 - 0.015)
    assert area_px == pytest.approx(math.pi * r_px ** 2, rel=0.002)
    u, v = truth.objects[0].pixel_uv
    assert (u, v) == pytest.approx((cfg0.camera.cx, cfg0.camera.cy), abs=1e-6)


def test_the_nearest_surface_wins_whatever_the_order(cfg):
    bar = Part("bar", "box", 0.2, 0.15, 0.3, 0.060, 0.020, 0.010, RED)
    puck_on_bar = Part("puck", "cylinder", 0.2, 0.15, 0.0, 0.016, 0.016, 0.015, GREEN, base_z_m=0.010)
    a, truth = render(cfg, flat_scene(cfg, [bar, puck_on_bar]))
    b, _ = render(cfg, flat_scene(cfg, [puck_on_bar, bar]))
    assert np.array_equal(a, b)
    u, v = (int(round(c)) for c in truth.objects[1].pixel_uv)
    assert tuple(a[v, u]) == (0, 255, 0)  # the puck on top hides the bar under it
    # a tilted camera: the tall puck beside a flat bar hides the bar's near end
    T = look_at_pose((0.2, 0.15, 0.0), 0.7, math.radians(20), math.pi, 0.0)
    bar2 = Part("bar", "box", 0.2, 0.15, 0.0, 0.060, 0.020, 0.010, RED)
    tall = Part("puck", "cylinder", 0.2 - 0.052, 0.15, 0.0, 0.040, 0.040, 0.040, GREEN)
    c, _ = render(cfg, flat_scene(cfg, [bar2, tall], T=T))
    d, _ = render(cfg, flat_scene(cfg, [tall, bar2], T=T))
    alone, _ = render(cfg, flat_scene(cfg, [bar2], T=T))
    assert np.array_equal(c, d)
    red_alone = int((alone[..., 2] > 128).sum())
    red_with = int(((c[..., 2] > 128) & (c[..., 1] < 128)).sum())
    assert red_with < red_alone - 50  # some of the bar is behind the puck


def test_a_rods_cap_covers_its_fraction_of_the_length(cfg):
    rod = Part("marker", "rod", 0.2, 0.15, 0.0, 0.125, 0.017, 0.017, RED, GREEN, cap_fraction=0.30)
    img, truth = render(cfg, flat_scene(cfg, [rod]))
    o = truth.objects[0]
    assert o.position_table_m[2] == pytest.approx(0.017) and o.length_m == pytest.approx(0.125)
    row = img[int(round(o.pixel_uv[1]))]
    red, green = int((row[:, 2] > 128).sum()), int((row[:, 1] > 128).sum())
    assert green / (red + green) == pytest.approx(0.30, abs=0.02)
    assert row[int(round(o.pixel_uv[0])) + 60, 1] > 128  # the cap is at the rod's +x end (yaw 0: image +u)


def test_lighting_shades_sides_and_keeps_face_up_contrast(cfg):
    light = Lighting(brightness=0.8, ambient=0.5, direction=(0.6, 0.0, 0.8))
    rod = Part("marker", "rod", 0.2, 0.15, math.pi / 2, 0.125, 0.017, 0.017, Material((200.0, 200.0, 200.0), 0.0))
    scene = Scene(top_down(cfg), (rod,), TableLook((100.0, 100.0, 100.0)), light, noise_std=0.0, blur_px=0.0,
                  markers=False)
    img, truth = render(cfg, scene)
    u, v = (int(round(c)) for c in truth.objects[0].pixel_uv)
    assert img[v, u + 60, 0] == pytest.approx(80, abs=1)  # the table: face up, 100 x 0.8
    assert img[v, u, 0] == pytest.approx(160, abs=2)  # the rod's top line: face up, 200 x 0.8
    # the flank facing the light (+x: image +u) is brighter than the one away from it
    assert int(img[v, u + 6, 0]) > int(img[v, u - 6, 0]) + 20


def test_markers_are_found_where_the_truth_says(cfg):
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                  cv2.aruco.DetectorParameters())
    for i in range(3):
        rng = np.random.default_rng([11, i])
        img, truth = render(cfg, sample_scene(cfg, rng), rng)
        corners, ids, _ = det.detectMarkers(img)
        assert ids is not None and sorted(ids.ravel().tolist()) == [0, 1, 2, 3]
        for k, c in zip(ids.ravel(), corners, strict=True):
            assert np.linalg.norm(c.reshape(4, 2).mean(axis=0) - truth.markers_px[int(k)]) < 1.0


def test_rendering_is_deterministic(cfg):
    a, ta = render(cfg, sample_scene(cfg, np.random.default_rng(5)), np.random.default_rng(1))
    b, tb = render(cfg, sample_scene(cfg, np.random.default_rng(5)), np.random.default_rng(1))
    assert np.array_equal(a, b) and ta.objects == tb.objects
    assert a.shape == (cfg.camera.height, cfg.camera.width, 3) and a.dtype == np.uint8


def test_family_scenes_keep_the_issues_ranges(cfg):
    x0, y0, x1, y1 = workspace_rect(cfg)
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    counts, touching, labels = set(), 0, set()
    for i in range(40):
        sc = sample_scene(cfg, np.random.default_rng([7, i]))
        T = sc.T_table_camera
        axis = T[:3, 2]
        assert math.degrees(math.acos(-axis[2])) <= 20.0 + 1e-6
        dist = float(np.linalg.norm(T[:3, 3] - centre))
        assert 0.55 - 0.015 <= dist <= 0.85 + 0.015
        assert markers_in_view(cfg, T)
        assert 0.6 <= sc.light.brightness <= 1.4 and 0 <= sc.light.gradient <= 0.3
        assert 0 < sc.noise_std <= 3.0 and 0 < sc.blur_px <= 1.0
        counts.add(len(sc.parts))
        for j, p in enumerate(sc.parts):
            labels.add(p.label)
            poly = p.footprint_xy()
            assert poly[:, 0].min() >= x0 and poly[:, 0].max() <= x1 and poly[:, 1].min() >= y0 and poly[:, 1].max() <= y1
            for m in cfg.workspace.markers:
                assert np.min(np.hypot(poly[:, 0] - m.x_m, poly[:, 1] - m.y_m)) >= FAMILY.marker_clearance_m - 1e-9
            assert contrast(p.body.bgr, sc.table.bgr) >= MIN_CONTRAST
            if p.shape == "rod":
                assert contrast(p.cap.bgr, p.body.bgr) >= MIN_CONTRAST and 0.2 <= p.cap_fraction <= 0.35
            spec = cfg.object(p.label)
            assert abs(p.length_m / spec.width_m - 1) <= 0.05 + 1e-9
            for q in sc.parts[j + 1:]:
                assert not polygons_overlap(poly, q.footprint_xy())
                grown = replace(q, length_m=q.length_m + 0.0004, width_m=q.width_m + 0.0004)
                touching += polygons_overlap(poly, grown.footprint_xy())
    assert counts <= set(range(1, 9)) and len(counts) >= 5
    assert labels == {"marker", "bar", "puck"}
    assert touching >= 5  # parts touch (gap < 0.2 mm) in some scenes


def test_parts_cast_shadows_away_from_the_light(cfg):
    el = math.radians(45.0)
    light = Lighting(brightness=1.0, ambient=0.4, direction=(math.cos(el), 0.0, math.sin(el)), shadow=1.0)
    puck = Part("puck", "cylinder", 0.2, 0.15, 0.0, 0.040, 0.040, 0.030, WHITE)
    scene = Scene(top_down(cfg), (puck,), TableLook((200.0, 200.0, 200.0)), light, noise_std=0.0, blur_px=0.0,
                  markers=False)
    img, truth = render(cfg, scene)
    u, v = (int(round(c)) for c in truth.objects[0].pixel_uv)
    r_px = cfg.camera.fx * 0.020 / 0.67
    shadow_px = cfg.camera.fx * 0.030 / 0.70  # a 30 mm tall puck under a 45 deg light: 30 mm of shadow
    behind = img[v, int(u - r_px - shadow_px / 2), 0]  # table +x is image +u: the shadow lies towards -u
    front = img[v, int(u + r_px + shadow_px / 2), 0]
    assert front == pytest.approx(200, abs=1) and behind == pytest.approx(200 * 0.4, abs=2)
    beyond = img[v, int(u - r_px - shadow_px - 8), 0]
    assert beyond == pytest.approx(200, abs=1)
    no_shadow, _ = render(cfg, replace(scene, light=replace(light, shadow=0.0)))
    assert no_shadow[v, int(u - r_px - shadow_px / 2), 0] == pytest.approx(200, abs=1)


def test_the_synthetic_cameras_scenes_occlude_too():
    from agent.vision.camera.synthetic import SceneObject, render_scene
    from schemas.config import ObjectSpec
    from tests.vision._vision_helpers import camera_cfg

    cfg = camera_cfg(dist=(0, 0, 0, 0, 0), noise_std=0.0, light_gradient=0.0, blur_px=0.0)
    tall = ObjectSpec(name="tall", width_m=0.04, height_m=0.04, thickness_m=0.08, color_bgr=(0, 200, 0))
    flat = ObjectSpec(name="flat", width_m=0.06, height_m=0.02, thickness_m=0.01, color_bgr=(0, 0, 200))
    # far off axis (camera above x = 0.35): the tall puck on the camera side hides the bar's near end
    scene = [SceneObject(flat, 0.62, 0.0, 0.0), SceneObject(tall, 0.565, 0.0)]  # 5 mm apart
    a, _ = render_scene(cfg, scene, noise=False)
    b, _ = render_scene(cfg, scene[::-1], noise=False)
    assert np.array_equal(a, b)
    alone, _ = render_scene(cfg, scene[:1], noise=False)
    assert int((a[..., 2] > 100).sum()) < int((alone[..., 2] > 100).sum()) - 20


def test_a_tilted_distorted_top_face_is_rendered_where_it_projects(cfg):
    # white top, black walls and table: the white mass is the top face alone; its area and centroid
    # match the polygon of the face's densely projected outline (lens distortion and tilt included)
    lens = Lens(cfg)
    for k in range(2):
        rng = np.random.default_rng(k)
        T = look_at_pose((0.2, 0.15, 0.0), float(rng.uniform(0.55, 0.85)), math.radians(float(rng.uniform(5, 20))),
                         float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3)))
        x, y, yaw = float(rng.uniform(0.1, 0.3)), float(rng.uniform(0.08, 0.22)), float(rng.uniform(-3, 3))
        bar = Part("bar", "box", x, y, yaw, 0.060, 0.020, 0.010, WHITE)
        img, _ = render(cfg, Scene(T, (bar,), TableLook((0.0, 0.0, 0.0)), Lighting(ambient=0.0), noise_std=0.0,
                                   blur_px=0.0, markers=False))
        w = img[..., 0].astype(float) / 255.0
        vs, us = np.mgrid[0:w.shape[0], 0:w.shape[1]]
        t = np.linspace(0.0, 1.0, 400, endpoint=False)
        outline = np.concatenate([np.c_[-0.03 + 0.06 * t, -0.01 + 0 * t], np.c_[0.03 + 0 * t, -0.01 + 0.02 * t],
                                  np.c_[0.03 - 0.06 * t, 0.01 + 0 * t], np.c_[-0.03 + 0 * t, 0.01 - 0.02 * t]])
        c, s = math.cos(yaw), math.sin(yaw)
        pts = np.c_[x + c * outline[:, 0] - s * outline[:, 1], y + s * outline[:, 0] + c * outline[:, 1],
                    np.full(len(outline), 0.010)]
        m = cv2.moments(lens.project(np.linalg.inv(T), pts).astype(np.float32))
        assert w.sum() == pytest.approx(m["m00"], rel=5e-4)
        centroid = ((w * us).sum() / w.sum(), (w * vs).sum() / w.sum())
        assert centroid == pytest.approx((m["m10"] / m["m00"], m["m01"] / m["m00"]), abs=0.02)
