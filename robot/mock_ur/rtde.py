"""RTDE wire protocol (port 30004) for the mock controller: framing, variable types, recipes.

Pure logic: no sockets. Framing is `uint16 size (incl. the 3-byte header) | uint8 type | payload`,
big-endian throughout (docs/notes/rtde-protocol.md, RTDE framing).
"""

from __future__ import annotations

import re
import struct
from collections.abc import Callable
from dataclasses import dataclass

HEADER = struct.Struct(">HB")

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
CONTROL_PACKAGE_START = ord("S")
CONTROL_PACKAGE_PAUSE = ord("P")
KNOWN_TYPES = {REQUEST_PROTOCOL_VERSION, GET_URCONTROL_VERSION, TEXT_MESSAGE, DATA_PACKAGE,
               CONTROL_PACKAGE_SETUP_OUTPUTS, CONTROL_PACKAGE_SETUP_INPUTS, CONTROL_PACKAGE_START,
               CONTROL_PACKAGE_PAUSE}

# RTDE type name -> (struct format, number of scalars)
TYPES: dict[str, tuple[str, int]] = {
    "DOUBLE": ("d", 1), "VECTOR6D": ("6d", 6), "VECTOR3D": ("3d", 3), "VECTOR6INT32": ("6i", 6),
    "VECTOR6UINT32": ("6I", 6), "UINT64": ("Q", 1), "UINT32": ("I", 1), "INT32": ("i", 1),
    "UINT8": ("B", 1), "BOOL": ("?", 1),
}

_OUTPUT_TYPES: dict[str, str] = {}
for _n in ["timestamp", "actual_execution_time", "speed_scaling", "target_speed_fraction", "actual_momentum", "actual_main_voltage", "actual_robot_voltage", "actual_robot_current", "standard_analog_input0", "standard_analog_input1", "standard_analog_output0", "standard_analog_output1", "payload", "tool_analog_input0", "tool_analog_input1", "tool_output_current", "tool_temperature", "actual_tool_current"]:
    _OUTPUT_TYPES[_n] = "DOUBLE"
for _n in ["target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q", "actual_qd", "actual_current", "joint_control_output", "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose", "target_TCP_speed", "joint_temperatures", "actual_joint_voltage", "ft_raw_wrench", "payload_inertia", "actual_current_as_torque", "actual_current_window"]:
    _OUTPUT_TYPES[_n] = "VECTOR6D"
for _n in ["actual_tool_accelerometer", "payload_cog", "elbow_position", "elbow_velocity"]:
    _OUTPUT_TYPES[_n] = "VECTOR3D"
_OUTPUT_TYPES.update({
    "joint_mode": "VECTOR6INT32", "actual_digital_input_bits": "UINT64",
    "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32", "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32", "robot_mode": "INT32", "safety_mode": "INT32",
    "safety_status": "INT32", "analog_io_types": "UINT32", "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32", "euromap67_output_bits": "UINT32", "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32", "tool_output_voltage": "INT32",
    "output_bit_registers0_to_31": "UINT32", "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "speed_slider_mask": "UINT32",
})

_INPUT_TYPES: dict[str, str] = {
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "external_force_torque": "VECTOR6D",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
}

_REG = re.compile(r"^(input|output)_(int|double|bit)_register_(\d+)$")


def output_type(name: str) -> str | None:
    """The RTDE type of an output variable, None if the controller does not know it."""
    # outputs may also read back the input registers
    return _OUTPUT_TYPES.get(name) or _register_type(name, inputs_only=False)


def input_type(name: str) -> str | None:
    return _INPUT_TYPES.get(name) or _register_type(name, inputs_only=True)


def _register_type(name: str, *, inputs_only: bool) -> str | None:
    """Type of an `{input,output}_{bit,int,double}_register_N` name, or None if there is none."""
    m = _REG.match(name)
    if m is None or (inputs_only and m.group(1) != "input"):
        return None
    n = int(m.group(3))
    kind = m.group(2)
    if kind == "bit":
        return "BOOL" if 64 <= n <= 127 else None
    if n > 47:
        return None
    return "INT32" if kind == "int" else "DOUBLE"


class ProtocolError(Exception):
    """Malformed RTDE input: the connection that sent it is closed."""


def frame(msg_type: int, payload: bytes = b"") -> bytes:
    return HEADER.pack(len(payload) + 3, msg_type) + payload


def split_names(payload: bytes) -> list[str]:
    """Comma-separated ASCII names (the client always appends a trailing comma)."""
    try:
        text = payload.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError("variable names are not ASCII") from None
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ProtocolError("empty variable list")
    for n in names:
        if not re.fullmatch(r"[A-Za-z0-9_]+", n):
            raise ProtocolError(f"bad variable name {n[:40]!r}")
    return names


class FrameReader:
    """Incremental splitter of a byte stream into (type, payload) messages."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buf += data
        out = []
        while len(self._buf) >= 3:
            size, mtype = HEADER.unpack_from(self._buf)
            if size < 3:
                raise ProtocolError(f"message size {size} is below the 3-byte header")
            if mtype not in KNOWN_TYPES:
                raise ProtocolError(f"unknown message type 0x{mtype:02x}")
            if len(self._buf) < size:
                break
            out.append((mtype, bytes(self._buf[3:size])))
            del self._buf[:size]
        return out


@dataclass
class OutputRecipe:
    """A compiled output recipe: names in the order asked, one precompiled Struct for the package."""

    names: tuple[str, ...]
    frequency_hz: float
    struct: struct.Struct
    vector: tuple[bool, ...]

    @classmethod
    def compile(cls, names: list[str], frequency_hz: float) -> OutputRecipe:
        fmt = ">BB"  # message type 'U' + recipe id, after the uint16 size
        vec = []
        for n in names:
            t = output_type(n)
            if t is None:
                raise KeyError(n)
            f, count = TYPES[t]
            fmt += f
            vec.append(count > 1)
        s = struct.Struct(">H" + fmt[1:])
        return cls(tuple(names), frequency_hz, s, tuple(vec))

    def pack(self, values: dict[str, object], recipe_id: int = 1) -> bytes:
        flat: list[object] = [self.struct.size, DATA_PACKAGE, recipe_id]
        for n, v in zip(self.names, self.vector, strict=True):
            if v:
                flat.extend(values[n])  # type: ignore[arg-type]
            else:
                flat.append(values[n])
        return self.struct.pack(*flat)


@dataclass
class InputRecipe:
    names: tuple[str, ...]
    types: tuple[str, ...]

    def parse(self, body: bytes, on_extra: Callable[[str], None] | None = None) -> dict[str, object]:
        """Decode a `U` body (after the recipe id) leniently.

        Fields are decoded in order while bytes remain (a short package sets only its first
        fields). Extra trailing doubles after a double register continue into the following
        double registers: ur_rtde 1.6.5's getForwardKinematics(q, tcp) sends 12 doubles in a
        6-double recipe (protocol doc section 13.5).
        """
        out: dict[str, object] = {}
        off = 0
        for n, t in zip(self.names, self.types, strict=True):
            f, count = TYPES[t]
            size = struct.calcsize(">" + f)
            if off + size > len(body):
                break
            vals = struct.unpack_from(">" + f, body, off)
            off += size
            out[n] = vals if count > 1 else vals[0]
        if off < len(body) and self.names:
            m = _REG.match(self.names[-1])
            if m is not None and m.group(2) == "double" and (len(body) - off) % 8 == 0:
                k = int(m.group(3))
                while off + 8 <= len(body) and k < 47:
                    k += 1
                    out[f"input_double_register_{k}"] = struct.unpack_from(">d", body, off)[0]
                    off += 8
            if off < len(body) and on_extra is not None:
                on_extra(f"{len(body) - off} extra bytes")
        return out


def version_tuple(version: str) -> tuple[int, int, int, int]:
    parts = [int(p) for p in version.split(".")]
    while len(parts) < 4:
        parts.append(0)
    return (parts[0], parts[1], parts[2], parts[3])
