"""ROS 2 messages of the cell as CDR bytes, through the `rosbags` package's Jazzy typestore (its
message definitions, CDR serializer and RIHS01 type hashes): no ROS installation needed.

Pure: transforms (4x4, `T_parent_child` maps child-frame points into the parent frame) become
`geometry_msgs/TransformStamped` (translation + unit quaternion x, y, z, w), stamps come from
`stamp_ns`.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache
from typing import Any

import numpy as np

TF_MESSAGE = "tf2_msgs/msg/TFMessage"
JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
# The six joints as the UR ROS 2 driver names them.
UR_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
             "wrist_3_joint")


@cache
def typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def type_hash(ros_type: str) -> str:
    """`RIHS01_<sha256 hex>` of a message type (the hash in rmw_zenoh's keys and tokens)."""
    return typestore().hash_rihs01(ros_type)


def _t(name: str) -> Any:
    return typestore().types[name]


def stamp(stamp_ns: int) -> Any:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return _t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec)


def header(stamp_ns: int, frame_id: str) -> Any:
    return _t("std_msgs/msg/Header")(stamp=stamp(stamp_ns), frame_id=frame_id)


def quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method, stable at any angle)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    diag = [tr, R[0, 0], R[1, 1], R[2, 2]]
    k = int(np.argmax(diag))
    if k == 0:
        w = 0.5 * np.sqrt(1.0 + tr)
        q = [(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w), w]
    elif k == 1:
        x = 0.5 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [x, (R[0, 1] + R[1, 0]) / (4 * x), (R[0, 2] + R[2, 0]) / (4 * x), (R[2, 1] - R[1, 2]) / (4 * x)]
    elif k == 2:
        y = 0.5 * np.sqrt(1.0 - R[0, 0] + R[1, 1] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / (4 * y), y, (R[1, 2] + R[2, 1]) / (4 * y), (R[0, 2] - R[2, 0]) / (4 * y)]
    else:
        z = 0.5 * np.sqrt(1.0 - R[0, 0] - R[1, 1] + R[2, 2])
        q = [(R[0, 2] + R[2, 0]) / (4 * z), (R[1, 2] + R[2, 1]) / (4 * z), z, (R[1, 0] - R[0, 1]) / (4 * z)]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def R_from_quat_xyzw(q: Sequence[float]) -> np.ndarray:
    x, y, z, w = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def transform_stamped(T_parent_child: np.ndarray, parent: str, child: str, stamp_ns: int) -> Any:
    T = np.asarray(T_parent_child, dtype=float)
    q = quat_xyzw(T[:3, :3])
    tr = _t("geometry_msgs/msg/Transform")(
        translation=_t("geometry_msgs/msg/Vector3")(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        rotation=_t("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
    return _t("geometry_msgs/msg/TransformStamped")(header=header(stamp_ns, parent), child_frame_id=child,
                                                    transform=tr)


def T_of_transform(ts: Any) -> np.ndarray:
    """The 4x4 of a TransformStamped (the inverse of `transform_stamped`)."""
    t, r = ts.transform.translation, ts.transform.rotation
    T = np.eye(4)
    T[:3, :3] = R_from_quat_xyzw((r.x, r.y, r.z, r.w))
    T[:3, 3] = (t.x, t.y, t.z)
    return T


def tf_message(transforms: Sequence[Any]) -> bytes:
    return serialize(_t(TF_MESSAGE)(transforms=list(transforms)), TF_MESSAGE)


def joint_state(positions_rad: Sequence[float], stamp_ns: int) -> bytes:
    msg = _t(JOINT_STATE)(header=header(stamp_ns, ""), name=list(UR_JOINTS),
                          position=np.asarray(positions_rad, dtype=np.float64),
                          velocity=np.zeros(0, dtype=np.float64), effort=np.zeros(0, dtype=np.float64))
    return serialize(msg, JOINT_STATE)


def pose(T: np.ndarray) -> Any:
    T = np.asarray(T, dtype=float)
    q = quat_xyzw(T[:3, :3])
    return _t("geometry_msgs/msg/Pose")(
        position=_t("geometry_msgs/msg/Point")(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=_t("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def pose_array(poses_T: Sequence[np.ndarray], frame_id: str, stamp_ns: int) -> bytes:
    return serialize(_t(POSE_ARRAY)(header=header(stamp_ns, frame_id), poses=[pose(T) for T in poses_T]), POSE_ARRAY)


def compressed_image(jpeg: bytes, frame_id: str, stamp_ns: int) -> bytes:
    msg = _t(COMPRESSED_IMAGE)(header=header(stamp_ns, frame_id), format="jpeg",
                               data=np.frombuffer(jpeg, dtype=np.uint8))
    return serialize(msg, COMPRESSED_IMAGE)


def serialize(msg: Any, ros_type: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, ros_type))


def deserialize(data: bytes, ros_type: str) -> Any:
    return typestore().deserialize_cdr(data, ros_type)
