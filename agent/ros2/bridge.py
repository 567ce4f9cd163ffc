"""`pickcell ros2`: the cell in ROS 2 (rmw_zenoh format) over the cell's own Zenoh router.

    pickcell ros2 --config cell.toml --connect tcp/127.0.0.1:7447 --domain-id 0

A ROS 2 Jazzy machine with `RMW_IMPLEMENTATION=rmw_zenoh_cpp` whose session connects to the same
router sees node `/pickcell_<cell>` and its topics (cell ids become ROS names: `-` and `.` -> `_`):

- `/tf_static` (tf2_msgs/TFMessage, reliable, transient local): `base` -> `<camera id>` from
  `[handeye] T_base_camera` (the camera's optical frame: +z forward, +x right, +y down) and
  `base` -> `workspace` from `T_base_workspace`;
- `/tf`: `base` -> `<label>_<track_id>` for every settled detection (the part's seen face centre,
  +z up, +x along its width axis) and `base` -> `tool0` (the flange: the RobotState TCP pose less
  `[robot] tcp_offset_pose`);
- `/joint_states` (the six UR joint names), `/pickcell/<cell>/detections` (geometry_msgs/PoseArray
  in `base`, every detection) and `/pickcell/<cell>/preview/compressed` (sensor_msgs/CompressedImage).

`base` is the UR controller's base frame as the UR ROS 2 driver names it; stamps are the messages'
`stamp_ns` (a preview's: when it arrived). The frame conversions are pure functions below.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from agent.ros2 import messages as M
from agent.ros2 import rmw
from agent.ros2.node import Ros2Node
from robot.planner import detection_to_base
from schemas import frames, keys
from schemas.bus import Handle, ZenohBus
from schemas.config import CellConfig
from schemas.errors import ConfigError
from schemas.robot import RobotState
from schemas.vision import DetectionFrame

log = logging.getLogger(__name__)

BASE = "base"
TOOL0 = "tool0"
WORKSPACE = "workspace"


def node_name(cell_id: str) -> str:
    return f"pickcell_{rmw.ros_name_chunk(cell_id)}"


def cell_topic(cell_id: str, rest: str) -> str:
    return f"/pickcell/{rmw.ros_name_chunk(cell_id)}/{rest}"


def static_transforms(cfg: CellConfig, stamp_ns: int) -> list[Any]:
    he = cfg.handeye
    return [M.transform_stamped(np.asarray(he.T_base_camera), BASE, cfg.camera.id, stamp_ns),
            M.transform_stamped(np.asarray(he.T_base_workspace), BASE, WORKSPACE, stamp_ns)]


def T_base_part(det: Any, frame_id: str, cfg: CellConfig) -> np.ndarray:
    """The part's frame in the base frame: the seen face centre, +z up, +x along its width axis."""
    p_base_m, yaw_rad = detection_to_base(det, frame_id, cfg.handeye)
    return frames.make_T(frames.rot_z(yaw_rad), p_base_m)


def part_frames(frame: DetectionFrame, cfg: CellConfig, settled_only: bool) -> list[tuple[str, np.ndarray]]:
    out = []
    for i, d in enumerate(frame.detections):
        if settled_only and not d.settled:
            continue
        try:
            T = T_base_part(d, frame.frame_id, cfg)
        except ValueError as e:  # a vertical width axis: no yaw to give
            log.debug("detection %s: %s", d.label, e)
            continue
        out.append((f"{d.label}_{d.track_id if d.track_id is not None else i}", T))
    return out


def T_base_tool0(state: RobotState, cfg: CellConfig) -> np.ndarray | None:
    if state.tcp_pose_rotvec is None:
        return None
    T_base_tcp = frames.pose_to_T(state.tcp_pose_rotvec)
    return T_base_tcp @ frames.inv(frames.pose_to_T(cfg.robot.tcp_offset_pose))


def check_domain(domain_id: int) -> int:
    if not 0 <= domain_id <= 232:
        raise ConfigError(f"--domain-id must be 0..232 (ROS_DOMAIN_ID), got {domain_id}")
    return domain_id


class Ros2Bridge:
    def __init__(self, cfg: CellConfig, bus: ZenohBus, domain_id: int = 0) -> None:
        check_domain(domain_id)
        self.cfg, self.bus = cfg, bus
        self.node = Ros2Node(bus.session, domain_id, node_name(cfg.cell.id))
        c = cfg.cell.id
        self.tf_static = self.node.advertise("/tf_static", M.TF_MESSAGE, rmw.TF_STATIC_QOS)
        self.tf = self.node.advertise("/tf", M.TF_MESSAGE, rmw.TF_QOS)
        self.joints = self.node.advertise("/joint_states", M.JOINT_STATE, rmw.SENSOR_QOS)
        self.detections = self.node.advertise(cell_topic(c, "detections"), M.POSE_ARRAY, rmw.SENSOR_QOS)
        self.preview = self.node.advertise(cell_topic(c, "preview/compressed"), M.COMPRESSED_IMAGE, rmw.SENSOR_QOS)
        self._handles: list[Handle] = []
        self.sent = {"tf_static": 0, "tf": 0, "joint_states": 0, "detections": 0, "preview": 0}

    def start(self) -> None:
        self.tf_static.publish(M.tf_message(static_transforms(self.cfg, time.time_ns())))
        self.sent["tf_static"] += 1
        lim, c = self.cfg.limits, self.cfg.cell.id
        self._handles += [
            self.bus.subscribe(keys.detections_key(c), DetectionFrame, self.on_frame, max_bytes=lim.detection_frame_bytes),
            self.bus.subscribe(keys.robot_state_key(c), RobotState, self.on_state, max_bytes=lim.robot_state_bytes),
            self.bus.subscribe_bytes(keys.preview_key(c), self.on_preview, max_bytes=lim.preview_bytes),
        ]
        log.warning("ROS 2 node /%s on domain %d: %s", self.node.name, self.node.domain_id,
                    ", ".join(p.topic for p in self.node.publishers))

    def on_frame(self, frame: DetectionFrame) -> None:
        if frame.cell_id != self.cfg.cell.id:
            return
        settled = part_frames(frame, self.cfg, settled_only=True)
        if settled:
            self.tf.publish(M.tf_message([M.transform_stamped(T, BASE, child, frame.stamp_ns) for child, T in settled]))
            self.sent["tf"] += 1
        poses = [T for _, T in part_frames(frame, self.cfg, settled_only=False)]
        self.detections.publish(M.pose_array(poses, BASE, frame.stamp_ns))
        self.sent["detections"] += 1

    def on_state(self, state: RobotState) -> None:
        if state.cell_id != self.cfg.cell.id:
            return
        T = T_base_tool0(state, self.cfg)
        if T is not None:
            self.tf.publish(M.tf_message([M.transform_stamped(T, BASE, TOOL0, state.stamp_ns)]))
            self.sent["tf"] += 1
        if state.joints_rad is not None:
            self.joints.publish(M.joint_state(state.joints_rad, state.stamp_ns))
            self.sent["joint_states"] += 1

    def on_preview(self, jpeg: bytes) -> None:
        self.preview.publish(M.compressed_image(jpeg, self.cfg.camera.id, time.time_ns()))
        self.sent["preview"] += 1

    def close(self) -> None:
        for h in self._handles:
            h.undeclare()
        self._handles.clear()
        self.node.close()


def run_ros2(config_path: Path | None, *, connect: list[str], domain_id: int, tls_dir: Path | None = None,
             identity: str | None = None) -> int:
    """`pickcell ros2` until SIGINT/SIGTERM."""
    import signal

    from schemas.config import load_config
    from schemas.tls import open_bus

    cfg = load_config(config_path)
    check_domain(domain_id)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with open_bus(cfg.zenoh, connect=connect, tls_dir=tls_dir, identity=identity) as bus:
        bridge = Ros2Bridge(cfg, bus, domain_id)
        try:
            bridge.start()
            while not stop.wait(0.5):
                pass
        finally:
            bridge.close()
    return 0
