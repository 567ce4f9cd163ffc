"""The cell configuration: TOML tables mapped 1:1 onto frozen pydantic models.

Every table forbids unknown keys, so a typo (`widht_m`) is an error that names the key. Errors
name the key path and the value received (see `load_config`).
"""

from __future__ import annotations

import logging
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import pydantic
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from schemas.errors import ConfigError

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]
Pose6 = tuple[float, float, float, float, float, float]
Matrix4 = tuple[
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
]
IDENTITY4: Matrix4 = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


class Section(BaseModel):
    """Every config table: frozen, unknown keys refused, and no float accepts nan or ±inf (TOML has both)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


def check_transform(value: Matrix4, name: str) -> Matrix4:
    """A 4x4 homogeneous transform: orthonormal rotation (det +1), last row [0, 0, 0, 1]."""
    T = np.asarray(value, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be 4x4, got shape {T.shape}")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation part is not a proper rotation (orthonormal, det +1)")
    return value


# ----------------------------------------------------------------------------- vision


class CellSection(Section):
    id: str = Field(default="cell-1", pattern=r"^[A-Za-z0-9_.\-]+$")


class CameraConfig(Section):
    """Pinhole intrinsics in px of the image as captured; `dist` in OpenCV order k1 k2 p1 p2 k3."""

    id: str = Field(default="cam-1", pattern=r"^[A-Za-z0-9_.\-]+$")
    width: int = Field(default=1280, gt=0)
    height: int = Field(default=720, gt=0)
    fx: float = Field(default=1000.0, gt=0)
    fy: float = Field(default=1000.0, gt=0)
    cx: float = 640.0
    cy: float = 360.0
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @field_validator("dist")
    @classmethod
    def _dist_len(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(v) not in (4, 5, 8, 12, 14):
            raise ValueError(f"dist needs 4, 5, 8, 12 or 14 coefficients (OpenCV order), got {len(v)}")
        return v

    def camera_matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def dist_coeffs(self) -> np.ndarray:
        return np.asarray(self.dist, dtype=float)


HsvRange = tuple[int, int, int, int, int, int]


class ObjectSpec(Section):
    """One object to find. `width_m`/`height_m` are the real size of the face the camera sees.

    `shape = "rod"` is a cylinder lying on its side: `width_m` is its length, `height_m` and
    `thickness_m` its diameter, and its position is the centre of its top line. `hsv` is needed by
    the colour detector (`[detector] kind = "hsv"`) only; the learned detector knows its classes.
    """

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")  # the label on the wire
    width_m: float = Field(gt=0)
    height_m: float = Field(gt=0)
    hsv: tuple[HsvRange, ...] = ()
    z_range_m: tuple[float, float] | None = None
    shape: Literal["cylinder", "box", "rod"] | None = None  # default: cylinder if width == height
    thickness_m: float = Field(default=0.02, gt=0)  # extent below the seen face (side wall, grasp)
    color_bgr: tuple[int, int, int] | None = None  # rendering colour in the synthetic camera

    @field_validator("hsv")
    @classmethod
    def _hsv_ranges(cls, v: tuple[HsvRange, ...]) -> tuple[HsvRange, ...]:
        for i, r in enumerate(v):
            h_lo, s_lo, v_lo, h_hi, s_hi, v_hi = r
            for name, x, top in (("h", h_lo, 179), ("h", h_hi, 179), ("s", s_lo, 255), ("s", s_hi, 255),
                                 ("v", v_lo, 255), ("v", v_hi, 255)):
                if not 0 <= x <= top:
                    raise ValueError(f"range {i}: {name} = {x} is outside the OpenCV scale 0..{top} (got {list(r)})")
            if h_lo > h_hi or s_lo > s_hi or v_lo > v_hi:
                raise ValueError(
                    f"range {i} is inverted (lo > hi) (got {list(r)}); for red, give two ranges "
                    "[[0,s,v,10,255,255],[170,s,v,179,255,255]] instead of wrapping"
                )
        return v

    @field_validator("z_range_m")
    @classmethod
    def _z_range(cls, v: tuple[float, float] | None) -> tuple[float, float] | None:
        if v is not None and not 0 < v[0] < v[1]:
            raise ValueError(f"z_range_m must be [near, far] with 0 < near < far, got {list(v)}")
        return v

    @property
    def resolved_shape(self) -> Literal["cylinder", "box", "rod"]:
        if self.shape is not None:
            return self.shape
        return "cylinder" if math.isclose(self.width_m, self.height_m, rel_tol=1e-6) else "box"


class Marker(Section):
    id: int = Field(ge=0)
    x_m: float
    y_m: float


class WorkspaceConfig(Section):
    """ArUco-marked workspace: marker centres in workspace metres; +z = x × y."""

    aruco_dict: str = "DICT_4X4_50"
    markers: tuple[Marker, ...] = Field(min_length=4)
    surface_offset_m: float = 0.0
    marker_size_m: float = Field(default=0.04, gt=0)  # printed side length (synthetic camera, pose checks)
    marker_square_m: float | None = Field(default=None, gt=0)  # the white square each marker is printed on (synthetic camera); default: one cell of margin

    @field_validator("aruco_dict")
    @classmethod
    def _dict_name(cls, v: str) -> str:
        import cv2

        if not v.startswith("DICT_") or not hasattr(cv2.aruco, v):
            raise ValueError(f"unknown ArUco dictionary {v!r} (e.g. DICT_4X4_50, DICT_5X5_100)")
        return v

    @field_validator("markers")
    @classmethod
    def _unique_ids(cls, v: tuple[Marker, ...]) -> tuple[Marker, ...]:
        ids = [m.id for m in v]
        if len(set(ids)) != len(ids):
            raise ValueError(f"marker ids must be unique, got {ids}")
        return v


class DetectorConfig(Section):
    """Which detector finds the parts, and its tuning.

    `kind = "hsv"` (the default) is the colour detector, tuned by the px fields below; `kind = "learned"`
    runs the rotated-box network of `model` (an ONNX file, path relative to the config file) on the
    rectified workspace image, keeping boxes scoring at least `min_score` after rotated NMS at `nms_iou`.
    `ends_model` (optional, learned only): the end-check network (`pickcell train ends`) that checks
    each rod's measured ends and axis, and has it measured again where they disagree.
    """

    kind: Literal["hsv", "learned"] = "hsv"
    model: str | None = None
    ends_model: str | None = None
    min_score: float = Field(default=0.5, ge=0, le=1)
    nms_iou: float = Field(default=0.3, gt=0, le=1)

    morph_kernel_px: int = Field(default=3, ge=1)
    erode_iterations: int = Field(default=1, ge=0)
    dilate_iterations: int = Field(default=1, ge=0)
    min_area_px: float = Field(default=80.0, ge=0)
    max_aspect_error: float = Field(default=0.25, ge=0)  # |measured w/h − configured w/h| / configured
    min_confidence: float = Field(default=0.3, ge=0, le=1)
    coarse_step: int = Field(default=2, ge=1, le=4)  # blobs are found at 1/step resolution, then refined at full
    edge_profile_px: float = Field(default=3.0, ge=1.5, le=8.0)  # sub-pixel edge search, px each side of the contour
    max_fit_rms_px: float = Field(default=1.0, gt=0)  # the seen face's shape fit (circle/rectangle) must be this good


class FilterConfig(Section):
    """Temporal filter: median over the last `window` frames; settled once the spread is small."""

    window: int = Field(default=10, ge=1)
    settle_tol_m: float = Field(default=0.001, gt=0)
    settle_tol_rad: float = Field(default=0.02, gt=0)
    gate_m: float = Field(default=0.02, gt=0)  # a detection within this of a track continues it
    max_missed_frames: int = Field(default=5, ge=0)


class AxisCalibration(Section):
    """Seed equation (2): true = (measured − d) / k."""

    k: float = 1.0
    d: float = 0.0

    @field_validator("k")
    @classmethod
    def _k_nonzero(cls, v: float) -> float:
        if v == 0:
            raise ValueError("k must not be 0")
        return v


class CalibrationConfig(Section):
    x: AxisCalibration = AxisCalibration()
    y: AxisCalibration = AxisCalibration()
    z: AxisCalibration = AxisCalibration()


class SyntheticObject(Section):
    """An object placed in the synthetic scene (workspace/table frame: metres, yaw rad)."""

    name: str
    x_m: float
    y_m: float
    yaw_rad: float = 0.0


class SyntheticConfig(Section):
    """The synthetic camera: where it is and what it sees (the simulation's ground truth).

    `T_table_camera` maps camera points into the table frame (table plane z = 0, +z up towards
    the camera).
    """

    T_table_camera: Matrix4 = (
        (1.0, 0.0, 0.0, 0.0),
        (0.0, -1.0, 0.0, 0.0),
        (0.0, 0.0, -1.0, 0.69),
        (0.0, 0.0, 0.0, 1.0),
    )
    table_bgr: tuple[int, int, int] = (170, 170, 170)
    noise_std: float = Field(default=2.0, ge=0)
    light_gradient: float = Field(default=0.15, ge=0, le=1)
    blur_px: float = Field(default=0.5, ge=0)  # optical blur (Gaussian sigma, px) before the noise
    wall_shade: float = Field(default=0.55, ge=0, le=1)  # side walls: this fraction of the face colour
    rate_hz: float = Field(default=30.0, gt=0)
    seed: int = 0
    scene: tuple[SyntheticObject, ...] = ()

    @field_validator("T_table_camera")
    @classmethod
    def _T(cls, v: Matrix4) -> Matrix4:
        return check_transform(v, "T_table_camera")


class VisionConfig(Section):
    """The vision agent (`pickcell vision`): its frame source, rates and camera retry back-off."""

    source: str = "synthetic"  # synthetic | device:N | file:PATH | stream:URL | folder:PATH
    max_rate_hz: float = Field(default=30.0, gt=0)  # frames processed per second, at most
    preview_hz: float = Field(default=2.0, ge=0, le=2.0)  # JPEG previews per second; 0 = none
    preview_jpeg_quality: int = Field(default=80, ge=10, le=100)
    preview_keep: int = Field(default=100, ge=1)  # --preview-dir keeps the newest N files
    camera_retry_initial_s: float = Field(default=0.1, gt=0)  # back-off doubles from this ...
    camera_retry_max_s: float = Field(default=5.0, gt=0)  # ... up to this
    loop_source: bool = False  # reopen a finite source (video file, folder) when it ends
    outbox_size: int = Field(default=8, ge=1)  # frames waiting for the bus; the oldest is dropped

    @model_validator(mode="after")
    def _retry(self) -> VisionConfig:
        if self.camera_retry_initial_s > self.camera_retry_max_s:
            raise ValueError(f"camera_retry_initial_s must not exceed camera_retry_max_s, got "
                             f"{self.camera_retry_initial_s} > {self.camera_retry_max_s}")
        return self


# ----------------------------------------------------------------------------- robot


class RobotConfig(Section):
    """The arm and how the agent drives it. Speeds in m/s, m/s², rad/s, rad/s²."""

    host: str = "127.0.0.1"
    speed_mps: float = Field(default=0.25, gt=0, le=1.0)
    accel_mps2: float = Field(default=1.2, gt=0, le=5.0)
    joint_speed_radps: float = Field(default=1.05, gt=0, le=3.14)
    joint_accel_radps2: float = Field(default=1.4, gt=0, le=10.0)
    reduced_speed_factor: float = Field(default=0.25, gt=0, le=1.0)  # after any stop or reset
    tcp_offset_pose: Pose6 = (0.0, 0.0, 0.15, 0.0, 0.0, 0.0)  # flange -> grasp point, [x,y,z,rx,ry,rz]
    payload_kg: float = Field(default=0.2, ge=0)
    home_q_rad: Pose6 = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
    watchdog_min_hz: float = Field(default=4.0, gt=0)  # 250 ms: stops a stalled agent, tolerates scheduling noise
    auto_unlock_protective_stop: bool = False
    move_timeout_s: float = Field(default=30.0, gt=0)
    state_rate_hz: float = Field(default=10.0, gt=0)
    retreat_height_m: float = Field(default=0.10, gt=0)  # straight up from the actual pose after a stop/restart
    move_poll_hz: float = Field(default=100.0, gt=0)  # how often an async move's progress is polled
    reconnect_initial_s: float = Field(default=0.2, gt=0)  # driver restart back-off doubles from this ...
    reconnect_max_s: float = Field(default=5.0, gt=0)  # ... up to this
    reconnect_timeout_s: float = Field(default=30.0, gt=0)  # a job waits this long for the arm, then is rejected
    driver_call_timeout_s: float = Field(default=10.0, gt=0)  # a driver call that takes longer kills the driver
    position_tolerance_m: float = Field(default=0.002, gt=0)  # a move ended this close to its target succeeded

    @model_validator(mode="after")
    def _backoff(self) -> RobotConfig:
        if self.reconnect_initial_s > self.reconnect_max_s:
            raise ValueError(f"reconnect_initial_s must not exceed reconnect_max_s, got "
                             f"{self.reconnect_initial_s} > {self.reconnect_max_s}")
        return self


class HandEyeConfig(Section):
    """The hand-eye result and its quality gate (`pickcell calibrate handeye` writes these).

    `calibration_status`: "nominal" (set by hand, e.g. the simulated cell's design pose),
    "passed" or "failed" (the solver's residuals against `max_rms_m`/`max_rot_rad`). The robot agent
    refuses to pick while it is "failed".
    """

    T_base_camera: Matrix4 = IDENTITY4
    T_base_workspace: Matrix4 = IDENTITY4
    calibration_id: str | None = None
    calibration_status: Literal["nominal", "passed", "failed"] = "nominal"
    residual_rms_m: float | None = Field(default=None, ge=0)
    residual_rot_rad: float | None = Field(default=None, ge=0)
    max_rms_m: float = Field(default=0.002, gt=0)  # the gate: refuse a calibration worse than this ...
    max_rot_rad: float = Field(default=0.005, gt=0)  # ... or than this rotation error (held-out check)
    target_offset_m: Vec3 = (0.0, 0.0, 0.0)  # the calibration target's seen centre in the TCP frame
    grid_min_m: Vec3 = (0.17, -0.15, 0.03)  # calibration poses: a box in the base frame the camera sees
    grid_max_m: Vec3 = (0.53, 0.15, 0.13)

    @field_validator("T_base_camera", "T_base_workspace")
    @classmethod
    def _T(cls, v: Matrix4, info: Any) -> Matrix4:
        return check_transform(v, info.field_name)


class PickConfig(Section):
    zone_min_m: Vec3 = (-0.6, -0.6, -0.05)
    zone_max_m: Vec3 = (0.6, 0.6, 0.40)
    approach_height_m: float = Field(default=0.10, gt=0)
    grasp_depth_m: float = 0.0
    max_detection_age_s: float = Field(default=1.0, gt=0)
    min_confidence: float = Field(default=0.5, ge=0, le=1)
    detection_timeout_s: float = Field(default=10.0, gt=0)
    detection_lead_s: float = Field(default=0.0, ge=0)  # a frame stamped this long before the delivery still counts
    max_clock_skew_s: float = Field(default=0.5, ge=0)  # a frame stamped further in the future is refused
    journal_path: str = "pickcell-jobs.sqlite3"
    max_queued: int = Field(default=32, ge=1)  # deliveries waiting beyond this are rejected: "queue full"

    @model_validator(mode="after")
    def _zone(self) -> PickConfig:
        for axis, lo, hi in zip("xyz", self.zone_min_m, self.zone_max_m, strict=True):
            if not lo < hi:
                raise ValueError(f"zone_min_m must be below zone_max_m on every axis, got {axis}: {lo} >= {hi}")
        return self


class GripperConfig(Section):
    """Digital IO bits: 0-7 standard, 8-15 configurable, 16-17 tool (as in actual_digital_*_bits)."""

    close_output_bit: int = Field(default=16, ge=0, le=17)
    held_input_bit: int = Field(default=16, ge=0, le=17)
    close_timeout_s: float = Field(default=2.0, gt=0)
    # The fingers' geometry, for grasp selection among several parts: the jaws open to `max_opening_m`;
    # each finger is `finger_width_m` wide (along the closing line's normal) and `finger_depth_m` thick
    # (along the closing line), and must land clear of every neighbouring part.
    max_opening_m: float = Field(default=0.085, gt=0)
    finger_width_m: float = Field(default=0.020, gt=0)
    finger_depth_m: float = Field(default=0.010, gt=0)


class MillConfig(Section):
    """The CNC mill's handshake on digital IO (bit numbering as in GripperConfig) and its waypoints."""

    door_open_output_bit: int = Field(default=0, ge=0, le=17)  # robot asks: open (1) / close (0) the door
    vise_clamp_output_bit: int = Field(default=1, ge=0, le=17)
    cycle_start_output_bit: int = Field(default=2, ge=0, le=17)
    door_open_input_bit: int = Field(default=0, ge=0, le=17)
    door_closed_input_bit: int = Field(default=1, ge=0, le=17)
    vise_clamped_input_bit: int = Field(default=2, ge=0, le=17)
    busy_input_bit: int = Field(default=3, ge=0, le=17)
    cycle_complete_input_bit: int = Field(default=4, ge=0, le=17)
    waypoints_pose: tuple[Pose6, ...] = ((0.0, -0.45, 0.35, 3.14159, 0.0, 0.0),)
    vise_pose: Pose6 = (0.15, -0.55, 0.12, 3.14159, 0.0, 0.0)
    door_timeout_s: float = Field(default=10.0, gt=0)
    step_timeout_s: float = Field(default=10.0, gt=0)
    cycle_timeout_s: float = Field(default=60.0, gt=0)


class MockConfig(Section):
    """The mock controller's world: timings and safety limits (used by `pickcell mock-ur`)."""

    controller_version: str = "5.11.1.108318"
    serial_number: str = "20235500001"
    safety_min_m: Vec3 = (-0.9, -0.9, -0.10)
    safety_max_m: Vec3 = (0.9, 0.9, 1.0)
    gripper_close_s: float = Field(default=0.2, ge=0)
    grasp_tolerance_m: float = Field(default=0.004, gt=0)
    door_move_s: float = Field(default=0.5, ge=0)
    clamp_s: float = Field(default=0.3, ge=0)
    cycle_s: float = Field(default=1.0, ge=0)
    speed_scale: float = Field(default=1.0, gt=0)  # > 1 runs the motion faster than real time
    initial_q_rad: Pose6 = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)  # joints at start / reset
    table_z_m: float = 0.0  # the table surface in the base frame; released parts land on it
    vise_region_m: Vec3 = (0.03, 0.03, 0.05)  # half-extents around [mill] vise_pose: released there = in the vise
    pstop_stops_program: bool = True  # a protective stop also ends the running program (reupload after unlock)
    pstop_unlock_delay_s: float = Field(default=0.0, ge=0)  # real controllers refuse an unlock for 5 s
    tick_hz: float = Field(default=500.0, gt=0, le=1000.0)  # control cycle and the fastest RTDE stream
    max_events: int = Field(default=100_000, ge=100)  # the event log keeps the newest N


# ----------------------------------------------------------------------------- simulation


class SimConfig(Section):
    """`pickcell sim`: where the simulated mobile robot drops parts (base frame) and how long a job may take."""

    delivery_zone_min_m: tuple[float, float] = (0.28, -0.12)
    delivery_zone_max_m: tuple[float, float] = (0.48, 0.12)
    label: str | None = None  # object delivered; default: the first configured object
    job_timeout_s: float = Field(default=120.0, gt=0)
    ack_timeout_s: float = Field(default=60.0, gt=0)

    @model_validator(mode="after")
    def _zone(self) -> SimConfig:
        for axis, lo, hi in zip("xy", self.delivery_zone_min_m, self.delivery_zone_max_m, strict=True):
            if not lo < hi:
                raise ValueError(f"delivery_zone_min_m must be below delivery_zone_max_m, got {axis}: {lo} >= {hi}")
        return self


# ----------------------------------------------------------------------------- bus


MAX_MESSAGE_BYTES = 16 * 1024 * 1024  # zenoh drops a message over this before reassembling it (schemas.bus)


class LimitsConfig(Section):
    """What a receiver accepts, checked before a payload is parsed (bytes), then after (counts).

    A payload over its limit is a logged, counted rejection (`Bus.rejected`); the receiver keeps
    serving. The defaults are ~20x what the cell sends (a 30 Hz frame of a few detections is
    ~1-3 KB; a DeliveryEvent ~200 B).
    """

    detection_frame_bytes: int = Field(default=256 * 1024, ge=1024, le=MAX_MESSAGE_BYTES)
    max_detections: int = Field(default=64, ge=1)
    delivery_event_bytes: int = Field(default=4 * 1024, ge=256, le=MAX_MESSAGE_BYTES)
    job_status_bytes: int = Field(default=16 * 1024, ge=1024, le=MAX_MESSAGE_BYTES)
    robot_state_bytes: int = Field(default=8 * 1024, ge=1024, le=MAX_MESSAGE_BYTES)
    preview_bytes: int = Field(default=4 * 1024 * 1024, ge=1024, le=MAX_MESSAGE_BYTES)  # one JPEG preview
    query_bytes: int = Field(default=4 * 1024, ge=256, le=MAX_MESSAGE_BYTES)  # the payload of a query to a queryable


class TlsConfig(Section):
    root_ca_certificate: str
    connect_certificate: str | None = None
    connect_private_key: str | None = None
    enable_mtls: bool = True
    verify_name_on_connect: bool = True


class ZenohConfig(Section):
    mode: Literal["client", "peer"] = "client"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    tls: TlsConfig | None = None


# ----------------------------------------------------------------------------- AMR bridge (VDA 5050)


_TOPIC_LEVEL = r"^[^/+#$]+$"  # one MQTT topic level: no '/', no wildcards, no '$'


class VdaVehicle(Section):
    """One vehicle the AMR bridge listens to (its topics' manufacturer and serialNumber levels)."""

    manufacturer: str = Field(min_length=1, pattern=_TOPIC_LEVEL)
    serial_number: str = Field(min_length=1, pattern=_TOPIC_LEVEL)


class AmrConfig(Section):
    """`pickcell amr-bridge`: VDA 5050 vehicles over MQTT -> acknowledged DeliveryEvents (docs/vda5050.md).

    A `drop` action is at this cell's station when its node's `nodeId` or its `stationName`
    parameter equals `station`; its `loadType` names the object via `load_types` (VDA loadType ->
    `[[objects]]` name). `mqtts://` uses `ca_file` (else the system's CAs) and, for client
    certificates, `cert_file` + `key_file`; relative paths are relative to the config file.
    """

    protocol: Literal["vda5050"] = "vda5050"
    mqtt_url: str = "mqtt://127.0.0.1:1883"
    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    username: str | None = None
    password_file: str | None = None  # the password is the file's first line
    interface_name: str = Field(default="uagv", min_length=1, pattern=_TOPIC_LEVEL)
    major_version: Literal["v2"] = "v2"  # VDA 5050 2.x (2.0.0, 2.1.0)
    vehicles: Annotated[
        Annotated[Literal["*"], pydantic.Tag("all")] | Annotated[tuple[VdaVehicle, ...], pydantic.Tag("list")],
        pydantic.Discriminator(lambda v: "all" if isinstance(v, str) else "list")] = "*"
    station: str = Field(min_length=1)
    load_types: dict[str, str] = Field(default_factory=dict)
    keepalive_s: int = Field(default=15, ge=5, le=600)  # the spec suggests ~15 s for the last will to fire
    ack_timeout_s: float = Field(default=30.0, gt=0)  # one delivery attempt; the bridge then tries again
    robot_state_timeout_s: float = Field(default=2.0, gt=0)  # no RobotState for this long: station not ready
    job_timeout_s: float = Field(default=600.0, gt=0)  # how long a delivery's job is followed to its end
    # The orders seen, kept on disk so that a restarted bridge still knows a drop sent before (VDA orders
    # are not retained by the broker); None: memory only. Relative paths: as [pick] journal_path.
    orders_path: str | None = None

    @field_validator("mqtt_url")
    @classmethod
    def _url(cls, v: str) -> str:
        from urllib.parse import urlsplit

        u = urlsplit(v)
        if u.scheme not in ("mqtt", "mqtts") or not u.hostname:
            raise ValueError("mqtt_url must be mqtt://HOST:PORT or mqtts://HOST:PORT")
        try:
            u.port  # noqa: B018 - raises for a port that is not a number in 0..65535
        except ValueError:
            raise ValueError("mqtt_url has an invalid port") from None
        if u.path not in ("", "/") or u.query or u.username or u.password:
            raise ValueError("mqtt_url takes only scheme, host and port (credentials: username, password_file)")
        return v

    @field_validator("vehicles", mode="before")
    @classmethod
    def _vehicles(cls, v: Any) -> Any:
        if isinstance(v, str) and v != "*":
            raise ValueError('vehicles must be "*" (every vehicle) or a list of {manufacturer, serial_number}')
        return v

    @field_validator("load_types")
    @classmethod
    def _load_types(cls, v: dict[str, str]) -> dict[str, str]:
        import re

        for load_type, name in v.items():
            if not re.fullmatch(r"[A-Za-z0-9_.\-]{1,64}", name):
                raise ValueError(f"load_types.{load_type}: {name!r} is not an object name")
        return v

    @model_validator(mode="after")
    def _tls(self) -> AmrConfig:
        tls_files = [k for k in ("ca_file", "cert_file", "key_file") if getattr(self, k)]
        if tls_files and not self.mqtt_url.startswith("mqtts://"):
            raise ValueError(f"{tls_files[0]} needs an mqtts:// mqtt_url")
        if (self.cert_file is None) != (self.key_file is None):
            raise ValueError("cert_file and key_file go together (the client certificate and its key)")
        if self.password_file is not None and self.username is None:
            raise ValueError("password_file needs username")
        return self
# ----------------------------------------------------------------------------- recording


class RecordSection(Section):
    """Recording (`pickcell record`): the failed-job snapshot keeps the last `snapshot_s` seconds of
    the cell's traffic and writes `<journal dir>/jobs/job-<id>.mcap` `after_s` after a job fails or is
    rejected. `chunk_flush_s`: a chunk is closed at least this often, so a recorder killed outright
    (SIGKILL, power loss) loses at most this much of its file."""

    snapshot_s: float = Field(default=20.0, gt=0, le=600)
    after_s: float = Field(default=2.0, ge=0, le=60)
    chunk_flush_s: float = Field(default=1.0, gt=0, le=60)


# ----------------------------------------------------------------------------- the cell


class CellConfig(Section):
    cell: CellSection = CellSection()
    camera: CameraConfig = CameraConfig()
    objects: tuple[ObjectSpec, ...] = Field(default=(), min_length=0)
    workspace: WorkspaceConfig | None = None
    detector: DetectorConfig = DetectorConfig()
    filter: FilterConfig = FilterConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    synthetic: SyntheticConfig = SyntheticConfig()
    vision: VisionConfig = VisionConfig()
    robot: RobotConfig = RobotConfig()
    handeye: HandEyeConfig = HandEyeConfig()
    pick: PickConfig = PickConfig()
    gripper: GripperConfig = GripperConfig()
    mill: MillConfig = MillConfig()
    mock: MockConfig = MockConfig()
    zenoh: ZenohConfig = ZenohConfig()
    limits: LimitsConfig = LimitsConfig()
    sim: SimConfig = SimConfig()
    amr: AmrConfig | None = None  # the VDA 5050 AMR bridge (`pickcell amr-bridge`)
    record: RecordSection = RecordSection()
    _source_path: Path | None = PrivateAttr(default=None)  # the file it was loaded from (set by load_config)

    def resolve_path(self, path: str) -> Path:
        """A path named in the config: a relative one is relative to the config file's folder."""
        p = Path(path)
        if p.is_absolute() or self._source_path is None:
            return p
        return self._source_path.parent / p

    @model_validator(mode="after")
    def _names(self) -> CellConfig:
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError(f"objects: names must be unique, got {names}")
        for s in self.synthetic.scene:
            if s.name not in names:
                raise ValueError(f"synthetic.scene: object {s.name!r} is not among objects {names}")
        if self.detector.kind == "hsv":
            bare = [o.name for o in self.objects if not o.hsv]
            if bare:
                raise ValueError(f"objects {bare}: the colour detector ([detector] kind = \"hsv\") needs at "
                                 "least one hsv range per object")
        elif self.detector.model is None:
            raise ValueError('[detector] kind = "learned" needs model = "<path to the .onnx file>"')
        return self

    @model_validator(mode="after")
    def _amr_load_types(self) -> CellConfig:
        names = [o.name for o in self.objects]
        for load_type, name in (self.amr.load_types.items() if self.amr else ()):
            if name not in names:
                raise ValueError(f"amr.load_types.{load_type}: object {name!r} is not among objects {names}")
        return self

    def object(self, name: str) -> ObjectSpec:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(name)


def _loc(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def _value_at(data: Any, loc: tuple[int | str, ...]) -> Any:
    cur = data
    for part in loc:
        try:
            cur = cur[part]
        except (KeyError, IndexError, TypeError):
            return None
    return cur


def format_validation_error(err: ValidationError, data: Any, source: str) -> str:
    """One line naming each bad key and the value it got."""
    parts = []
    for e in err.errors():
        loc = tuple(p for p in e["loc"] if not (isinstance(p, str) and p.startswith("function-")))
        key = _loc(loc)
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            parts.append(f"{key}: unknown key (got {e.get('input')!r})")
        elif e["type"] == "missing":
            parts.append(f"{key}: required key is missing")
        else:
            got = _value_at(data, loc) if loc else e.get("input")
            parts.append(f"{key}: {msg} (got {got!r})")
    return f"invalid config {source}: " + "; ".join(parts)


def parse_config(data: dict[str, Any], source: str = "<dict>") -> CellConfig:
    try:
        return CellConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, data, source)) from None


def read_config_text(path: str | Path) -> str:
    """The text of a config file, or a `ConfigError` that says why it cannot be read."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except OSError as e:
        raise ConfigError(f"cannot read config {p}: {e.strerror}") from None


def load_config(path: str | Path | None) -> CellConfig:
    """Load and validate a cell config; `None` gives the built-in defaults (no objects)."""
    if path is None:
        return CellConfig()
    p = Path(path)
    text = read_config_text(p)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config {p} is not valid TOML: {e}") from None
    cfg = parse_config(data, str(p))
    cfg._source_path = p
    log.debug("loaded config %s: %s", p, cfg.model_dump_json())
    return cfg
