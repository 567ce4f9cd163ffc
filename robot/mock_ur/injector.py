"""Injected faults at run time: what each fault does to the controller, faults scheduled for later
(`in_s`), faults armed for the next move, the stall window and the slow-moves factor.

The fault names, parameters and their validation are in `robot.mock_ur.faults`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from robot.mock_ur import motion as M
from robot.mock_ur.faults import Fault, make_fault

if TYPE_CHECKING:
    from robot.mock_ur.controller import Controller

Action = Callable[["FaultInjector", Fault], None]
_ACTIONS: dict[str, Action] = {}


def _action(name: str) -> Callable[[Action], Action]:
    """Register what injecting fault `name` does (at once, or when its `in_s` is due)."""
    def register(fn: Action) -> Action:
        _ACTIONS[name] = fn
        return fn
    return register


class FaultInjector:
    """The faults in effect on one controller."""

    def __init__(self, ctl: Controller) -> None:
        self.ctl = ctl
        self.armed: list[Fault] = []  # pstop_next_move, waiting for (or armed for) a motion
        self.timed: list[tuple[float, Fault]] = []  # (monotonic due time, fault)
        self.stall_until_s = 0.0
        self.stall_which = "all"
        self.slow_factor = 1.0  # slow_moves: motion time runs this many times slower

    def inject(self, fault: Fault) -> None:
        self.ctl.emit("fault", name=fault.name,
                      params={k: v for k, v in fault.params.items() if not k.startswith("_")})
        in_s = fault.params.get("in_s")
        if in_s:
            self.timed.append((time.monotonic() + float(in_s), Fault(fault.name, {**fault.params, "in_s": 0.0})))
            return
        action = _ACTIONS.get(fault.name)
        if action is not None:
            action(self, fault)

    def inject_named(self, name: str, params: dict[str, Any]) -> None:
        self.inject(make_fault(name, params))

    def tick(self, now_s: float) -> None:
        """Inject the scheduled faults that are due."""
        if not self.timed:
            return
        due = [f for t, f in self.timed if t <= now_s]
        if due:
            self.timed = [(t, f) for t, f in self.timed if t > now_s]
            for f in due:
                self.inject(f)

    def reset(self) -> None:
        """No fault armed, scheduled, stalling or slowing (the world's own fault flags are the
        world's)."""
        self.armed.clear()
        self.timed.clear()
        self.stall_until_s = 0.0
        self.slow_factor = 1.0

    def clear(self) -> None:
        """Control API `clear_faults()`: every fault off, the world's included."""
        self.reset()
        self.ctl.world.gripper_empty_count = 0
        self.ctl.world.door_stuck = False
        self.ctl.emit("faults_cleared")

    def names(self) -> list[str]:
        """The armed faults, then the scheduled ones as `name@due_s`."""
        return [f.name for f in self.armed] + [f"{f.name}@{t:.3f}" for t, f in self.timed]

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

    # ------------------------------------------------------------------ pstop_next_move

    def arm_for(self, mot: M.Motion) -> None:
        """A motion starts: the first unarmed pstop_next_move waits for this one."""
        if mot.kind == "stop":
            return
        for f in self.armed:
            if f.name == "pstop_next_move" and "_armed_for" not in f.params:
                f.params["_armed_for"] = mot
                break

    def pstop_due(self, mot: M.Motion, elapsed_s: float) -> bool:
        """Has `mot` run long enough (motion time) for the pstop armed for it? It fires once."""
        for f in list(self.armed):
            if f.name == "pstop_next_move" and f.params.get("_armed_for") is mot:
                after = f.params["after_s"]
                if after is None:
                    after = float(f.params["fraction"]) * getattr(mot, "duration_s", 0.5)
                if elapsed_s >= after:
                    # By identity: `==` on Faults compares their params, and the motions kept there
                    # hold numpy arrays (ValueError, which would end the control cycle's thread).
                    self.armed = [g for g in self.armed if g is not f]
                    return True
        return False


@_action("pstop_next_move")
def _pstop_next_move(inj: FaultInjector, f: Fault) -> None:
    inj.armed.append(Fault(f.name, dict(f.params)))


@_action("pstop_at")
def _pstop_at(inj: FaultInjector, f: Fault) -> None:
    inj.ctl.protective_stop("injected fault pstop_at")


@_action("estop")
def _estop(inj: FaultInjector, f: Fault) -> None:
    inj.ctl.emergency_stop("injected fault estop")


@_action("drop_rtde")
def _drop_rtde(inj: FaultInjector, f: Fault) -> None:
    inj.ctl.on_drop(f.params["which"])


@_action("stall")
def _stall(inj: FaultInjector, f: Fault) -> None:
    inj.stall_until_s = time.monotonic() + float(f.params["duration_s"])
    inj.stall_which = str(f.params["which"])


@_action("slow_moves")
def _slow_moves(inj: FaultInjector, f: Fault) -> None:
    inj.slow_factor = float(f.params["factor"])


@_action("gripper_empty")
def _gripper_empty(inj: FaultInjector, f: Fault) -> None:
    inj.ctl.world.gripper_empty_count = int(f.params["count"])


@_action("door_stuck")
def _door_stuck(inj: FaultInjector, f: Fault) -> None:
    inj.ctl.world.door_stuck = True


@_action("program_stop")
def _program_stop(inj: FaultInjector, f: Fault) -> None:
    inj.ctl.stop_program("injected fault program_stop")
