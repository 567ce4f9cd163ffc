"""A minimal raw RTDE client (the real handshake, no ur_rtde): for the benchmark and the fuzz and
protocol tests, where arrival times or hand-made packages matter."""

from __future__ import annotations

import contextlib
import socket
import struct
import time

from robot.mock_ur import rtde as R

# RTDEReceiveInterface's default list at 5.11 (protocol doc section 6.2): 58 names
RECEIVE_VARIABLES = (
    "timestamp target_q target_qd target_qdd target_current target_moment actual_q actual_qd "
    "actual_current joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force "
    "target_TCP_pose target_TCP_speed actual_digital_input_bits joint_temperatures "
    "actual_execution_time robot_mode joint_mode safety_mode actual_tool_accelerometer speed_scaling "
    "target_speed_fraction actual_momentum actual_main_voltage actual_robot_voltage "
    "actual_robot_current actual_joint_voltage actual_digital_output_bits runtime_state "
    "standard_analog_input0 standard_analog_input1 standard_analog_output0 standard_analog_output1 "
    "robot_status_bits safety_status_bits ft_raw_wrench payload payload_cog payload_inertia "
    "output_int_register_2 "
    + " ".join(f"output_int_register_{i}" for i in range(12, 20)) + " "
    + " ".join(f"output_double_register_{i}" for i in range(12, 20))
).split()


class RawRtdeClient:
    def __init__(self, host: str, port: int = 30004, timeout_s: float = 5.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.reader = R.FrameReader()
        self.queue: list[tuple[int, bytes]] = []
        self.recipe: R.OutputRecipe | None = None

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()

    def send(self, mtype: int, payload: bytes = b"") -> None:
        self.sock.sendall(R.frame(mtype, payload))

    def recv_msg(self) -> tuple[int, bytes]:
        while not self.queue:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("mock closed the connection")
            self.queue.extend(self.reader.feed(data))
        return self.queue.pop(0)

    def request(self, mtype: int, payload: bytes = b"") -> bytes:
        """Send and wait for the reply of the same type (data packages in between are skipped)."""
        self.send(mtype, payload)
        while True:
            t, p = self.recv_msg()
            if t == mtype:
                return p

    def handshake(self, names: list[str] | tuple[str, ...] = RECEIVE_VARIABLES, frequency_hz: float = 500.0,
                  start: bool = True) -> str:
        self.request(R.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2))
        self.request(R.GET_URCONTROL_VERSION)
        reply = self.request(R.CONTROL_PACKAGE_SETUP_OUTPUTS,
                             struct.pack(">d", frequency_hz) + (",".join(names) + ",").encode())
        types = reply[1:].decode()
        if "NOT_FOUND" not in types:
            self.recipe = R.OutputRecipe.compile(list(names), frequency_hz)
        if start:
            self.request(R.CONTROL_PACKAGE_START)
        return types

    def setup_inputs(self, names: list[str]) -> tuple[int, str]:
        reply = self.request(R.CONTROL_PACKAGE_SETUP_INPUTS, (",".join(names) + ",").encode())
        return reply[0], reply[1:].decode()

    def next_package(self) -> tuple[float, bytes]:
        """(arrival time.monotonic(), payload) of the next data package."""
        while True:
            t, p = self.recv_msg()
            if t == R.DATA_PACKAGE:
                return time.monotonic(), p

    def decode(self, payload: bytes) -> dict[str, object]:
        if self.recipe is None:
            raise ValueError("no output recipe")
        vals = self.recipe.struct.unpack(R.HEADER.pack(len(payload) + 3, R.DATA_PACKAGE) + payload)[3:]
        out: dict[str, object] = {}
        i = 0
        for n, vec in zip(self.recipe.names, self.recipe.vector, strict=True):
            t = R.output_type(n) or "DOUBLE"
            count = R.TYPES[t][1]
            out[n] = vals[i:i + count] if vec else vals[i]
            i += count
        return out
