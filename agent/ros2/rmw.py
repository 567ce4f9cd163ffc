"""The rmw_zenoh wire format as pure functions: data keys, liveliness tokens, GIDs, attachments.

Written from the public `ros2/rmw_zenoh` project (rmw_zenoh_cpp, the RMW of ROS 2 Jazzy with
`RMW_IMPLEMENTATION=rmw_zenoh_cpp`): its docs/design.md and its `liveliness_utils`,
`attachment_helpers`, `qos` and publisher code. In our words:

- data key: `<domain_id>/<topic without the leading and trailing slash>/<type in DDS form>/<type hash>`,
  e.g. `0/tf_static/tf2_msgs::msg::dds_::TFMessage_/RIHS01_<64 hex>`; payload CDR (with its 4-byte
  encapsulation header).
- liveliness token of an entity (its graph presence):
  `@ros2_lv/<domain_id>/<session zid>/<node id>/<entity id>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node name>`
  and, for a topic entity, `/<topic>/<type>/<type hash>/<qos>`; every name with `/` replaced by `%`
  (the empty namespace `/` becomes `%`). A node's entity id is its node id.
- qos: `reliability:durability:history,depth:deadline_s,deadline_ns:lifespan_s,lifespan_ns:liveliness,lease_s,lease_ns`,
  each field empty where it equals rmw_zenoh's default (reliable, volatile, keep last 42, infinite
  durations, automatic liveliness); numbers are the rmw enum values (e.g. transient local = 1).
- GID of an entity: the 128-bit XXH3 of its token string, low 64 bits then high 64 bits, each
  little-endian (16 bytes).
- per-sample attachment (zenoh-ext serialization): sequence number (int64 LE, from 1),
  source timestamp in ns (int64 LE), then the GID as a sequence: its length (LEB128 varint, 16)
  and the 16 bytes.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT = "NN", "MP", "MS", "SS", "SC"
GID_BYTES = 16

# rmw enum values (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
LIVELINESS_AUTOMATIC = 1
DURATION_INFINITE = (9223372036, 854775807)  # RMW_DURATION_INFINITE as {sec, nsec}

_ROS_NAME = re.compile(r"^/?[A-Za-z_~{}][A-Za-z0-9_~{}]*(/[A-Za-z_][A-Za-z0-9_]*)*$")


@dataclass(frozen=True)
class Qos:
    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = DURATION_INFINITE
    lifespan: tuple[int, int] = DURATION_INFINITE
    liveliness: int = LIVELINESS_AUTOMATIC
    lease: tuple[int, int] = DURATION_INFINITE


DEFAULT_QOS = Qos()  # rmw_zenoh's own defaults: the token leaves these fields empty
TF_STATIC_QOS = Qos(durability=TRANSIENT_LOCAL, depth=1)  # tf2_ros StaticBroadcasterQoS
TF_QOS = Qos(depth=100)  # tf2_ros DynamicBroadcasterQoS
SENSOR_QOS = Qos(depth=10)  # rclcpp's default depth for the other topics


def ros_name_chunk(name: str) -> str:
    """A name usable inside a ROS topic name: letters, digits, `_` (so `cell-1` -> `cell_1`)."""
    out = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return f"_{out}" if out[:1].isdigit() else out


def check_topic(topic: str) -> str:
    if not topic.startswith("/") or not _ROS_NAME.fullmatch(topic):
        raise ValueError(f"invalid ROS topic name {topic!r}")
    return topic


def mangle(name: str) -> str:
    return name.replace("/", "%")


def demangle(name: str) -> str:
    return name.replace("%", "/")


def dds_type_name(ros_type: str) -> str:
    """`tf2_msgs/msg/TFMessage` -> `tf2_msgs::msg::dds_::TFMessage_` (the type name in the keys)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def data_key(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    return f"{int(domain_id)}/{check_topic(topic).strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def _field(value: object, default: object) -> str:
    return "" if value == default else str(value)


def qos_string(q: Qos) -> str:
    d = DEFAULT_QOS
    return ":".join([
        _field(q.reliability, d.reliability),
        _field(q.durability, d.durability),
        f"{_field(q.history, d.history)},{_field(q.depth, d.depth)}",
        f"{_field(q.deadline[0], d.deadline[0])},{_field(q.deadline[1], d.deadline[1])}",
        f"{_field(q.lifespan[0], d.lifespan[0])},{_field(q.lifespan[1], d.lifespan[1])}",
        f"{_field(q.liveliness, d.liveliness)},{_field(q.lease[0], d.lease[0])},{_field(q.lease[1], d.lease[1])}",
    ])


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node_name: str, enclave: str = "/") -> str:
    return "/".join([ADMIN_SPACE, str(int(domain_id)), zid, str(node_id), str(node_id), NODE, mangle(enclave),
                     mangle(namespace), mangle(node_name)])


def topic_token(entity: str, domain_id: int, zid: str, node_id: int, entity_id: int, namespace: str,
                node_name: str, topic: str, ros_type: str, type_hash: str, qos: Qos, enclave: str = "/") -> str:
    """The token of a publisher (`MP`) or subscription (`MS`) of `node_name` on `topic`."""
    if entity not in (PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT):
        raise ValueError(f"not a topic entity: {entity!r}")
    return "/".join([ADMIN_SPACE, str(int(domain_id)), zid, str(node_id), str(entity_id), entity, mangle(enclave),
                     mangle(namespace), mangle(node_name), mangle(check_topic(topic)), mangle(dds_type_name(ros_type)),
                     mangle(type_hash), qos_string(qos)])


def gid(token: str) -> bytes:
    """The entity's GID: XXH3-128 of its token, low then high 64 bits, little-endian."""
    import xxhash

    h = xxhash.xxh3_128_intdigest(token.encode())
    return struct.pack("<QQ", h & 0xFFFF_FFFF_FFFF_FFFF, h >> 64)


def attachment(sequence_number: int, source_timestamp_ns: int, source_gid: bytes) -> bytes:
    if len(source_gid) != GID_BYTES:
        raise ValueError(f"a GID is {GID_BYTES} bytes, got {len(source_gid)}")
    return struct.pack("<qq", sequence_number, source_timestamp_ns) + bytes([GID_BYTES]) + source_gid


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) of an attachment."""
    if len(data) != 17 + GID_BYTES or data[16] != GID_BYTES:
        raise ValueError(f"not an rmw_zenoh attachment ({len(data)} bytes)")
    seq, ts = struct.unpack_from("<qq", data)
    return seq, ts, bytes(data[17:])
