"""The mock controller's state and control cycle: arm, modes, safety, registers, the emulated
`rtde_control` script (register protocol of ../shared/docs/rtde-mock-protocol.md section 9),
IO, the world, faults and the event log.

No sockets here: the server calls `tick(now_s)` once per control cycle and the `apply_*` /
`dashboard` / `load_program` entry points from its connection threads, all under `lock`.
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from robot import frames as F
from robot import kinematics as K
from robot.mock_ur import motion as M
from robot.mock_ur.faults import Fault, make_fault
from robot.mock_ur.world import World
from schemas.config import CellConfig

log = logging.getLogger(__name__)

# robot_mode
ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING"}
POWER_OFF, IDLE, RUNNING = 3, 5, 7
# safety_mode
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}
NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP = 1, 3, 7
SAFETY_BITS_NORMAL = 1 << 0
SAFETY_BITS_PSTOP = 1 << 2
SAFETY_BITS_ESTOP = (1 << 6) | (1 << 7)
# runtime_state
STOPPED, PLAYING, PAUSED = 1, 2, 4
RUNTIME_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}

REALTIME_CMDS = {6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
NOOP_CMDS = {7, 8, 18, 19, 20, 21, 42, 52, 53, 56, 57, 59, 62, 63, 64, 12, 51}

# a/v: any number token, `nan`/`inf` included (they must reach the non-finite check, not a default)
_MOVEL_RE = re.compile(r"movel\(\s*p\[([^\]]*)\]\s*(?:,\s*a\s*=\s*([-+.\w]+))?\s*(?:,\s*v\s*=\s*([-+.\w]+))?")
_MOVEJ_RE = re.compile(r"movej\(\s*\[([^\]]*)\]\s*(?:,\s*a\s*=\s*([-+.\w]+))?\s*(?:,\s*v\s*=\s*([-+.\w]+))?")
_SETDO_RE = re.compile(r"^\s*set_(standard_|configurable_|tool_)?digital_out\(\s*(\d+)\s*,\s*(True|False|true|false|1|0)\s*\)")


# How many input_double_register arguments (from 0) each command reads (protocol doc section
# 9.5). A real controller raises a runtime error on a non-finite argument: the program halts with a
# script error before anything moves (`_non_finite_arg`). Commands 66-71 are not modelled.
DOUBLE_ARGS = {1: 8, 2: 8, 3: 8, 4: 8, 6: 18, 9: 8, 10: 8, 11: 11, 12: 9, 15: 1, 16: 1, 17: 4, 20: 1,
               21: 1, 24: 11, 25: 6, 29: 6, 30: 14, 33: 1, 34: 1, 35: 1, 36: 6, 37: 6, 39: 12, 41: 14,
               44: 12, 46: 6, 51: 13, 52: 6, 55: 6, 56: 7, 57: 7, 59: 3, 60: 6, 61: 14, 62: 6, 65: 10}
COMMAND_NAMES = {1: "moveJ", 2: "moveJ_IK", 3: "moveL", 4: "moveL_FK", 6: "forceMode", 9: "speedJ",
                 10: "speedL", 11: "servoJ", 12: "servoC", 15: "speedStop", 16: "servoStop", 17: "setPayload",
                 24: "servoL", 29: "setTcp", 30: "getInverseKinematics", 33: "stopL", 34: "stopJ",
                 35: "setWatchdog", 36: "isPoseWithinSafetyLimits", 37: "isJointsWithinSafetyLimits",
                 41: "jogStart", 44: "getForwardKinematics", 45: "movePath", 46: "getInverseKinematics",
                 51: "moveUntilContact", 60: "getInverseKinematicsHasSolution",
                 61: "getInverseKinematicsHasSolution", 65: "setTargetPayload"}


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def _number(token: str | None, default: float) -> float:
    """A path line's a=/v= value: `nan`/`inf` parse (and are refused at run time); no or an
    unreadable token gives the default."""
    if not token:
        return default
    try:
        return float(token)
    except ValueError:
        return default


class Controller:
    """The mock UR controller; every public method must be called with `lock` held."""

    def __init__(self, cfg: CellConfig, faults: list[Fault] | None = None) -> None:
        self.cfg = cfg
        self.mock = cfg.mock
        self.lock = threading.RLock()
        self.t_start_s = time.monotonic()
        self.period_s = 1.0 / self.mock.tick_hz
        self.events: deque[dict[str, Any]] = deque(maxlen=self.mock.max_events)
        self.seq = 0
        self.values: dict[str, object] = {}
        self.world = World(cfg.gripper, cfg.mill, cfg.mock, self.emit)
        self.on_drop: Callable[[Any], None] = lambda which: None  # set by the server
        self.stall_until_s = 0.0
        self.stall_which = "all"
        self.tick_late_s: deque[float] = deque(maxlen=20_000)  # control cycle lateness, for the bench
        self.loaded_program = "<unnamed>"
        self.runtime_state = STOPPED
        self._reset_script()
        self.reset_robot()
        self.faults: list[Fault] = []
        self.timed: list[tuple[float, Fault]] = []
        # The simulated cell camera (rendered from this world by `pickcell vision --source mock:`)
        # can be "unplugged" through the control API; the controller itself ignores it.
        self.camera_connected = True
        for f in faults or []:
            self.inject(f)

    # ------------------------------------------------------------------ events

    def emit(self, type_: str, **fields: Any) -> None:
        self.seq += 1
        ev = {"seq": self.seq, "t_s": time.monotonic(), "type": type_, **fields}
        self.events.append(ev)
        log.debug("event %s", ev)

    def events_since(self, since_s: float | None = None, after_seq: int | None = None,
                     types: list[str] | None = None) -> list[dict[str, Any]]:
        out = []
        for ev in self.events:
            if since_s is not None and ev["t_s"] <= since_s:
                continue
            if after_seq is not None and ev["seq"] <= after_seq:
                continue
            if types and ev["type"] not in types:
                continue
            out.append(ev)
        return out

    # ------------------------------------------------------------------ state

    def reset_robot(self) -> None:
        """Arm at its initial joints, no TCP offset, IO zero, safety normal, world empty."""
        self.q = np.asarray(self.mock.initial_q_rad, dtype=float)
        self.qd = np.zeros(6)
        self.T_flange_tcp = np.eye(4)
        self.payload_kg = 0.0
        self.payload_cog_m = (0.0, 0.0, 0.0)
        self.motion: M.Motion | None = None
        self.motion_t0_s = 0.0
        self.motion_elapsed_s = 0.0
        self.motion_last_s = 0.0
        self.motion_async = False
        self.motion_target: list[float] | None = None
        self._last_progress = 0
        self.robot_mode = RUNNING
        self.safety_mode = NORMAL
        self.safety_bits = SAFETY_BITS_NORMAL
        self.pstop_t_s = 0.0
        self.do_bits = 0
        self.di_bits = 0
        self.di_forced: dict[int, bool] = {}
        self.analog_in = [0.0, 0.0]
        self.analog_out = [0.0, 0.0]
        self.speed_fraction = 1.0
        self.slow_factor = 1.0
        self.in_int = [0] * 48
        self.in_dbl = [0.0] * 48
        self.out_int = [0] * 48
        self.out_dbl = [0.0] * 48
        self.world.reset()
        self._update_tcp(0.0, moving=False)
        self._init_values()

    def _reset_script(self) -> None:
        self.reg_off = 0
        self.executing = False
        self.sync_busy = False
        self.op_id = 0
        self.prog_counter = 0
        self.path: list[tuple[str, np.ndarray, float, float]] = []
        self.watchdog_period_s: float | None = None
        self.last_kick_s = time.monotonic()
        self.custom_pending: float | None = None

    def reset(self) -> None:
        """Control API `reset()`: robot, IO, world, faults and events back to the start.
        A running program keeps running (its client stays connected)."""
        self.faults.clear()
        self.timed.clear()
        self.stall_until_s = 0.0
        self.reset_robot()
        if self.runtime_state == PLAYING:
            self._set_out_int(self.reg_off, 1)
            self._write_progress(False, 0)
            self.executing = self.sync_busy = False
        self.events.clear()
        self.emit("reset")

    def _init_values(self) -> None:
        v = self.values
        z6 = (0.0,) * 6
        for n in ("target_qdd", "target_current", "target_moment", "actual_current",
                  "joint_control_output", "actual_TCP_force", "ft_raw_wrench", "payload_inertia",
                  "actual_current_as_torque", "actual_current_window"):
            v[n] = z6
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
        for n in ("tool_analog_input0", "tool_analog_input1", "tool_output_current", "actual_tool_current",
                  "io_current"):
            v[n] = 0.0
        v["tool_temperature"] = 30.0
        for n in ("analog_io_types", "euromap67_input_bits", "euromap67_output_bits", "tool_mode",
                  "tool_analog_input_types", "output_bit_registers0_to_31", "output_bit_registers32_to_63",
                  "input_bit_registers0_to_31", "input_bit_registers32_to_63", "speed_slider_mask",
                  "tool_output_voltage"):
            v[n] = 0
        for i in range(48):
            v[f"output_int_register_{i}"] = self.out_int[i]
            v[f"output_double_register_{i}"] = self.out_dbl[i]
            v[f"input_int_register_{i}"] = self.in_int[i]
            v[f"input_double_register_{i}"] = self.in_dbl[i]
        for i in range(64, 128):
            v[f"output_bit_register_{i}"] = False
            v[f"input_bit_register_{i}"] = False
        self._refresh_values(0.0)

    def _set_out_int(self, i: int, value: int) -> None:
        self.out_int[i] = value
        self.values[f"output_int_register_{i}"] = value

    def _set_out_dbl(self, start: int, values: list[float] | np.ndarray) -> None:
        for k, x in enumerate(values):
            self.out_dbl[start + k] = float(x)
            self.values[f"output_double_register_{start + k}"] = float(x)

    def _update_tcp(self, dt_s: float, moving: bool) -> None:
        T = K.fk(self.q) @ self.T_flange_tcp
        pose = F.T_to_pose(T)
        if moving and dt_s > 0 and hasattr(self, "tcp_pose"):
            lin = [(pose[i] - self.tcp_pose[i]) / dt_s for i in range(3)]
            w = F.R_to_rotvec(T[:3, :3] @ self.T_base_tcp[:3, :3].T) / dt_s
            self.tcp_speed = (*lin, *w.tolist())
        else:
            self.tcp_speed = (0.0,) * 6
        self.T_base_tcp = T
        self.tcp_pose = pose

    def _refresh_values(self, now_s: float) -> None:
        v = self.values
        q = tuple(self.q.tolist())
        qd = tuple(self.qd.tolist())
        v["timestamp"] = now_s - self.t_start_s
        v["target_q"] = v["actual_q"] = q
        v["target_qd"] = v["actual_qd"] = qd
        v["actual_TCP_pose"] = v["target_TCP_pose"] = tuple(self.tcp_pose)
        v["actual_TCP_speed"] = v["target_TCP_speed"] = self.tcp_speed
        v["actual_digital_input_bits"] = self.di_bits
        v["actual_digital_output_bits"] = self.do_bits
        v["robot_mode"] = self.robot_mode
        v["safety_mode"] = self.safety_mode
        v["safety_status"] = self.safety_mode
        v["safety_status_bits"] = self.safety_bits
        v["joint_mode"] = (253 if self.robot_mode == RUNNING else 239 if self.robot_mode == POWER_OFF else 255,) * 6
        v["runtime_state"] = self.runtime_state
        powered = self.robot_mode in (4, 5, 6, 7)
        v["robot_status_bits"] = (1 if powered else 0) | (2 if self.runtime_state == PLAYING else 0)
        v["speed_scaling"] = 1.0 / self.slow_factor
        v["target_speed_fraction"] = self.speed_fraction
        v["standard_analog_input0"], v["standard_analog_input1"] = self.analog_in
        v["standard_analog_output0"], v["standard_analog_output1"] = self.analog_out
        v["payload"] = self.payload_kg
        v["payload_cog"] = self.payload_cog_m

    # ------------------------------------------------------------------ control cycle

    def tick(self, now_s: float) -> None:
        self._timed_faults(now_s)
        if self.runtime_state == PLAYING:
            self._script_cycle(now_s)
            self._watchdog(now_s)
        q_prev = self.q.copy()
        moving = False
        step = 0.0
        if self.motion is not None:
            moving = True
            # motion time: wall time scaled by [mock] speed_scale, the speed slider and slow_moves;
            # speeds are reported and limited per motion second (the arm's physical speeds)
            step = max(0.0, (now_s - self.motion_last_s) * self.mock.speed_scale * self.speed_fraction
                       / self.slow_factor)
            self.motion_last_s = now_s
            self.motion_elapsed_s += step
            self._advance_motion(now_s, step)
        # at rest once a motion has ended (a finite difference would report its last step)
        still = not moving or self.motion is None or step <= 0.0
        self.qd = np.zeros(6) if still else (self.q - q_prev) / step
        if moving:
            self._update_tcp(step, moving=not still)
        elif any(self.tcp_speed):
            self.tcp_speed = (0.0,) * 6
        world_bits = self.world.update(now_s, self.do_bits, self.T_base_tcp)
        di = world_bits
        for bit, val in self.di_forced.items():
            di = di | (1 << bit) if val else di & ~(1 << bit)
        if di != self.di_bits:
            changed = di ^ self.di_bits
            for bit in range(18):
                if changed >> bit & 1:
                    self.emit("io_in", bit=bit, value=bool(di >> bit & 1), name=self.world.in_names.get(bit))
            self.di_bits = di
        if self.custom_pending is not None and now_s >= self.custom_pending:
            self.custom_pending = None
            self._set_out_int(self.reg_off, 2)
            self._end_program("custom script finished")
        self._refresh_values(now_s)

    def _advance_motion(self, now_s: float, step_s: float) -> None:
        mot = self.motion
        if mot is None:
            return
        for f in list(self.faults):
            if f.name == "pstop_next_move" and f.params.get("_armed_for") is mot:
                after = f.params["after_s"]
                if after is None:
                    after = float(f.params["fraction"]) * getattr(mot, "duration_s", 0.5)
                if self.motion_elapsed_s >= after:
                    self.faults.remove(f)
                    self.protective_stop("injected fault pstop_next_move")
                    return
        q_new = mot.update(self.motion_elapsed_s, self.q)
        if q_new is None:
            self._halt_program(f"{mot.kind}: no inverse kinematics solution along the path")
            return
        reason = self._violation(q_new, step_s)
        if reason is not None:
            self.protective_stop(reason)
            return
        self.q = q_new
        if isinstance(mot, M.PathMove) and self.motion_async and mot.progress != self._last_progress:
            self._last_progress = mot.progress
            self._write_progress(True, mot.progress)
        if mot.done:
            self._finish_motion("arrived" if mot.kind != "stop" else "stopped")

    def _violation(self, q_new: np.ndarray, step_s: float) -> str | None:
        if not K.within_joint_limits(q_new):
            return f"joint limit: q = {np.round(q_new, 4).tolist()}"
        dq = np.abs(q_new - self.q)
        # the joint speed limit (with margin) per motion second; a jump of more than 0.02 rad
        # in a cycle with no time step would be an IK branch flip
        if np.any(dq > np.asarray(K.QD_MAX_RADPS) * 1.5 * step_s + 0.02):
            return f"joint speed limit: {np.round(dq / max(step_s, 1e-9), 3).tolist()} rad/s"
        p = (K.fk(q_new) @ self.T_flange_tcp)[:3, 3]
        lo, hi = self.mock.safety_min_m, self.mock.safety_max_m
        if not all(lo[i] <= p[i] <= hi[i] for i in range(3)):
            return f"safety box: TCP at {np.round(p, 4).tolist()} outside {list(lo)}..{list(hi)}"
        return None

    def _start_motion(self, mot: M.Motion, now_s: float, async_: bool, target: list[float] | None) -> None:
        if self.motion is not None:
            self.emit("move_end", kind=self.motion.kind, result="replaced", tcp_pose=self.tcp_pose)
        self.motion = mot
        self.motion_t0_s = self.motion_last_s = now_s
        self.motion_elapsed_s = 0.0
        self.motion_async = async_
        self.motion_target = target
        if mot.kind not in ("stop",):
            for f in self.faults:
                if f.name == "pstop_next_move" and "_armed_for" not in f.params:
                    f.params["_armed_for"] = mot
                    break
        self.emit("move_start", kind=mot.kind, target=target, async_=async_, tcp_pose=self.tcp_pose,
                  q=self.q.tolist(), duration_s=getattr(mot, "duration_s", None))
        if async_:
            self.op_id = (self.op_id + 1) & 127
            self._write_progress(True, 0)

    def _finish_motion(self, result: str) -> None:
        mot = self.motion
        self.motion = None
        if mot is not None:
            self.emit("move_end", kind=mot.kind, result=result, tcp_pose=self.tcp_pose, q=self.q.tolist())
        if self.sync_busy:
            self.sync_busy = False
            if result in ("arrived", "stopped"):
                self._set_out_int(self.reg_off, 2)
        self._write_progress(False, 0)

    def _abort_motion(self, result: str) -> None:
        if self.motion is not None:
            mot = self.motion
            self.motion = None
            self.emit("move_end", kind=mot.kind, result=result, tcp_pose=self.tcp_pose, q=self.q.tolist())
        self.sync_busy = False
        self.qd = np.zeros(6)
        self._write_progress(False, 0)

    def _write_progress(self, running: bool, progress: int) -> None:
        self.prog_counter = (self.prog_counter + 1) & 127
        word = (progress & 0x7FFF) | (int(running) << 15) | (self.prog_counter << 16) | (self.op_id << 24)
        self._set_out_int(self.reg_off + 2, word)

    # ------------------------------------------------------------------ safety

    def protective_stop(self, reason: str) -> None:
        if self.safety_mode == PROTECTIVE_STOP:
            return
        log.warning("protective stop: %s", reason)
        self._abort_motion("protective_stop")
        self.safety_mode = PROTECTIVE_STOP
        self.safety_bits = SAFETY_BITS_PSTOP
        self.pstop_t_s = time.monotonic()
        self.emit("protective_stop", reason=reason, tcp_pose=self.tcp_pose, q=self.q.tolist())
        if self.mock.pstop_stops_program and self.runtime_state in (PLAYING, PAUSED):
            self._end_program("protective stop")

    def unlock_protective_stop(self) -> str:
        if self.safety_mode in (ROBOT_EMERGENCY_STOP, 6):
            return "Cannot unlock protective stop: robot is in emergency stop"
        if self.safety_mode == PROTECTIVE_STOP:
            wait = self.mock.pstop_unlock_delay_s - (time.monotonic() - self.pstop_t_s)
            if wait > 0:
                return (f"Cannot unlock protective stop until {self.mock.pstop_unlock_delay_s:g}s after occurrence. "
                        "Always inspect cause of protective stop before unlocking")
            self.safety_mode = NORMAL
            self.safety_bits = SAFETY_BITS_NORMAL
            self.emit("unlock_protective_stop")
        return "Protective stop releasing"

    def emergency_stop(self, reason: str) -> None:
        log.warning("emergency stop: %s", reason)
        self._abort_motion("emergency_stop")
        self.safety_mode = ROBOT_EMERGENCY_STOP
        self.safety_bits = SAFETY_BITS_ESTOP
        if self.runtime_state in (PLAYING, PAUSED):
            self._end_program("emergency stop")
        self.robot_mode = POWER_OFF
        self.emit("estop", reason=reason)

    def release_estop(self) -> None:
        if self.safety_mode in (ROBOT_EMERGENCY_STOP, 6):
            self.safety_mode = NORMAL
            self.safety_bits = SAFETY_BITS_NORMAL
            self.emit("estop_release")

    def _halt_program(self, reason: str) -> None:
        """A runtime error in the program (e.g. no IK solution): motion stops, program ends."""
        log.warning("program halted: %s", reason)
        self._abort_motion("halted")
        self.emit("script_error", reason=reason)
        if self.runtime_state in (PLAYING, PAUSED):
            self._end_program(reason)

    # ------------------------------------------------------------------ program

    def load_program(self, text: str, port: int) -> None:
        """A complete program arrived on a script port."""
        first = text.lstrip().split("\n", 1)[0].strip()
        if first.startswith("def rtde_control():"):
            self._start_control_script(text)
            return
        handled = self._script_io(text)
        m = re.match(r"def\s+(\w+)\s*\(\s*\)\s*:", first)
        if m is not None:
            # a program replaces the running one; sendCustomScriptFunction's: runs, writes 1
            # then 2 to the ready register, ends
            self.emit("program", state="custom", name=m.group(1), port=port, io_lines=handled)
            if self._can_play():
                self._set_runtime(PLAYING)
                self._set_out_int(self.reg_off, 1)
                self.custom_pending = time.monotonic() + 0.01
            return
        self.emit("script", port=port, handled=bool(handled), text=text[:200])
        if not handled:
            log.info("script on port %d not modelled (ignored): %r", port, text[:80])

    def _script_io(self, text: str) -> int:
        """Apply the set_*digital_out(n, b) lines of a script (the only statements modelled)."""
        handled = 0
        for line in text.splitlines():
            mm = _SETDO_RE.match(line)
            if mm is not None:
                kind, n, val = mm.group(1) or "standard_", int(mm.group(2)), mm.group(3) in ("True", "true", "1")
                bit = n + {"standard_": 0, "configurable_": 8, "tool_": 16}[kind]
                if bit < 18:
                    self.do_bits = self.do_bits | (1 << bit) if val else self.do_bits & ~(1 << bit)
                    handled += 1
        return handled

    def _can_play(self) -> bool:
        if self.robot_mode != RUNNING or self.safety_mode != NORMAL:
            self.emit("program", state="rejected",
                      reason=f"robot mode {ROBOT_MODES[self.robot_mode]}, safety {SAFETY_MODES[self.safety_mode]}")
            log.warning("program not started: robot mode %s, safety %s", ROBOT_MODES[self.robot_mode],
                        SAFETY_MODES[self.safety_mode])
            return False
        return True

    def _start_control_script(self, text: str) -> None:
        lines = text.splitlines()
        off = 0
        for i, line in enumerate(lines[:-1]):
            if line.strip() in ("# float register offset", "# int register offset"):
                m = re.search(r"(\d+)", lines[i + 1])
                if m is not None:
                    off = int(m.group(1))
        path: list[tuple[str, np.ndarray, float, float]] = []
        if "# inject move path" in text:
            seg = text.split("# inject move path", 1)[1]
            for line in seg.splitlines():
                ml, mj = _MOVEL_RE.search(line), _MOVEJ_RE.search(line)
                for kind, mm in (("L", ml), ("J", mj)):
                    if mm is not None:
                        try:
                            vals = _floats(mm.group(1))
                        except ValueError:
                            continue
                        if len(vals) == 6:
                            a = _number(mm.group(2), 1.2)
                            v = _number(mm.group(3), 0.25)
                            path.append((kind, np.asarray(vals), v, a))
        if self.runtime_state == PLAYING:
            self._end_program("replaced by a new program")
        if not self._can_play():
            return
        self._reset_script()
        self.reg_off = off if off in (0, 24) else 0
        self.path = path
        self._set_runtime(PLAYING)
        self._set_out_int(self.reg_off, 1)
        self._write_progress(False, 0)
        self.emit("program", state="playing", name="rtde_control", register_offset=self.reg_off,
                  path_waypoints=len(path))

    def play(self) -> bool:
        """Dashboard `play`: (re)start the emulated control script."""
        if self.runtime_state == PAUSED:
            self._set_runtime(PLAYING)
            return True
        if self.runtime_state == PLAYING:
            return True
        if not self._can_play():
            return False
        self._reset_script()
        self._set_runtime(PLAYING)
        self._set_out_int(self.reg_off, 1)
        self._write_progress(False, 0)
        self.emit("program", state="playing", name="rtde_control", register_offset=self.reg_off, via="play")
        return True

    def pause(self) -> bool:
        if self.runtime_state != PLAYING:
            return False
        self._abort_motion("paused")
        self._set_runtime(PAUSED)
        return True

    def _set_runtime(self, state: int) -> None:
        self.runtime_state = state
        self.values["runtime_state"] = state

    def _end_program(self, reason: str) -> None:
        if self.runtime_state == STOPPED:
            return
        self._abort_motion("program_stopped")
        self._set_runtime(STOPPED)
        self.executing = False
        self.watchdog_period_s = None
        self.emit("program", state="stopped", reason=reason)
        log.info("program stopped: %s", reason)

    def stop_program(self, reason: str) -> None:
        self._end_program(reason)

    # ------------------------------------------------------------------ the register protocol

    def _watchdog(self, now_s: float) -> None:
        if self.watchdog_period_s is not None and now_s - self.last_kick_s > self.watchdog_period_s:
            self.emit("watchdog", missed_s=now_s - self.last_kick_s)
            log.warning("watchdog: no kick for %.3f s, stopping the arm and the program", now_s - self.last_kick_s)
            self._end_program("watchdog expired")

    def _dbl(self, i: int) -> float:
        return self.in_dbl[self.reg_off + i]

    def _dbls(self, start: int, n: int) -> list[float]:
        o = self.reg_off + start
        return self.in_dbl[o:o + n]

    def _script_cycle(self, now_s: float) -> None:
        if self.sync_busy or self.custom_pending is not None:
            return
        off = self.reg_off
        cmd = self.in_int[off]
        if cmd == 0:
            if self.executing or self.out_int[off] != 1:
                self.executing = False
                self._set_out_int(off, 1)
            return
        realtime = cmd in REALTIME_CMDS
        if self.executing and not realtime:
            return
        bad = self._non_finite_arg(cmd)
        if bad is not None:
            self._halt_program(bad)
            return
        if realtime:
            self._realtime(cmd, now_s)
            self._set_out_int(off, 1)
            return
        self.executing = True
        if self._command(cmd, now_s):
            self._set_out_int(off, 2)

    def _non_finite_arg(self, cmd: int) -> str | None:
        """The script-error reason when a command's target, speed or acceleration is NaN or inf
        (checked before the command runs: the arm does not move at all), else None."""
        name = COMMAND_NAMES.get(cmd, f"command {cmd}")
        for i, x in enumerate(self._dbls(0, DOUBLE_ARGS.get(cmd, 0))):
            if not math.isfinite(x):
                return f"{name}: argument {i} (input_double_register_{self.reg_off + i}) = {x} is not finite"
        if cmd == 45:
            for k, (kind, target, v, a) in enumerate(self.path):
                vals = [*target.tolist(), v, a]
                if not all(math.isfinite(x) for x in vals):
                    return f"{name}: waypoint {k} (move{kind.lower()}) {vals} is not finite"
        return None

    def _pose_arg(self) -> list[float]:
        return self._dbls(0, 6)

    def _command(self, cmd: int, now_s: float) -> bool:
        """Run one regular command; True when done now, False when its completion comes later."""
        async_ = self.in_int[self.reg_off + 1] == 1
        if cmd in (1, 2, 3, 4):
            target = self._pose_arg()
            v, a = self._dbl(6), self._dbl(7)
            if not (v > 0 and a > 0):
                v, a = (1.05, 1.4) if cmd in (1, 2) else (0.25, 1.2)
            if cmd == 1:
                mot: M.Motion = M.JointMove(self.q.copy(), np.asarray(target), v, a)
            elif cmd == 2:
                qt = K.ik_nearest(F.pose_to_T(target) @ F.inv(self.T_flange_tcp), self.q)
                if qt is None:
                    self._halt_program(f"moveJ_IK: no inverse kinematics solution for {target}")
                    return False
                mot = M.JointMove(self.q.copy(), qt, v, a)
            else:
                T1 = F.pose_to_T(target) if cmd == 3 else K.fk(target) @ self.T_flange_tcp
                if cmd == 3 and K.ik_nearest(T1 @ F.inv(self.T_flange_tcp), self.q) is None:
                    self._halt_program(f"moveL: no inverse kinematics solution for {target}")
                    return False
                mot = M.LinearMove(self.T_base_tcp.copy(), T1, self.T_flange_tcp.copy(), v, a)
            self._start_motion(mot, now_s, async_, list(map(float, target)))
            if async_:
                return True
            self.sync_busy = True
            return False
        if cmd == 45:
            if not self.path:
                self._halt_program("movePath: no path in the program")
                return False
            self._start_motion(M.PathMove(list(self.path), self.T_flange_tcp.copy()), now_s, async_, None)
            if async_:
                return True
            self.sync_busy = True
            return False
        if cmd in (33, 34, 15, 16):
            decel = self._dbl(0)
            if cmd in (33, 34):
                async_ = self.in_int[self.reg_off + 1] == 1
            else:
                async_ = False
            if self.motion is None or self.motion.kind == "stop":
                return True if self.motion is None or async_ else self._wait_stop()
            if cmd == 33 or cmd == 15 and isinstance(self.motion, M.SpeedL):
                speed = math.sqrt(sum(x * x for x in self.tcp_speed[:3]))
                dur = speed / decel if decel > 0 else 0.0
            else:
                dur = float(np.max(np.abs(self.qd))) / decel if decel > 0 else 0.0
            was_async = self.motion_async
            self.emit("move_end", kind=self.motion.kind, result="stopping", tcp_pose=self.tcp_pose)
            self.motion = None
            self.motion_async = was_async
            self._start_motion(M.StopMotion(self.q.copy(), self.qd.copy(), dur), now_s, False, None)
            if async_:
                return True
            self.sync_busy = True
            return False
        if cmd == 29:
            T_flange_tcp_old = self.T_flange_tcp
            self.T_flange_tcp = F.pose_to_T(self._pose_arg())
            # A held part hangs from the flange: a new TCP offset does not move it.
            self.world.rebase_held(F.inv(self.T_flange_tcp) @ T_flange_tcp_old)
            self._update_tcp(0.0, moving=False)
            self.emit("set_tcp", pose=self._pose_arg())
            return True
        if cmd in (17, 65):
            self.payload_kg = self._dbl(0)
            self.payload_cog_m = tuple(self._dbls(1, 3))
            self.emit("set_payload", mass_kg=self.payload_kg, cog_m=list(self.payload_cog_m))
            return True
        if cmd in (30, 46, 60, 61):
            x = self._pose_arg()
            q_near = self._dbls(6, 6) if cmd in (30, 61) else self.q.tolist()
            if cmd in (30, 61) and not any(q_near):
                q_near = self.q.tolist()
            sol = K.ik_nearest(F.pose_to_T(x) @ F.inv(self.T_flange_tcp), q_near)
            if cmd in (60, 61):
                self._set_out_int(self.reg_off + 1, int(sol is not None))
                return True
            if sol is None:
                self._halt_program(f"get_inverse_kin: no solution for {x}")
                return False
            self._set_out_dbl(self.reg_off, sol)
            return True
        if cmd == 43:
            self._set_out_dbl(self.reg_off, self.tcp_pose)
            return True
        if cmd == 44:
            q = self._dbls(0, 6)
            tcp = self._dbls(6, 6)
            T_tcp = F.pose_to_T(tcp) if any(tcp) else self.T_flange_tcp
            self._set_out_dbl(self.reg_off, F.T_to_pose(K.fk(q) @ T_tcp))
            return True
        if cmd == 36:
            T = F.pose_to_T(self._pose_arg())
            qs = K.ik_nearest(T @ F.inv(self.T_flange_tcp), self.q)
            self._set_out_int(self.reg_off + 1, int(qs is not None and self._in_box(T[:3, 3])))
            return True
        if cmd == 37:
            q = self._dbls(0, 6)
            p = (K.fk(q) @ self.T_flange_tcp)[:3, 3]
            self._set_out_int(self.reg_off + 1, int(K.within_joint_limits(q) and self._in_box(p)))
            return True
        if cmd == 40:
            self._set_out_dbl(self.reg_off, F.T_to_pose(self.T_flange_tcp))
            return True
        if cmd == 28:
            self._set_out_dbl(self.reg_off, self.motion_target or self.tcp_pose)
            return True
        if cmd == 31:
            self.protective_stop("triggerProtectiveStop()")
            return True
        if cmd == 35:
            f = self._dbl(0)
            self.watchdog_period_s = 1.0 / f if f > 0 else None
            self.last_kick_s = now_s
            self.emit("watchdog_set", min_frequency_hz=f)
            return True
        if cmd == 47:
            self._set_out_int(self.reg_off + 1, int(self.motion is None))
            return True
        if cmd == 54:
            self._set_out_int(self.reg_off + 1, 0)
            return True
        if cmd == 41:
            self._start_motion(M.SpeedL(np.asarray(self._dbls(0, 6)), max(self._dbl(7), 0.5), np.zeros(6),
                                        self.T_flange_tcp.copy()), now_s, True, None)
            return True
        if cmd == 255:
            self._end_program("stopScript")
            return False
        if cmd in NOOP_CMDS:
            if cmd in (63, 64):
                self._set_out_int(self.reg_off + 1, 0)
            self.emit("command_not_modelled", cmd=cmd)
            return True
        log.warning("unknown script command id %d: reported done without effect", cmd)
        self.emit("unknown_command", cmd=cmd)
        return True

    def _wait_stop(self) -> bool:
        self.sync_busy = True
        return False

    def _in_box(self, p: np.ndarray) -> bool:
        lo, hi = self.mock.safety_min_m, self.mock.safety_max_m
        return all(lo[i] <= p[i] <= hi[i] for i in range(3))

    def _realtime(self, cmd: int, now_s: float) -> None:
        if cmd == 9:
            qd = np.asarray(self._dbls(0, 6))
            a = self._dbl(6) or 0.5
            if isinstance(self.motion, M.SpeedJ):
                self.motion.qd_target, self.motion.accel_radps2 = qd, a
            else:
                self._start_motion(M.SpeedJ(qd, a, self.qd.copy()), now_s, False, None)
        elif cmd == 10:
            xd = np.asarray(self._dbls(0, 6))
            a = self._dbl(6) or 0.25
            if isinstance(self.motion, M.SpeedL):
                self.motion.xd_target, self.motion.accel_mps2 = xd, a
            else:
                self._start_motion(M.SpeedL(xd, a, np.zeros(6), self.T_flange_tcp.copy()), now_s, False, None)
        elif cmd in (11, 24):
            target = self._dbls(0, 6)
            if cmd == 24:
                qt = K.ik_nearest(F.pose_to_T(target) @ F.inv(self.T_flange_tcp), self.q)
                if qt is None:
                    self._halt_program(f"servoL: no inverse kinematics solution for {target}")
                    return
            else:
                qt = np.asarray(target)
            if isinstance(self.motion, M.Servo):
                self.motion.q_target = qt
            else:
                self._start_motion(M.Servo(qt), now_s, False, list(map(float, target)))
        elif cmd == 26:
            self._set_out_dbl(self.reg_off, [self.period_s])
        elif cmd == 27:
            self._set_out_dbl(self.reg_off, self.q)
        elif cmd == 38:
            self._set_out_dbl(self.reg_off, [0.0] * 6)
        elif cmd == 58:
            self._set_out_dbl(self.reg_off, F.T_to_pose(K.fk(self.q)))
        elif cmd == 25:
            self._set_out_int(self.reg_off + 1, 0)

    # ------------------------------------------------------------------ RTDE inputs

    def apply_inputs(self, fields: dict[str, object], control: bool) -> None:
        """Fields of one `U` input package (already decoded)."""
        now = time.monotonic()
        for name, val in fields.items():
            if name.startswith("input_int_register_"):
                i = int(name.rsplit("_", 1)[1])
                self.in_int[i] = int(val)  # type: ignore[call-overload]
                self.values[name] = int(val)  # type: ignore[call-overload]
                if i == self.reg_off and control:
                    self.last_kick_s = now
            elif name.startswith("input_double_register_"):
                i = int(name.rsplit("_", 1)[1])
                self.in_dbl[i] = float(val)  # type: ignore[arg-type]
                self.values[name] = float(val)  # type: ignore[arg-type]
        for prefix, base, width in (("standard", 0, 8), ("configurable", 8, 8), ("tool", 16, 2)):
            mask = fields.get(f"{prefix}_digital_output_mask")
            value = fields.get(f"{prefix}_digital_output")
            if isinstance(mask, int) and isinstance(value, int):
                m = (mask & ((1 << width) - 1)) << base
                self.do_bits = (self.do_bits & ~m) | ((value << base) & m)
        amask = fields.get("standard_analog_output_mask")
        if isinstance(amask, int):
            for i in range(2):
                if amask >> i & 1:
                    val = fields.get(f"standard_analog_output_{i}")
                    if isinstance(val, float) and math.isfinite(val):
                        self.analog_out[i] = val
        if fields.get("speed_slider_mask") == 1:
            frac = fields.get("speed_slider_fraction")
            if isinstance(frac, float) and math.isfinite(frac):
                self.speed_fraction = min(1.0, max(0.0, frac))

    # ------------------------------------------------------------------ faults

    def inject(self, fault: Fault) -> None:
        self.emit("fault", name=fault.name, params={k: v for k, v in fault.params.items() if not k.startswith("_")})
        in_s = fault.params.get("in_s")
        if in_s:
            self.timed.append((time.monotonic() + float(in_s), Fault(fault.name, {**fault.params, "in_s": 0.0})))
            return
        n = fault.name
        if n == "pstop_next_move":
            self.faults.append(Fault(n, dict(fault.params)))
        elif n == "pstop_at":
            self.protective_stop("injected fault pstop_at")
        elif n == "estop":
            self.emergency_stop("injected fault estop")
        elif n == "drop_rtde":
            self.on_drop(fault.params["which"])
        elif n == "stall":
            self.stall_until_s = time.monotonic() + float(fault.params["duration_s"])
            self.stall_which = str(fault.params["which"])
        elif n == "slow_moves":
            self.slow_factor = float(fault.params["factor"])
        elif n == "gripper_empty":
            self.world.gripper_empty_count = int(fault.params["count"])
        elif n == "door_stuck":
            self.world.door_stuck = True
        elif n == "program_stop":
            self._end_program("injected fault program_stop")

    def inject_named(self, name: str, params: dict[str, Any]) -> None:
        self.inject(make_fault(name, params))

    def clear_faults(self) -> None:
        self.faults.clear()
        self.timed.clear()
        self.stall_until_s = 0.0
        self.slow_factor = 1.0
        self.world.gripper_empty_count = 0
        self.world.door_stuck = False
        self.emit("faults_cleared")

    def _timed_faults(self, now_s: float) -> None:
        if not self.timed:
            return
        due = [f for t, f in self.timed if t <= now_s]
        if due:
            self.timed = [(t, f) for t, f in self.timed if t > now_s]
            for f in due:
                self.inject(f)

    def stalled(self, kind: str) -> bool:
        """Is the controller 'not answering' for a connection of this kind?"""
        if time.monotonic() >= self.stall_until_s:
            return False
        w = self.stall_which
        if w == "all":
            return True
        if w == "rtde":
            return kind in ("receive", "control", "io", "unknown")
        return w == kind

    # ------------------------------------------------------------------ control API views

    def world_state(self) -> dict[str, Any]:
        st = self.world.state()
        st.update({
            "now_s": time.monotonic(),
            "camera_connected": self.camera_connected,
            "tcp_pose": list(self.tcp_pose),
            "flange_pose": F.T_to_pose(K.fk(self.q)),
            "q": self.q.tolist(),
            "qd": self.qd.tolist(),
            "tcp_offset_pose": F.T_to_pose(self.T_flange_tcp),
            "payload_kg": self.payload_kg,
            "robot_mode": ROBOT_MODES[self.robot_mode],
            "safety_mode": SAFETY_MODES[self.safety_mode],
            "runtime_state": RUNTIME_NAMES[self.runtime_state],
            "moving": self.motion is not None,
            "motion": self.motion.kind if self.motion is not None else None,
            "digital_out_bits": self.do_bits,
            "digital_in_bits": self.di_bits,
            "analog_in": list(self.analog_in),
            "analog_out": list(self.analog_out),
            "faults": [f.name for f in self.faults] + [f"{f.name}@{t:.3f}" for t, f in self.timed],
            "slow_factor": self.slow_factor,
        })
        return st

    def set_input(self, bit: int, value: bool | None) -> None:
        if not 0 <= bit <= 17:
            raise ValueError(f"digital input bit must be 0..17, got {bit}")
        if value is None:
            self.di_forced.pop(bit, None)
        else:
            self.di_forced[bit] = bool(value)

    def set_joints(self, q: list[float]) -> None:
        if len(q) != 6 or not K.within_joint_limits(q):
            raise ValueError(f"q must be 6 joint angles inside the limits, got {q}")
        self._abort_motion("teleported")
        self.q = np.asarray(q, dtype=float)
        self._update_tcp(0.0, moving=False)
        self.emit("set_joints", q=list(q), tcp_pose=self.tcp_pose)
