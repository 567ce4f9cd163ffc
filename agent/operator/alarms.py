"""Alarms of the operator view, as pure logic: conditions in, alarms raised and cleared out.

A *condition* is a named fact that is true or false now (`protective-stop`, `camera-lost`, ...).
`AlarmBook.set(kind, active, now_ns)` raises an alarm when a condition becomes true (after it has
held for its `debounce_ns`, so that a blink is not an alarm) and clears it when it becomes false.
An alarm keeps the time it was raised and cleared and who acknowledged it; the book keeps the
active alarms and the last `keep` cleared ones. Alarm ids are key-safe: `{kind}-{n}`.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass

# kind -> (severity, text). Severity "stop": the arm is stopped; "fault": something is down or
# not trustworthy; "warn": the cell runs but an operator should look.
KINDS: dict[str, tuple[str, str]] = {
    "protective-stop": ("stop", "Protective stop: inspect the cause, then unlock"),
    "emergency-stop": ("stop", "Emergency stop: release it on the pendant"),
    "watchdog": ("fault", "Control program not running (controller watchdog, a stop on the pendant or a script error)"),
    "controller-unreachable": ("fault", "The robot agent cannot reach the controller"),
    "camera-lost": ("fault", "No camera frames from the vision agent"),
    "vision-agent-gone": ("fault", "The vision agent's liveliness token is gone"),
    "robot-agent-gone": ("fault", "The robot agent's liveliness token is gone (or its intake or worker is down)"),
    "attention": ("stop", "The arm needs attention: no safe retreat was possible"),
    "threads-down": ("fault", "A thread of the robot agent is down"),
    "calibration-failed": ("fault", "Hand-eye calibration failed: the robot agent refuses to pick"),
    "calibration-nominal": ("warn", "Hand-eye calibration is only nominal (not measured)"),
}
DEBOUNCE_NS = {"watchdog": 1_500_000_000, "camera-lost": 0, "controller-unreachable": 1_000_000_000}


@dataclass
class Alarm:
    alarm_id: str
    kind: str
    severity: str
    text: str
    raised_ns: int
    cleared_ns: int | None = None
    acked_ns: int | None = None
    acked_by: str | None = None
    detail: str | None = None

    @property
    def active(self) -> bool:
        return self.cleared_ns is None

    def as_json(self) -> dict:
        return {**asdict(self), "active": self.active}


class AlarmBook:
    def __init__(self, keep: int = 50) -> None:
        self.keep = keep
        self._n = itertools.count(1)
        self.active: dict[str, Alarm] = {}  # kind -> its alarm
        self.cleared: list[Alarm] = []  # newest last
        self._since_ns: dict[str, int] = {}  # kind -> when the condition became true (debounce)

    def set(self, kind: str, active: bool, now_ns: int, detail: str | None = None) -> Alarm | None:
        """The condition `kind` is (not) true at `now_ns`. Returns the alarm that changed, if one did."""
        if kind not in KINDS:
            raise KeyError(f"unknown alarm kind {kind!r}")
        if not active:
            self._since_ns.pop(kind, None)
            alarm = self.active.pop(kind, None)
            if alarm is None:
                return None
            alarm.cleared_ns = now_ns
            self.cleared.append(alarm)
            del self.cleared[:-self.keep]
            return alarm
        if kind in self.active:
            return None
        since = self._since_ns.setdefault(kind, now_ns)
        if now_ns - since < DEBOUNCE_NS.get(kind, 0):
            return None
        severity, text = KINDS[kind]
        alarm = Alarm(f"{kind}-{next(self._n)}", kind, severity, text, raised_ns=now_ns, detail=detail)
        self.active[kind] = alarm
        return alarm

    def find(self, alarm_id: str) -> Alarm | None:
        for a in (*self.active.values(), *self.cleared):
            if a.alarm_id == alarm_id:
                return a
        return None

    def ack(self, alarm_id: str, who: str, now_ns: int) -> Alarm | None:
        a = self.find(alarm_id)
        if a is not None and a.acked_ns is None:
            a.acked_ns, a.acked_by = now_ns, who
        return a

    def all(self) -> list[Alarm]:
        """Active first (newest first), then the cleared ones, newest first."""
        act = sorted(self.active.values(), key=lambda a: a.raised_ns, reverse=True)
        return act + list(reversed(self.cleared))


# ----------------------------------------------------------------------------- from RobotState

PROTECTIVE_STOP_MODES = {3}  # UR safety_mode PROTECTIVE_STOP
EMERGENCY_STOP_MODES = {6, 7}  # SYSTEM_EMERGENCY_STOP, ROBOT_EMERGENCY_STOP
PROGRAM_RUNNING = 2  # UR runtime_state PLAYING


def robot_conditions(st: dict) -> dict[str, bool]:
    """The alarm conditions a RobotState (as JSON) says are true or false."""
    connected = bool(st.get("connected"))
    mode = st.get("safety_mode")
    pstop = connected and mode in PROTECTIVE_STOP_MODES
    estop = connected and mode in EMERGENCY_STOP_MODES
    running = st.get("runtime_state") == PROGRAM_RUNNING
    return {
        "protective-stop": pstop,
        "emergency-stop": estop,
        "watchdog": connected and not running and not pstop and not estop,
        "controller-unreachable": not connected,
        "attention": st.get("attention") is not None,
        "threads-down": bool(st.get("threads_down")),
    }
