"""Robot mode, safety mode and safety status bits of the mock controller, their protective-stop,
emergency-stop and power transitions, and the control script's watchdog.

Pure state: the controller stops the motion and the program around these transitions
(docs/notes/rtde-protocol.md, status values). Enumeration values as UR documents them
(section 12.1); the client passes them through unchanged.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

from robot.mock_ur.events import Emit


class RobotMode(IntEnum):
    """RTDE `robot_mode`."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7


class SafetyMode(IntEnum):
    """RTDE `safety_mode` (and `safety_status`)."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9


class SafetyStatus(IntFlag):
    """The RTDE `safety_status_bits` the mock raises. The client checks only bit 2 (protective
    stop) and bit 7 (any emergency stop)."""

    NORMAL_MODE = 1 << 0
    PROTECTIVE_STOPPED = 1 << 2
    ROBOT_EMERGENCY_STOPPED = 1 << 6
    EMERGENCY_STOPPED = 1 << 7


_POWERED = (RobotMode.POWER_ON, RobotMode.IDLE, RobotMode.BACKDRIVE, RobotMode.RUNNING)
_EMERGENCY = (SafetyMode.ROBOT_EMERGENCY_STOP, SafetyMode.SYSTEM_EMERGENCY_STOP)
# RTDE joint_mode per joint: running, power off, idle
_JOINT_RUNNING, _JOINT_POWER_OFF, _JOINT_IDLE = 253, 239, 255


class Safety:
    """The arm's robot mode and safety state. `emit` records the transitions that carry no arm
    state (unlock, e-stop release, robot mode); the controller records the stops themselves."""

    def __init__(self, emit: Emit, pstop_unlock_delay_s: float) -> None:
        self._emit = emit
        self.pstop_unlock_delay_s = pstop_unlock_delay_s
        self.reset()

    def reset(self) -> None:
        """Powered, brakes released, safety normal."""
        self.robot_mode = RobotMode.RUNNING
        self.safety_mode = SafetyMode.NORMAL
        self.status_bits = SafetyStatus.NORMAL_MODE
        self.pstop_t_s = 0.0

    # ------------------------------------------------------------------ views

    @property
    def protective_stopped(self) -> bool:
        return self.safety_mode == SafetyMode.PROTECTIVE_STOP

    @property
    def emergency_stopped(self) -> bool:
        return self.safety_mode in _EMERGENCY

    @property
    def powered(self) -> bool:
        return self.robot_mode in _POWERED

    @property
    def joint_mode(self) -> int:
        if self.robot_mode == RobotMode.RUNNING:
            return _JOINT_RUNNING
        return _JOINT_POWER_OFF if self.robot_mode == RobotMode.POWER_OFF else _JOINT_IDLE

    def play_refusal(self) -> str | None:
        """Why a program may not start now, or None when it may."""
        if self.robot_mode != RobotMode.RUNNING or self.safety_mode != SafetyMode.NORMAL:
            return f"robot mode {self.robot_mode.name}, safety {self.safety_mode.name}"
        return None

    # ------------------------------------------------------------------ stops

    def enter_protective_stop(self, now_s: float) -> None:
        self.safety_mode = SafetyMode.PROTECTIVE_STOP
        self.status_bits = SafetyStatus.PROTECTIVE_STOPPED
        self.pstop_t_s = now_s

    def unlock_protective_stop(self, now_s: float) -> str:
        """Dashboard `unlock protective stop`: the reply line (refused in an e-stop and within
        `pstop_unlock_delay_s` of the stop)."""
        if self.emergency_stopped:
            return "Cannot unlock protective stop: robot is in emergency stop"
        if self.protective_stopped:
            if self.pstop_unlock_delay_s - (now_s - self.pstop_t_s) > 0:
                return (f"Cannot unlock protective stop until {self.pstop_unlock_delay_s:g}s after occurrence. "
                        "Always inspect cause of protective stop before unlocking")
            self._normal()
            self._emit("unlock_protective_stop")
        return "Protective stop releasing"

    def enter_emergency_stop(self) -> None:
        """Robot e-stop: bits 6 and 7 (the client checks 7), and the arm powers off."""
        self.safety_mode = SafetyMode.ROBOT_EMERGENCY_STOP
        self.status_bits = SafetyStatus.ROBOT_EMERGENCY_STOPPED | SafetyStatus.EMERGENCY_STOPPED
        self.robot_mode = RobotMode.POWER_OFF

    def release_estop(self) -> None:
        """The e-stop button released: safety normal, the arm stays powered off."""
        if self.emergency_stopped:
            self._normal()
            self._emit("estop_release")

    def _normal(self) -> None:
        self.safety_mode = SafetyMode.NORMAL
        self.status_bits = SafetyStatus.NORMAL_MODE

    # ------------------------------------------------------------------ power (dashboard)

    def power_on(self) -> None:
        if self.robot_mode == RobotMode.POWER_OFF and self.safety_mode == SafetyMode.NORMAL:
            self.robot_mode = RobotMode.IDLE
            self._emit("robot_mode", mode=RobotMode.IDLE.name)

    def power_off(self, **why: str) -> None:
        self.robot_mode = RobotMode.POWER_OFF
        self._emit("robot_mode", mode=RobotMode.POWER_OFF.name, **why)

    def brake_release(self) -> None:
        if self.robot_mode in (RobotMode.IDLE, RobotMode.POWER_ON):
            self.robot_mode = RobotMode.RUNNING
            self._emit("robot_mode", mode=RobotMode.RUNNING.name)


class Watchdog:
    """The control script's watchdog (`setWatchdog(min_frequency_hz)`, command 35): expires when
    the control connection has not written the command register for one period."""

    def __init__(self, now_s: float) -> None:
        self.reset(now_s)

    def reset(self, now_s: float) -> None:
        self.period_s: float | None = None
        self.last_kick_s = now_s

    def set_min_frequency(self, min_frequency_hz: float, now_s: float) -> None:
        """Arm it (a rate <= 0 disarms it); counts from now."""
        self.period_s = 1.0 / min_frequency_hz if min_frequency_hz > 0 else None
        self.last_kick_s = now_s

    def kick(self, now_s: float) -> None:
        self.last_kick_s = now_s

    def disarm(self) -> None:
        self.period_s = None

    def missed_s(self, now_s: float) -> float | None:
        """Seconds since the last kick when that is over the period, else None."""
        if self.period_s is not None and now_s - self.last_kick_s > self.period_s:
            return now_s - self.last_kick_s
        return None
