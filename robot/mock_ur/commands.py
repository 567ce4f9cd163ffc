"""The `rtde_control` script's command ids (input_int_register_0) and what the mock knows about
each: how many double arguments it reads, the API name used in script errors, whether the script
runs it as a realtime command. Pure tables (docs/notes/rtde-protocol.md, the control script and its register protocol).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum

from robot.mock_ur.program import PathLeg


class Command(IntEnum):
    """Command ids, named as ur_rtde's `RobotCommand::Type` (section 9.5 lists the API calls).
    Ids the client sends only to the IO connection (13, 14, 22, 23, 48-50) have no effect here:
    the script reports them as unknown."""

    NO_CMD = 0  # clear; also kickWatchdog
    MOVEJ = 1
    MOVEJ_IK = 2
    MOVEL = 3
    MOVEL_FK = 4
    FORCE_MODE = 6
    FORCE_MODE_STOP = 7
    ZERO_FT_SENSOR = 8
    SPEEDJ = 9
    SPEEDL = 10
    SERVOJ = 11
    SERVOC = 12
    SPEED_STOP = 15
    SERVO_STOP = 16
    SET_PAYLOAD = 17
    TEACH_MODE = 18
    END_TEACH_MODE = 19
    FORCE_MODE_SET_DAMPING = 20
    FORCE_MODE_SET_GAIN_SCALING = 21
    SERVOL = 24
    TOOL_CONTACT = 25
    GET_STEPTIME = 26
    GET_ACTUAL_JOINT_POSITIONS_HISTORY = 27
    GET_TARGET_WAYPOINT = 28
    SET_TCP = 29
    GET_INVERSE_KINEMATICS_ARGS = 30
    PROTECTIVE_STOP = 31
    STOPL = 33
    STOPJ = 34
    SET_WATCHDOG = 35
    IS_POSE_WITHIN_SAFETY_LIMITS = 36
    IS_JOINTS_WITHIN_SAFETY_LIMITS = 37
    GET_JOINT_TORQUES = 38
    POSE_TRANS = 39
    GET_TCP_OFFSET = 40
    JOG_START = 41
    JOG_STOP = 42
    GET_FORWARD_KINEMATICS_DEFAULT = 43
    GET_FORWARD_KINEMATICS_ARGS = 44
    MOVE_PATH = 45
    GET_INVERSE_KINEMATICS_DEFAULT = 46
    IS_STEADY = 47
    MOVE_UNTIL_CONTACT = 51
    FREEDRIVE_MODE = 52
    END_FREEDRIVE_MODE = 53
    GET_FREEDRIVE_STATUS = 54
    SET_EXTERNAL_FORCE_TORQUE = 55
    FT_RTDE_INPUT_ENABLE = 56
    ENABLE_EXTERNAL_FT_SENSOR = 57
    GET_ACTUAL_TOOL_FLANGE_POSE = 58
    SET_GRAVITY = 59
    GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT = 60
    GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS = 61
    START_CONTACT_DETECTION = 62
    STOP_CONTACT_DETECTION = 63
    READ_CONTACT_DETECTION = 64
    SET_TARGET_PAYLOAD = 65
    DIRECT_TORQUE = 66
    GET_MASS_MATRIX = 67
    GET_CORIOLIS_AND_CENTRIFUGAL_TORQUES = 68
    GET_TARGET_JOINT_ACCELERATIONS = 69
    GET_JACOBIAN = 70
    GET_JACOBIAN_TIME_DERIVATIVE = 71
    STOP_SCRIPT = 255


C = Command

# Run every control cycle while the register holds them; the client sends no clear (section 9.4).
REALTIME: frozenset[Command] = frozenset({
    C.FORCE_MODE, C.SPEEDJ, C.SPEEDL, C.SERVOJ, C.SERVOL, C.TOOL_CONTACT, C.GET_STEPTIME,
    C.GET_ACTUAL_JOINT_POSITIONS_HISTORY, C.GET_JOINT_TORQUES, C.GET_ACTUAL_TOOL_FLANGE_POSE,
    C.DIRECT_TORQUE, C.GET_MASS_MATRIX, C.GET_CORIOLIS_AND_CENTRIFUGAL_TORQUES,
    C.GET_TARGET_JOINT_ACCELERATIONS, C.GET_JACOBIAN, C.GET_JACOBIAN_TIME_DERIVATIVE})

# Regular commands the mock acknowledges without modelling them (a `command_not_modelled` event).
NOT_MODELLED: frozenset[Command] = frozenset({
    C.FORCE_MODE_STOP, C.ZERO_FT_SENSOR, C.SERVOC, C.TEACH_MODE, C.END_TEACH_MODE,
    C.FORCE_MODE_SET_DAMPING, C.FORCE_MODE_SET_GAIN_SCALING, C.JOG_STOP, C.MOVE_UNTIL_CONTACT,
    C.FREEDRIVE_MODE, C.END_FREEDRIVE_MODE, C.FT_RTDE_INPUT_ENABLE, C.ENABLE_EXTERNAL_FT_SENSOR,
    C.SET_GRAVITY, C.START_CONTACT_DETECTION, C.STOP_CONTACT_DETECTION, C.READ_CONTACT_DETECTION})

# How many input_double_register arguments (from 0) each command reads. A real controller raises
# a runtime error on a non-finite argument: the program halts with a script error before anything
# moves (`non_finite_arg`). Commands 66-71 are not modelled.
DOUBLE_ARGS: dict[Command, int] = {
    C.MOVEJ: 8, C.MOVEJ_IK: 8, C.MOVEL: 8, C.MOVEL_FK: 8, C.FORCE_MODE: 18, C.SPEEDJ: 8,
    C.SPEEDL: 8, C.SERVOJ: 11, C.SERVOC: 9, C.SPEED_STOP: 1, C.SERVO_STOP: 1, C.SET_PAYLOAD: 4,
    C.FORCE_MODE_SET_DAMPING: 1, C.FORCE_MODE_SET_GAIN_SCALING: 1, C.SERVOL: 11, C.TOOL_CONTACT: 6,
    C.SET_TCP: 6, C.GET_INVERSE_KINEMATICS_ARGS: 14, C.STOPL: 1, C.STOPJ: 1, C.SET_WATCHDOG: 1,
    C.IS_POSE_WITHIN_SAFETY_LIMITS: 6, C.IS_JOINTS_WITHIN_SAFETY_LIMITS: 6, C.POSE_TRANS: 12,
    C.JOG_START: 14, C.GET_FORWARD_KINEMATICS_ARGS: 12, C.GET_INVERSE_KINEMATICS_DEFAULT: 6,
    C.MOVE_UNTIL_CONTACT: 13, C.FREEDRIVE_MODE: 6, C.SET_EXTERNAL_FORCE_TORQUE: 6,
    C.FT_RTDE_INPUT_ENABLE: 7, C.ENABLE_EXTERNAL_FT_SENSOR: 7, C.SET_GRAVITY: 3,
    C.GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT: 6, C.GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS: 14,
    C.START_CONTACT_DETECTION: 6, C.SET_TARGET_PAYLOAD: 10}

# The client API call a script error names (others read "command <id>").
API_NAMES: dict[Command, str] = {
    C.MOVEJ: "moveJ", C.MOVEJ_IK: "moveJ_IK", C.MOVEL: "moveL", C.MOVEL_FK: "moveL_FK",
    C.FORCE_MODE: "forceMode", C.SPEEDJ: "speedJ", C.SPEEDL: "speedL", C.SERVOJ: "servoJ",
    C.SERVOC: "servoC", C.SPEED_STOP: "speedStop", C.SERVO_STOP: "servoStop",
    C.SET_PAYLOAD: "setPayload", C.SERVOL: "servoL", C.SET_TCP: "setTcp",
    C.GET_INVERSE_KINEMATICS_ARGS: "getInverseKinematics", C.STOPL: "stopL", C.STOPJ: "stopJ",
    C.SET_WATCHDOG: "setWatchdog", C.IS_POSE_WITHIN_SAFETY_LIMITS: "isPoseWithinSafetyLimits",
    C.IS_JOINTS_WITHIN_SAFETY_LIMITS: "isJointsWithinSafetyLimits", C.JOG_START: "jogStart",
    C.GET_FORWARD_KINEMATICS_ARGS: "getForwardKinematics", C.MOVE_PATH: "movePath",
    C.GET_INVERSE_KINEMATICS_DEFAULT: "getInverseKinematics",
    C.MOVE_UNTIL_CONTACT: "moveUntilContact",
    C.GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT: "getInverseKinematicsHasSolution",
    C.GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS: "getInverseKinematicsHasSolution",
    C.SET_TARGET_PAYLOAD: "setTargetPayload"}

def as_command(cmd: int) -> Command | None:
    """The command with this id, None for an id the script does not know."""
    try:
        return Command(cmd)
    except ValueError:
        return None


def non_finite_arg(cmd: int, args: Sequence[float], reg_off: int, path: Sequence[PathLeg]) -> str | None:
    """The script-error reason when one of command `cmd`'s double arguments (`args`, read from
    input_double_register_<reg_off> on) or, for a path move, a waypoint's target, speed or
    acceleration is NaN or inf; else None."""
    known = as_command(cmd)
    name = API_NAMES.get(known, f"command {cmd}") if known is not None else f"command {cmd}"
    n = DOUBLE_ARGS.get(known, 0) if known is not None else 0
    for i, x in enumerate(args[:n]):
        if not math.isfinite(x):
            return f"{name}: argument {i} (input_double_register_{reg_off + i}) = {x} is not finite"
    if known == C.MOVE_PATH:
        for k, (kind, target, v, a) in enumerate(path):
            vals = [*(float(x) for x in target), v, a]
            if not all(math.isfinite(x) for x in vals):
                return f"{name}: waypoint {k} (move{kind.lower()}) {vals} is not finite"
    return None
