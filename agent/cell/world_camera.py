"""`mock:HOST:PORT` frame source: the synthetic camera rendering the mock controller's world.

The simulation's world lives in `pickcell mock-ur` (parts with their true poses, the gripper, the
mill). This source reads it over the mock's control API and renders the parts lying on the table
and a part held still in the gripper (not one carried by a moving arm, nor those inside the
mill) through the
camera's *true* pose (`synthetic.T_table_camera`; in the simulated cell the table frame is the
robot base frame). The noise-free image is rendered again only when the visible scene changes;
each frame gets sensor noise from `NoiseBank` (< 1 ms).

With `[detector] kind = "learned"` (the bin cell, `config/bin.example.toml`) the world is rendered
by the scene renderer (`agent.vision.camera.render`: several parts, nearest surface wins, rods with
caps) in the workspace frame (the markers' frame, `handeye.T_base_workspace` in the base frame,
taken as true in the simulation), each part with the look the simulation gave it (`look` of the
world's part: shape, colours), the table and light of `[synthetic]`.

A control API that does not answer is a camera failure (`CameraError`): the vision agent retries
with back-off, as with a real camera. The world may also mark the camera as unplugged
(`world["camera_connected"] == False`, settable through the mock's control API), which the
simulation's fault tests use.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np

from agent.vision.camera.base import Frame
from agent.vision.camera.factory import register_source
from agent.vision.camera.synthetic import NoiseBank, SceneObject, render_scene
from schemas import frames as F
from schemas.base import now_ns
from schemas.config import CellConfig
from schemas.errors import ArmError, CameraError

log = logging.getLogger(__name__)



def parse_mock_spec(spec: str) -> tuple[str, int]:
    """`mock:HOST:PORT` or `mock:HOST` (port 30100) -> (host, port)."""
    rest = spec.removeprefix("mock:")
    host, _, port = rest.partition(":")
    if not host:
        raise CameraError(f"bad source {spec!r}: expected mock:HOST[:PORT]")
    try:
        return host, int(port) if port else 30100
    except ValueError:
        raise CameraError(f"bad source {spec!r}: port must be an integer") from None


def arm_still(world: dict[str, Any], tol_radps: float = 1e-3) -> bool:
    return max((abs(v) for v in world.get("qd") or [0.0]), default=0.0) < tol_radps


def scene_from_world(cfg: CellConfig, world: dict[str, Any]) -> list[SceneObject]:
    """The parts the camera sees, as SceneObjects (footprint centre, yaw, lift): those on the
    table, and the one in the gripper while the arm stands still (a calibration target held up to
    the camera). A part carried by a moving arm is not rendered: the camera does not need it, and
    re-rendering a moving part every frame would cost the simulation a core."""
    scene = []
    still = arm_still(world)
    for part in world.get("parts", []):
        loc = part.get("location")
        if loc != "table" and not (loc == "gripper" and still):
            continue
        try:
            spec = cfg.object(part["label"])
        except KeyError:
            log.debug("world part %s has label %r that no [[objects]] entry renders", part.get("part_id"), part.get("label"))
            continue
        T_base_part = F.pose_to_T(part["pose"])
        yaw_rad = math.atan2(T_base_part[1, 0], T_base_part[0, 0])
        top_z_m = float(T_base_part[2, 3])
        scene.append(SceneObject(spec=spec, x_m=float(T_base_part[0, 3]), y_m=float(T_base_part[1, 3]),
                                 yaw_rad=yaw_rad, base_z_m=top_z_m - spec.thickness_m))
    return scene


def _material(look: dict[str, Any] | None, key: str, fallback: tuple[float, float, float]):
    from agent.vision.camera.parts import Material

    bgr = (look or {}).get(key)
    spec = float((look or {}).get("specular", 0.08))
    shin = float((look or {}).get("shininess", 25.0))
    return Material(tuple(float(v) for v in bgr) if bgr is not None else fallback, spec, shin)


def bin_scene_from_world(cfg: CellConfig, world: dict[str, Any]):
    """The bin cell's world as a `render.Scene` in the workspace frame (see module docstring)."""
    from agent.vision.camera.parts import Lighting, Part, Scene, TableLook

    T_base_ws = np.asarray(cfg.handeye.T_base_workspace, float)
    T_ws_base = np.linalg.inv(T_base_ws)
    still = arm_still(world)
    parts = []
    for part in world.get("parts", []):
        loc = part.get("location")
        if loc != "table" and not (loc == "gripper" and still):
            continue
        look = part.get("look")
        try:
            spec = cfg.object(part["label"])
            shape = (look or {}).get("shape") or spec.resolved_shape
            fallback = tuple(float(v) for v in (spec.color_bgr or (128, 128, 128)))
        except KeyError:
            if not look:
                log.debug("world part %s: label %r has no [[objects]] entry and no look", part.get("part_id"),
                          part.get("label"))
                continue
            shape, fallback = look["shape"], (128.0, 128.0, 128.0)
        T = T_ws_base @ F.pose_to_T(part["pose"])
        yaw_rad = math.atan2(T[1, 0], T[0, 0])
        w, d, h = (float(v) for v in part["size_m"])
        if shape == "rod":
            length, width, height = w, h, h
        elif shape == "cylinder":
            length, width, height = w, w, h
        else:
            length, width, height = w, d, h
        cap = _material(look, "cap_bgr", fallback) if look and look.get("cap_bgr") is not None else None
        parts.append(Part(str(part["label"]), shape, float(T[0, 3]), float(T[1, 3]), yaw_rad, length, width, height,
                          _material(look, "body_bgr", fallback), cap,
                          float(look.get("cap_fraction", 0.0)) if cap is not None else 0.0,
                          base_z_m=float(T[2, 3]) - height))
    syn = cfg.synthetic
    T_ws_cam = T_ws_base @ np.asarray(syn.T_table_camera, float)
    xs = [m.x_m for m in cfg.workspace.markers] if cfg.workspace is not None else [0.0]
    ys = [m.y_m for m in cfg.workspace.markers] if cfg.workspace is not None else [0.0]
    el, az = math.radians(60.0), math.radians(35.0)
    light = Lighting(brightness=1.0, ambient=0.55,
                     direction=(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)),
                     gradient=syn.light_gradient, gradient_dir_rad=0.5,
                     gradient_centre_xy=((min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2),
                     gradient_span_m=max(max(xs) - min(xs), max(ys) - min(ys), 0.1), shadow=0.7)
    table = TableLook(bgr=tuple(float(v) for v in syn.table_bgr), texture_amplitude=0.02, texture_scale_m=0.004,
                      texture_seed=syn.seed % 4)
    return Scene(T_table_camera=T_ws_cam, parts=tuple(parts), table=table, light=light, noise_std=0.0,
                 blur_px=syn.blur_px)


class MockWorldCamera:
    """A FrameSource over the mock's world (see module docstring)."""

    def __init__(self, cfg: CellConfig, host: str, port: int = 30100, *, pace: bool = True,
                 seed: int | None = None) -> None:
        from robot.mock_ur.control import MockControl

        self.cfg = cfg
        self.source = f"mock:{host}:{port}"
        self._control = MockControl(host, port, timeout_s=2.0)
        self._rng = np.random.default_rng(cfg.synthetic.seed if seed is None else seed)
        self._pace = pace
        self._period_s = 1.0 / cfg.synthetic.rate_hz
        self._next_t = time.monotonic()
        self._seq = 0
        self._scene_key: tuple | None = None
        self._base: np.ndarray | None = None
        self._truth: Any = None
        self._noise = NoiseBank(cfg.synthetic.noise_std, self._rng)
        self._closed = False

    def read(self) -> Frame:
        if self._closed:
            raise CameraError(f"{self.source}: closed")
        if self._pace:
            delay = self._next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # pacing a simulated sensor at its frame rate
            self._next_t = max(self._next_t, time.monotonic()) + self._period_s
        try:
            world = self._control.world()
        except ArmError as e:
            raise CameraError(f"{self.source}: world not readable: {e}") from None
        if world.get("camera_connected") is False:
            raise CameraError(f"{self.source}: camera unplugged (simulated)")
        stamp_ns = now_ns()
        if self.cfg.detector.kind == "learned":
            from agent.vision.camera.render import render

            bin_scene = bin_scene_from_world(self.cfg, world)
            key = tuple((p.label, p.shape, round(p.x_m, 6), round(p.y_m, 6), round(p.yaw_rad, 6), round(p.base_z_m, 6),
                         p.body.bgr, None if p.cap is None else p.cap.bgr) for p in bin_scene.parts)
            if key != self._scene_key:
                self._base, self._truth = render(self.cfg, bin_scene, self._rng, noise=False)
                self._scene_key = key
        else:
            scene = scene_from_world(self.cfg, world)
            key = tuple((o.spec.name, round(o.x_m, 6), round(o.y_m, 6), round(o.yaw_rad, 6), round(o.base_z_m, 6))
                        for o in scene)
            if key != self._scene_key:
                self._base, self._truth = render_scene(self.cfg, scene, None, self._rng, noise=False)
                self._scene_key = key
        img = self._noise.apply(self._base)
        frame = Frame(image_bgr=img, seq=self._seq, stamp_ns=stamp_ns, source=self.source, truth=self._truth)
        self._seq += 1
        return frame

    def close(self) -> None:
        self._closed = True
        self._control.close()

    def __enter__(self) -> MockWorldCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_mock_source(arg: str, cfg: CellConfig) -> MockWorldCamera:
    """The `mock:HOST[:PORT]` frame source (registered with the vision agent's source factory)."""
    host, port = parse_mock_spec("mock:" + arg)
    return MockWorldCamera(cfg, host, port, pace=True)


register_source("mock", open_mock_source, "mock:HOST[:PORT]")
