"""The RTDE output variables the mock streams, by name (types: `robot.mock_ur.rtde`): the
constant ones, and the ones each control cycle refreshes from the controller's state. Pure
logic. The general-purpose registers are written by `robot.mock_ur.registers`.
"""

from __future__ import annotations

from robot.mock_ur.arm import Arm
from robot.mock_ur.io_state import IOState
from robot.mock_ur.program import RuntimeState
from robot.mock_ur.safety import Safety

Values = dict[str, object]

_ZERO6 = ("target_qdd", "target_current", "target_moment", "actual_current", "joint_control_output",
          "actual_TCP_force", "ft_raw_wrench", "payload_inertia", "actual_current_as_torque",
          "actual_current_window")
_ZERO_DOUBLES = ("tool_analog_input0", "tool_analog_input1", "tool_output_current", "actual_tool_current",
                 "io_current")
_ZERO_INTS = ("analog_io_types", "euromap67_input_bits", "euromap67_output_bits", "tool_mode",
              "tool_analog_input_types", "output_bit_registers0_to_31", "output_bit_registers32_to_63",
              "input_bit_registers0_to_31", "input_bit_registers32_to_63", "speed_slider_mask",
              "tool_output_voltage")


def set_constants(v: Values) -> None:
    """The variables the mock does not model: plausible constants."""
    for n in _ZERO6:
        v[n] = (0.0,) * 6
    v["joint_temperatures"] = (30.0,) * 6
    v["actual_joint_voltage"] = (48.0,) * 6
    v["actual_tool_accelerometer"] = (0.0, 0.0, 9.81)
    v["elbow_position"] = (0.0, 0.0, 0.0)
    v["elbow_velocity"] = (0.0, 0.0, 0.0)
    v["actual_execution_time"] = 0.0
    v["actual_momentum"] = 0.0
    v["actual_main_voltage"] = 48.0
    v["actual_robot_voltage"] = 48.0
    v["actual_robot_current"] = 0.5
    for n in _ZERO_DOUBLES:
        v[n] = 0.0
    v["tool_temperature"] = 30.0
    for n in _ZERO_INTS:
        v[n] = 0
    for i in range(64, 128):
        v[f"output_bit_register_{i}"] = False
        v[f"input_bit_register_{i}"] = False


def refresh(v: Values, timestamp_s: float, arm: Arm, io: IOState, safety: Safety,
            runtime_state: RuntimeState, slow_factor: float) -> None:
    """The variables that follow the state (target = actual: the mock tracks perfectly)."""
    q = tuple(arm.q.tolist())
    qd = tuple(arm.qd.tolist())
    v["timestamp"] = timestamp_s
    v["target_q"] = v["actual_q"] = q
    v["target_qd"] = v["actual_qd"] = qd
    v["actual_TCP_pose"] = v["target_TCP_pose"] = tuple(arm.tcp_pose)
    v["actual_TCP_speed"] = v["target_TCP_speed"] = arm.tcp_speed
    v["actual_digital_input_bits"] = io.di_bits
    v["actual_digital_output_bits"] = io.do_bits
    v["robot_mode"] = int(safety.robot_mode)
    v["safety_mode"] = int(safety.safety_mode)
    v["safety_status"] = int(safety.safety_mode)
    v["safety_status_bits"] = int(safety.status_bits)
    v["joint_mode"] = (safety.joint_mode,) * 6
    v["runtime_state"] = int(runtime_state)
    playing = runtime_state == RuntimeState.PLAYING
    v["robot_status_bits"] = (1 if safety.powered else 0) | (2 if playing else 0)
    v["speed_scaling"] = 1.0 / slow_factor
    v["target_speed_fraction"] = io.speed_fraction
    v["standard_analog_input0"], v["standard_analog_input1"] = io.analog_in
    v["standard_analog_output0"], v["standard_analog_output1"] = io.analog_out
    v["payload"] = arm.payload_kg
    v["payload_cog"] = arm.payload_cog_m
