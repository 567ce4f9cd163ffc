"""The mock controller: one control cycle over its parts, and the program lifecycle.

The parts, each in its own module: the arm and its motion (`arm`), robot and safety modes with
the watchdog (`safety`), the digital/analog IO (`io_state`), the RTDE registers (`registers`),
the emulated `rtde_control` script and its command handlers (`script`), injected faults
(`injector`), the world (`world`), the event log (`events`) and the RTDE output values
(`outputs`). This class wires them together: it advances them each cycle in order and runs
what spans several of them (stops, programs starting and ending).

No sockets here: the server calls `tick(now_s)` once per control cycle and the `apply_inputs` /
`load_program` / dashboard / control API entry points from its connection threads, all under
`lock`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from robot import kinematics as K
from robot.mock_ur import motion as M
from robot.mock_ur import outputs
from robot.mock_ur import program as P
from robot.mock_ur.arm import Arm
from robot.mock_ur.events import EventLog
from robot.mock_ur.faults import Fault
from robot.mock_ur.injector import FaultInjector
from robot.mock_ur.io_state import IOState
from robot.mock_ur.program import RuntimeState
from robot.mock_ur.registers import DONE, READY, Registers
from robot.mock_ur.safety import Safety
from robot.mock_ur.script import ControlScript
from robot.mock_ur.world import World
from schemas import frames as F
from schemas.config import CellConfig

log = logging.getLogger(__name__)

CUSTOM_SCRIPT_RUN_S = 0.01  # how long a custom script function "runs" before it writes 2 and ends
_RUNNING_OR_PAUSED = (RuntimeState.PLAYING, RuntimeState.PAUSED)


class Controller:
    """The mock UR controller; every public method must be called with `lock` held."""

    def __init__(self, cfg: CellConfig, faults: list[Fault] | None = None) -> None:
        self.cfg = cfg
        self.mock = cfg.mock
        self.lock = threading.RLock()
        self.t_start_s = time.monotonic()
        self.period_s = 1.0 / self.mock.tick_hz
        self.events = EventLog(self.mock.max_events)
        self.values: dict[str, object] = {}  # the RTDE output variables, by name
        self.world = World(cfg.gripper, cfg.mill, cfg.mock, self.emit)
        self.on_drop: Callable[[Any], None] = lambda which: None  # set by the server
        self.tick_late_s: deque[float] = deque(maxlen=20_000)  # control cycle lateness, for the bench
        self.loaded_program = "<unnamed>"
        self.runtime_state = RuntimeState.STOPPED
        self.custom_end_s: float | None = None  # a custom script function runs until then
        self.safety = Safety(self.emit, self.mock.pstop_unlock_delay_s)
        self.arm = Arm(self.mock, self.emit)
        self.io = IOState(self.emit)
        self.regs = Registers(self.values)
        self.script = ControlScript(self, self.regs)
        self.faults = FaultInjector(self)
        self.reset_robot()
        # The simulated cell camera (rendered from this world by `pickcell vision --source mock:`)
        # can be "unplugged" through the control API; the controller itself ignores it.
        self.camera_connected = True
        for f in faults or []:
            self.faults.inject(f)

    def emit(self, type_: str, **fields: Any) -> None:
        self.events.emit(type_, **fields)

    # ------------------------------------------------------------------ state

    def reset_robot(self) -> None:
        """Arm at its initial joints, no TCP offset, IO and registers zero, safety normal, world
        empty."""
        self.arm.reset()
        self.safety.reset()
        self.io.reset()
        self.regs.clear()
        self.world.reset()
        outputs.set_constants(self.values)
        self._refresh_values(0.0)

    def reset(self) -> None:
        """Control API `reset()`: robot, IO, world, faults and events back to the start.
        A running program keeps running (its client stays connected)."""
        self.faults.reset()
        self.reset_robot()
        if self.runtime_state == RuntimeState.PLAYING:
            self.regs.set_state(READY)
            self.regs.write_progress(False, 0)
            self.script.executing = self.script.sync_busy = False
        self.events.clear()
        self.emit("reset")

    def _refresh_values(self, now_s: float) -> None:
        outputs.refresh(self.values, now_s - self.t_start_s, self.arm, self.io, self.safety,
                        self.runtime_state, self.faults.slow_factor)

    # ------------------------------------------------------------------ control cycle

    def tick(self, now_s: float) -> None:
        self.faults.tick(now_s)
        if self.runtime_state == RuntimeState.PLAYING:
            if self.custom_end_s is None:
                self.script.cycle(now_s)
            self._check_watchdog(now_s)
        arm = self.arm
        q_prev = arm.q.copy()
        moving = False
        step_s = 0.0
        if arm.motion is not None:
            moving = True
            step_s = arm.step_s(now_s, self.io.speed_fraction, self.faults.slow_factor)
            self._advance_motion(step_s)
        # at rest once a motion has ended (a finite difference would report its last step)
        still = not moving or arm.motion is None or step_s <= 0.0
        arm.qd = np.zeros(6) if still else (arm.q - q_prev) / step_s
        if moving:
            arm.update_tcp(step_s, moving=not still)
        elif any(arm.tcp_speed):
            arm.tcp_speed = (0.0,) * 6
        self.io.update_inputs(self.world.update(now_s, self.io.do_bits, arm.T_base_tcp), self.world.in_names)
        if self.custom_end_s is not None and now_s >= self.custom_end_s:
            self.custom_end_s = None
            self.regs.set_state(DONE)
            self.stop_program("custom script finished")
        self._refresh_values(now_s)

    def _check_watchdog(self, now_s: float) -> None:
        missed_s = self.script.watchdog.missed_s(now_s)
        if missed_s is not None:
            self.emit("watchdog", missed_s=missed_s)
            log.warning("watchdog: no kick for %.3f s, stopping the arm and the program", missed_s)
            self.stop_program("watchdog expired")

    # ------------------------------------------------------------------ motion

    def _advance_motion(self, step_s: float) -> None:
        arm = self.arm
        mot = arm.motion
        if mot is None:
            return
        if self.faults.pstop_due(mot, arm.motion_elapsed_s):
            self.protective_stop("injected fault pstop_next_move")
            return
        q_new = mot.update(arm.motion_elapsed_s, arm.q)
        if q_new is None:
            self.halt_program(f"{mot.kind}: no inverse kinematics solution along the path")
            return
        reason = arm.violation(q_new, step_s)
        if reason is not None:
            self.protective_stop(reason)
            return
        arm.q = q_new
        if isinstance(mot, M.PathMove) and arm.motion_async and mot.progress != arm.reported_progress:
            arm.reported_progress = mot.progress
            self.regs.write_progress(True, mot.progress)
        if mot.done:
            self._finish_motion("arrived" if mot.kind != "stop" else "stopped")

    def start_motion(self, mot: M.Motion, now_s: float, async_: bool, target: list[float] | None) -> None:
        self.arm.start(mot, now_s, async_, target)
        self.faults.arm_for(mot)
        self.script.motion_started(async_)

    def _finish_motion(self, result: str) -> None:
        self.arm.finish(result)
        self.script.motion_finished(result)

    def abort_motion(self, result: str) -> None:
        self.arm.abort(result)
        self.script.motion_aborted()

    # ------------------------------------------------------------------ stops

    def protective_stop(self, reason: str) -> None:
        if self.safety.protective_stopped:
            return
        log.warning("protective stop: %s", reason)
        self.abort_motion("protective_stop")
        self.safety.enter_protective_stop(time.monotonic())
        self.emit("protective_stop", reason=reason, tcp_pose=self.arm.tcp_pose, q=self.arm.q.tolist())
        if self.mock.pstop_stops_program and self.runtime_state in _RUNNING_OR_PAUSED:
            self.stop_program("protective stop")

    def unlock_protective_stop(self) -> str:
        return self.safety.unlock_protective_stop(time.monotonic())

    def emergency_stop(self, reason: str) -> None:
        log.warning("emergency stop: %s", reason)
        self.abort_motion("emergency_stop")
        self.safety.enter_emergency_stop()
        if self.runtime_state in _RUNNING_OR_PAUSED:
            self.stop_program("emergency stop")
        self.emit("estop", reason=reason)

    def halt_program(self, reason: str) -> None:
        """A runtime error in the program (e.g. no IK solution): motion stops, program ends."""
        log.warning("program halted: %s", reason)
        self.abort_motion("halted")
        self.emit("script_error", reason=reason)
        if self.runtime_state in _RUNNING_OR_PAUSED:
            self.stop_program(reason)

    # ------------------------------------------------------------------ programs

    def load_program(self, text: str, port: int) -> None:
        """A complete program arrived on a script port."""
        if P.is_control_script(text):
            self._start_control_script(text)
            return
        writes = P.digital_out_writes(text)
        for bit, value in writes:
            self.io.set_output(bit, value)
        name = P.function_name(text)
        if name is not None:
            # a program replaces the running one; sendCustomScriptFunction's: runs, writes 1
            # then 2 to the ready register, ends
            self.emit("program", state="custom", name=name, port=port, io_lines=len(writes))
            if self._can_play():
                self._set_runtime(RuntimeState.PLAYING)
                self.regs.set_state(READY)
                self.custom_end_s = time.monotonic() + CUSTOM_SCRIPT_RUN_S
            return
        self.emit("script", port=port, handled=bool(writes), text=text[:200])
        if not writes:
            log.info("script on port %d not modelled (ignored): %r", port, text[:80])

    def _start_control_script(self, text: str) -> None:
        off, path = P.register_offset(text), P.move_path(text)
        if self.runtime_state == RuntimeState.PLAYING:
            self.stop_program("replaced by a new program")
        if not self._can_play():
            return
        self._play_control_script(off, path)
        self.emit("program", state="playing", name="rtde_control", register_offset=self.regs.offset,
                  path_waypoints=len(path))

    def play(self) -> bool:
        """Dashboard `play`: (re)start the emulated control script."""
        if self.runtime_state == RuntimeState.PAUSED:
            self._set_runtime(RuntimeState.PLAYING)
            return True
        if self.runtime_state == RuntimeState.PLAYING:
            return True
        if not self._can_play():
            return False
        self._play_control_script(0, [])
        self.emit("program", state="playing", name="rtde_control", register_offset=self.regs.offset, via="play")
        return True

    def pause(self) -> bool:
        if self.runtime_state != RuntimeState.PLAYING:
            return False
        self.abort_motion("paused")
        self._set_runtime(RuntimeState.PAUSED)
        return True

    def stop_program(self, reason: str) -> None:
        if self.runtime_state == RuntimeState.STOPPED:
            return
        self.abort_motion("program_stopped")
        self._set_runtime(RuntimeState.STOPPED)
        self.script.stopped()
        self.emit("program", state="stopped", reason=reason)
        log.info("program stopped: %s", reason)

    def _can_play(self) -> bool:
        refusal = self.safety.play_refusal()
        if refusal is not None:
            self.emit("program", state="rejected", reason=refusal)
            log.warning("program not started: %s", refusal)
            return False
        return True

    def _play_control_script(self, reg_off: int, path: list[P.PathLeg]) -> None:
        self.script.restart(reg_off, path)
        self.custom_end_s = None
        self._set_runtime(RuntimeState.PLAYING)
        self.regs.set_state(READY)
        self.regs.write_progress(False, 0)

    def _set_runtime(self, state: RuntimeState) -> None:
        self.runtime_state = state
        self.values["runtime_state"] = int(state)

    # ------------------------------------------------------------------ RTDE inputs

    def apply_inputs(self, fields: dict[str, object], control: bool) -> None:
        """Fields of one `U` input package (already decoded); `control`: it came from the
        control interface's connection (its command register writes kick the watchdog)."""
        now = time.monotonic()
        if self.regs.write_inputs(fields) and control:
            self.script.watchdog.kick(now)
        self.io.apply_rtde(fields)

    # ------------------------------------------------------------------ control API

    def world_state(self) -> dict[str, Any]:
        arm, io = self.arm, self.io
        st = self.world.state()
        st.update({
            "now_s": time.monotonic(),
            "camera_connected": self.camera_connected,
            "tcp_pose": list(arm.tcp_pose),
            "flange_pose": arm.flange_pose(),
            "q": arm.q.tolist(),
            "qd": arm.qd.tolist(),
            "tcp_offset_pose": F.T_to_pose(arm.T_flange_tcp),
            "payload_kg": arm.payload_kg,
            "robot_mode": self.safety.robot_mode.name,
            "safety_mode": self.safety.safety_mode.name,
            "runtime_state": self.runtime_state.name,
            "moving": arm.motion is not None,
            "motion": arm.motion.kind if arm.motion is not None else None,
            "digital_out_bits": io.do_bits,
            "digital_in_bits": io.di_bits,
            "analog_in": list(io.analog_in),
            "analog_out": list(io.analog_out),
            "faults": self.faults.names(),
            "slow_factor": self.faults.slow_factor,
        })
        return st

    def set_joints(self, q: list[float]) -> None:
        """Teleport the arm (test setup); aborts any motion."""
        if len(q) != 6 or not K.within_joint_limits(q):
            raise ValueError(f"q must be 6 joint angles inside the limits, got {q}")
        self.abort_motion("teleported")
        self.arm.q = np.asarray(q, dtype=float)
        self.arm.update_tcp(0.0, moving=False)
        self.emit("set_joints", q=list(q), tcp_pose=self.arm.tcp_pose)
