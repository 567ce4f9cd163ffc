"""The emulated `rtde_control` script: its main loop over the register protocol and one handler per
command id (docs/notes/rtde-protocol.md, the control script and its register protocol).

Each control cycle `cycle(now_s)` reads the command register: 0 clears, a realtime command runs
every cycle while it stays there, a regular command runs once and is answered 2 (done) now or
when its motion ends. The handlers act on the controller's arm and world; the tables
`_COMMANDS` and `_REALTIME` map each `Command` to its handler.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from robot import kinematics as K
from robot.mock_ur import motion as M
from robot.mock_ur.commands import NOT_MODELLED, REALTIME, Command, non_finite_arg
from robot.mock_ur.program import PathLeg
from robot.mock_ur.registers import DONE, READY, Registers
from robot.mock_ur.safety import Watchdog
from schemas import frames as F

if TYPE_CHECKING:
    from robot.mock_ur.controller import Controller

log = logging.getLogger(__name__)

C = Command
# speed, acceleration when the client sends none (> 0): moveJ (rad/s, rad/s^2), moveL (m/s, m/s^2)
JOINT_SPEED_ACCEL = (1.05, 1.4)
LINEAR_SPEED_ACCEL = (0.25, 1.2)

# A regular command's handler: True when it is done now, False when it completes later (its
# motion ends) or never (the program halted).
CommandHandler = Callable[["ControlScript", int, float], bool]
RealtimeHandler = Callable[["ControlScript", int, float], None]
_COMMANDS: dict[Command, CommandHandler] = {}
_REALTIME: dict[Command, RealtimeHandler] = {}


def _command(*cmds: Command) -> Callable[[CommandHandler], CommandHandler]:
    def register(fn: CommandHandler) -> CommandHandler:
        for c in cmds:
            _COMMANDS[c] = fn
        return fn
    return register


def _realtime(*cmds: Command) -> Callable[[RealtimeHandler], RealtimeHandler]:
    def register(fn: RealtimeHandler) -> RealtimeHandler:
        for c in cmds:
            _REALTIME[c] = fn
        return fn
    return register


class ControlScript:
    """The register protocol of one running control script (the controller restarts it with
    every new program)."""

    def __init__(self, ctl: Controller, regs: Registers) -> None:
        self.ctl = ctl
        self.regs = regs
        self.watchdog = Watchdog(time.monotonic())
        self.restart(0, [])

    def restart(self, reg_off: int, path: list[PathLeg]) -> None:
        """A new program at register offset `reg_off`, with the path injected into it."""
        self.regs.restart(reg_off)
        # The command the last program was stopped with (stopScript's 255) is still in the register
        # until the client's clear lands, and the clear and the new program come on two sockets. A
        # real controller takes far longer to start a program than the client takes to clear; the
        # mock starts one within a cycle, so it runs only a command written after the start. (It
        # ran the stale 255 once in about 300 movePath calls under load: the program stopped 4 ms
        # after it started and ur_rtde, which waits for PLAYING with no timeout, hung.)
        self.stale_writes = self.regs.command_writes
        self.executing = False  # a regular command ran; waiting for the clear
        self.sync_busy = False  # a blocking command's motion runs; done when it ends
        self.path = path
        self.watchdog.reset(time.monotonic())

    def stopped(self) -> None:
        """The program ended."""
        self.executing = False
        self.watchdog.disarm()

    # ------------------------------------------------------------------ the main loop

    def cycle(self, now_s: float) -> None:
        if self.sync_busy:
            return
        regs = self.regs
        cmd = regs.command
        if cmd != C.NO_CMD and regs.command_writes == self.stale_writes:
            return  # the previous program's
        if cmd == C.NO_CMD:
            if self.executing or regs.state != READY:
                self.executing = False
                regs.set_state(READY)
            return
        realtime = _REALTIME.get(cmd)  # type: ignore[call-overload]
        if self.executing and realtime is None:
            return
        bad = non_finite_arg(cmd, regs.in_dbl[regs.offset:], regs.offset, self.path)
        if bad is not None:
            self.ctl.halt_program(bad)
            return
        if realtime is not None:
            realtime(self, cmd, now_s)
            regs.set_state(READY)
            return
        self.executing = True
        handler = _COMMANDS.get(cmd, ControlScript._unknown)  # type: ignore[call-overload]
        if handler(self, cmd, now_s):
            regs.set_state(DONE)

    # ------------------------------------------------------------------ motion callbacks

    def motion_started(self, async_: bool) -> None:
        if async_:
            self.regs.start_operation()
            self.regs.write_progress(True, 0)

    def motion_finished(self, result: str) -> None:
        if self.sync_busy:
            self.sync_busy = False
            if result in ("arrived", "stopped"):
                self.regs.set_state(DONE)
        self.regs.write_progress(False, 0)

    def motion_aborted(self) -> None:
        self.sync_busy = False
        self.regs.write_progress(False, 0)

    # ------------------------------------------------------------------ helpers

    def _run(self, mot: M.Motion, now_s: float, async_: bool, target: list[float] | None) -> bool:
        """Start a motion; an async one is done at once, a blocking one when the motion ends."""
        self.ctl.start_motion(mot, now_s, async_, target)
        if async_:
            return True
        self.sync_busy = True
        return False

    def _async(self) -> bool:
        return self.regs.int_arg(1) == 1

    def _speed_accel(self, default: tuple[float, float]) -> tuple[float, float]:
        v, a = self.regs.dbl(6), self.regs.dbl(7)
        return (v, a) if v > 0 and a > 0 else default

    # ------------------------------------------------------------------ moves

    @_command(C.MOVEJ)
    def _movej(self, cmd: int, now_s: float) -> bool:
        q = self.regs.dbls(0, 6)
        v, a = self._speed_accel(JOINT_SPEED_ACCEL)
        arm = self.ctl.arm
        return self._run(M.JointMove(arm.q.copy(), np.asarray(q), v, a), now_s, self._async(),
                         list(map(float, q)))

    @_command(C.MOVEJ_IK)
    def _movej_ik(self, cmd: int, now_s: float) -> bool:
        pose = self.regs.dbls(0, 6)
        v, a = self._speed_accel(JOINT_SPEED_ACCEL)
        arm = self.ctl.arm
        qt = arm.ik(F.pose_to_T(pose), arm.q)
        if qt is None:
            self.ctl.halt_program(f"moveJ_IK: no inverse kinematics solution for {pose}")
            return False
        return self._run(M.JointMove(arm.q.copy(), qt, v, a), now_s, self._async(), list(map(float, pose)))

    @_command(C.MOVEL)
    def _movel(self, cmd: int, now_s: float) -> bool:
        pose = self.regs.dbls(0, 6)
        v, a = self._speed_accel(LINEAR_SPEED_ACCEL)
        arm = self.ctl.arm
        T1 = F.pose_to_T(pose)
        if arm.ik(T1, arm.q) is None:
            self.ctl.halt_program(f"moveL: no inverse kinematics solution for {pose}")
            return False
        return self._run(M.LinearMove(arm.T_base_tcp.copy(), T1, arm.T_flange_tcp.copy(), v, a), now_s,
                         self._async(), list(map(float, pose)))

    @_command(C.MOVEL_FK)
    def _movel_fk(self, cmd: int, now_s: float) -> bool:
        q = self.regs.dbls(0, 6)
        v, a = self._speed_accel(LINEAR_SPEED_ACCEL)
        arm = self.ctl.arm
        T1 = K.fk(q) @ arm.T_flange_tcp
        return self._run(M.LinearMove(arm.T_base_tcp.copy(), T1, arm.T_flange_tcp.copy(), v, a), now_s,
                         self._async(), list(map(float, q)))

    @_command(C.MOVE_PATH)
    def _move_path(self, cmd: int, now_s: float) -> bool:
        if not self.path:
            self.ctl.halt_program("movePath: no path in the program")
            return False
        return self._run(M.PathMove(list(self.path), self.ctl.arm.T_flange_tcp.copy()), now_s,
                         self._async(), None)

    @_command(C.JOG_START)
    def _jog_start(self, cmd: int, now_s: float) -> bool:
        arm = self.ctl.arm
        self.ctl.start_motion(M.SpeedL(np.asarray(self.regs.dbls(0, 6)), max(self.regs.dbl(7), 0.5),
                                       np.zeros(6), arm.T_flange_tcp.copy()), now_s, True, None)
        return True

    @_command(C.STOPL, C.STOPJ, C.SPEED_STOP, C.SERVO_STOP)
    def _stop(self, cmd: int, now_s: float) -> bool:
        """Decelerate to rest at dbl0: stopL (and speedStop of a speedL) by the TCP speed, the
        others by the fastest joint."""
        decel = self.regs.dbl(0)
        async_ = self._async() if cmd in (C.STOPL, C.STOPJ) else False
        arm = self.ctl.arm
        if arm.motion is None or arm.motion.kind == "stop":
            if arm.motion is None or async_:
                return True
            self.sync_busy = True  # done when the running stop ends
            return False
        if cmd == C.STOPL or cmd == C.SPEED_STOP and isinstance(arm.motion, M.SpeedL):
            speed = math.sqrt(sum(x * x for x in arm.tcp_speed[:3]))
            dur = speed / decel if decel > 0 else 0.0
        else:
            dur = float(np.max(np.abs(arm.qd))) / decel if decel > 0 else 0.0
        arm.drop_motion("stopping")
        self.ctl.start_motion(M.StopMotion(arm.q.copy(), arm.qd.copy(), dur), now_s, False, None)
        if async_:
            return True
        self.sync_busy = True
        return False

    # ------------------------------------------------------------------ settings

    @_command(C.SET_TCP)
    def _set_tcp(self, cmd: int, now_s: float) -> bool:
        pose = self.regs.dbls(0, 6)
        # A held part hangs from the flange: a new TCP offset does not move it.
        self.ctl.world.rebase_held(self.ctl.arm.set_tcp_offset(F.pose_to_T(pose)))
        self.ctl.emit("set_tcp", pose=self.regs.dbls(0, 6))
        return True

    @_command(C.SET_PAYLOAD, C.SET_TARGET_PAYLOAD)
    def _set_payload(self, cmd: int, now_s: float) -> bool:
        arm = self.ctl.arm
        arm.payload_kg = self.regs.dbl(0)
        arm.payload_cog_m = tuple(self.regs.dbls(1, 3))
        self.ctl.emit("set_payload", mass_kg=arm.payload_kg, cog_m=list(arm.payload_cog_m))
        return True

    @_command(C.SET_WATCHDOG)
    def _set_watchdog(self, cmd: int, now_s: float) -> bool:
        f = self.regs.dbl(0)
        self.watchdog.set_min_frequency(f, now_s)
        self.ctl.emit("watchdog_set", min_frequency_hz=f)
        return True

    @_command(C.PROTECTIVE_STOP)
    def _trigger_protective_stop(self, cmd: int, now_s: float) -> bool:
        self.ctl.protective_stop("triggerProtectiveStop()")
        return True

    @_command(C.STOP_SCRIPT)
    def _stop_script(self, cmd: int, now_s: float) -> bool:
        self.ctl.stop_program("stopScript")
        return False  # the program ends without answering 2

    # ------------------------------------------------------------------ queries

    def _ik_solution(self, cmd: int) -> tuple[list[float], np.ndarray | None]:
        """(target pose, nearest IK solution or None); the ARGS forms carry q_near in dbl6-11
        (all zero: the current joints)."""
        x = self.regs.dbls(0, 6)
        arm = self.ctl.arm
        with_q_near = cmd in (C.GET_INVERSE_KINEMATICS_ARGS, C.GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS)
        q_near = self.regs.dbls(6, 6) if with_q_near else arm.q.tolist()
        if with_q_near and not any(q_near):
            q_near = arm.q.tolist()
        return x, arm.ik(F.pose_to_T(x), q_near)

    @_command(C.GET_INVERSE_KINEMATICS_ARGS, C.GET_INVERSE_KINEMATICS_DEFAULT)
    def _inverse_kinematics(self, cmd: int, now_s: float) -> bool:
        x, sol = self._ik_solution(cmd)
        if sol is None:
            self.ctl.halt_program(f"get_inverse_kin: no solution for {x}")
            return False
        self.regs.set_dbl_result(sol)
        return True

    @_command(C.GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT, C.GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS)
    def _ik_has_solution(self, cmd: int, now_s: float) -> bool:
        _, sol = self._ik_solution(cmd)
        self.regs.set_int_result(int(sol is not None))
        return True

    @_command(C.GET_FORWARD_KINEMATICS_DEFAULT)
    def _forward_kinematics(self, cmd: int, now_s: float) -> bool:
        self.regs.set_dbl_result(self.ctl.arm.tcp_pose)
        return True

    @_command(C.GET_FORWARD_KINEMATICS_ARGS)
    def _forward_kinematics_args(self, cmd: int, now_s: float) -> bool:
        q = self.regs.dbls(0, 6)
        tcp = self.regs.dbls(6, 6)
        T_flange_tcp = F.pose_to_T(tcp) if any(tcp) else self.ctl.arm.T_flange_tcp
        self.regs.set_dbl_result(F.T_to_pose(K.fk(q) @ T_flange_tcp))
        return True

    @_command(C.IS_POSE_WITHIN_SAFETY_LIMITS)
    def _pose_within_limits(self, cmd: int, now_s: float) -> bool:
        arm = self.ctl.arm
        T = F.pose_to_T(self.regs.dbls(0, 6))
        qs = arm.ik(T, arm.q)
        self.regs.set_int_result(int(qs is not None and arm.in_box(T[:3, 3])))
        return True

    @_command(C.IS_JOINTS_WITHIN_SAFETY_LIMITS)
    def _joints_within_limits(self, cmd: int, now_s: float) -> bool:
        arm = self.ctl.arm
        q = self.regs.dbls(0, 6)
        p = (K.fk(q) @ arm.T_flange_tcp)[:3, 3]
        self.regs.set_int_result(int(K.within_joint_limits(q) and arm.in_box(p)))
        return True

    @_command(C.GET_TCP_OFFSET)
    def _tcp_offset(self, cmd: int, now_s: float) -> bool:
        self.regs.set_dbl_result(F.T_to_pose(self.ctl.arm.T_flange_tcp))
        return True

    @_command(C.GET_TARGET_WAYPOINT)
    def _target_waypoint(self, cmd: int, now_s: float) -> bool:
        arm = self.ctl.arm
        self.regs.set_dbl_result(arm.motion_target or arm.tcp_pose)
        return True

    @_command(C.IS_STEADY)
    def _is_steady(self, cmd: int, now_s: float) -> bool:
        self.regs.set_int_result(int(self.ctl.arm.motion is None))
        return True

    @_command(C.GET_FREEDRIVE_STATUS)
    def _freedrive_status(self, cmd: int, now_s: float) -> bool:
        self.regs.set_int_result(0)
        return True

    @_command(*NOT_MODELLED)
    def _not_modelled(self, cmd: int, now_s: float) -> bool:
        if cmd in (C.STOP_CONTACT_DETECTION, C.READ_CONTACT_DETECTION):
            self.regs.set_int_result(0)  # no contact
        self.ctl.emit("command_not_modelled", cmd=cmd)
        return True

    def _unknown(self, cmd: int, now_s: float) -> bool:
        log.warning("unknown script command id %d: reported done without effect", cmd)
        self.ctl.emit("unknown_command", cmd=cmd)
        return True

    # ------------------------------------------------------------------ realtime commands

    @_realtime(C.SPEEDJ)
    def _speedj(self, cmd: int, now_s: float) -> None:
        qd = np.asarray(self.regs.dbls(0, 6))
        a = self.regs.dbl(6) or 0.5
        arm = self.ctl.arm
        if isinstance(arm.motion, M.SpeedJ):
            arm.motion.qd_target, arm.motion.accel_radps2 = qd, a
        else:
            self.ctl.start_motion(M.SpeedJ(qd, a, arm.qd.copy()), now_s, False, None)

    @_realtime(C.SPEEDL)
    def _speedl(self, cmd: int, now_s: float) -> None:
        xd = np.asarray(self.regs.dbls(0, 6))
        a = self.regs.dbl(6) or 0.25
        arm = self.ctl.arm
        if isinstance(arm.motion, M.SpeedL):
            arm.motion.xd_target, arm.motion.accel_mps2 = xd, a
        else:
            self.ctl.start_motion(M.SpeedL(xd, a, np.zeros(6), arm.T_flange_tcp.copy()), now_s, False, None)

    @_realtime(C.SERVOJ, C.SERVOL)
    def _servo(self, cmd: int, now_s: float) -> None:
        target = self.regs.dbls(0, 6)
        arm = self.ctl.arm
        if cmd == C.SERVOL:
            qt = arm.ik(F.pose_to_T(target), arm.q)
            if qt is None:
                self.ctl.halt_program(f"servoL: no inverse kinematics solution for {target}")
                return
        else:
            qt = np.asarray(target)
        if isinstance(arm.motion, M.Servo):
            arm.motion.q_target = qt
        else:
            self.ctl.start_motion(M.Servo(qt), now_s, False, list(map(float, target)))

    @_realtime(C.GET_STEPTIME)
    def _step_time(self, cmd: int, now_s: float) -> None:
        self.regs.set_dbl_result([self.ctl.period_s])

    @_realtime(C.GET_ACTUAL_JOINT_POSITIONS_HISTORY)
    def _joint_positions_history(self, cmd: int, now_s: float) -> None:
        self.regs.set_dbl_result(self.ctl.arm.q)  # no history: the current joints

    @_realtime(C.GET_JOINT_TORQUES)
    def _joint_torques(self, cmd: int, now_s: float) -> None:
        self.regs.set_dbl_result([0.0] * 6)

    @_realtime(C.GET_ACTUAL_TOOL_FLANGE_POSE)
    def _tool_flange_pose(self, cmd: int, now_s: float) -> None:
        self.regs.set_dbl_result(self.ctl.arm.flange_pose())

    @_realtime(C.TOOL_CONTACT)
    def _tool_contact(self, cmd: int, now_s: float) -> None:
        self.regs.set_int_result(0)  # no contact

    @_realtime(C.FORCE_MODE, C.DIRECT_TORQUE, C.GET_MASS_MATRIX, C.GET_CORIOLIS_AND_CENTRIFUGAL_TORQUES,
               C.GET_TARGET_JOINT_ACCELERATIONS, C.GET_JACOBIAN, C.GET_JACOBIAN_TIME_DERIVATIVE)
    def _realtime_not_modelled(self, cmd: int, now_s: float) -> None:
        pass


if set(_REALTIME) != REALTIME:  # the protocol's realtime set and the handlers must agree
    raise RuntimeError(f"realtime handlers {sorted(set(_REALTIME) ^ REALTIME)} disagree with commands.REALTIME")
