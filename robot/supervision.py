"""Driver supervision and the agent's health on the wire.

`DriverSupervisor.run` (a thread body) keeps the driver alive: it reconnects with back-off
(doubling from `reconnect_initial_s` up to `reconnect_max_s`) when the driver died or lost its
link, and kicks the controller watchdog at 3x `watchdog_min_hz` in between.

`StatePublisher.run` publishes RobotState at `state_rate_hz` on a fixed-rate schedule (a slow
reading does not slow the rate down), with the agent's health: `intake_running`, `threads_down`,
`attention`, `rejected_payloads`. A non-finite reading from the controller is published without its
poses (and counted), never as an exception that stops the state stream.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable

from pydantic import ValidationError

from robot.arm import Arm, ArmState
from robot.clock import Clock
from schemas import keys
from schemas.bus import Bus
from schemas.config import CellConfig
from schemas.errors import ArmError
from schemas.procs import Backoff
from schemas.robot import RobotState

log = logging.getLogger(__name__)


class DriverSupervisor:
    def __init__(self, cfg: CellConfig, arm: Arm) -> None:
        self.cfg, self.arm = cfg, arm

    def run(self, stop: threading.Event) -> None:
        rc = self.cfg.robot
        kick_period_s = 1.0 / (3.0 * rc.watchdog_min_hz)
        backoff = Backoff(rc.reconnect_initial_s, rc.reconnect_max_s)
        while not stop.is_set():
            if not self.arm.connected:
                if self.arm.ensure_connected():
                    log.info("arm connected (generation %d)", self.arm.generation)
                    backoff.reset()
                else:
                    delay_s = backoff.next_s()
                    log.warning("arm not reachable; retrying in %.1f s", delay_s)
                    stop.wait(delay_s)
                    continue
            try:
                self.arm.kick()
            except ArmError as e:
                log.warning("watchdog kick failed: %s", e)
            stop.wait(kick_period_s)


class StatePublisher:
    def __init__(self, cfg: CellConfig, bus: Bus, arm: Arm, clock: Clock, counters: collections.Counter[str],
                 health: Callable[[], dict]) -> None:
        self.cfg, self.bus, self.arm, self.clock, self.counters = cfg, bus, arm, clock, counters
        self._health = health  # current_job_id, intake_running, threads_down, attention, rejected_payloads
        self.last: ArmState | None = None  # the newest reading (the worker's between-jobs look uses it)

    def run(self, stop: threading.Event) -> None:
        period_s = 1.0 / self.cfg.robot.state_rate_hz
        key = keys.robot_state_key(self.cfg.cell.id)
        due_s = self.clock.monotonic_s() + period_s
        while not stop.wait(max(0.0, due_s - self.clock.monotonic_s())):
            due_s = max(due_s + period_s, self.clock.monotonic_s())  # fixed rate; no catch-up burst
            try:
                st = self.arm.state()
            except ArmError:
                st = ArmState(connected=False)
            self.last = st
            fields = dict(cell_id=self.cfg.cell.id, stamp_ns=self.clock.wall_ns(), connected=st.connected,
                          robot_mode=st.robot_mode, safety_mode=st.safety_mode, runtime_state=st.runtime_state,
                          digital_in_bits=st.digital_in_bits, digital_out_bits=st.digital_out_bits, **self._health())
            try:
                msg = RobotState(**fields, tcp_pose_rotvec=tuple(st.tcp_pose) if st.tcp_pose else None,
                                 joints_rad=tuple(st.q_rad) if st.q_rad else None)
            except ValidationError:
                self.counters["nonfinite_states"] += 1
                msg = RobotState(**fields)
            try:
                self.bus.publish(key, msg)
            except Exception as e:  # zenoh's own error while the router is away
                log.debug("publishing the robot state failed: %s", e)
