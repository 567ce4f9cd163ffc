"""Dashboard server commands (port 29999): one line in, one line out, in the controller's formats
(docs/notes/rtde-protocol.md, dashboard)."""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from dataclasses import dataclass

from robot.mock_ur.controller import Controller
from robot.mock_ur.program import RuntimeState
from robot.mock_ur.safety import SafetyMode

log = logging.getLogger(__name__)

WELCOME = "Connected: Universal Robots Dashboard Server"
MAX_LINE = 1024
_PRINTABLE = re.compile(r"^[\x20-\x7e\t]*$")


class DashboardError(Exception):
    """Malformed dashboard input: the connection is closed."""


def check_line(raw: bytes) -> str:
    """Decode one request line; DashboardError for binary garbage or an over-long line."""
    if len(raw) > MAX_LINE:
        raise DashboardError(f"line of {len(raw)} bytes (max {MAX_LINE})")
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise DashboardError("non-ASCII bytes") from None
    text = text.rstrip("\r")
    if not _PRINTABLE.match(text):
        raise DashboardError("control characters in the line")
    return text.strip()


# A command's handler: (controller, the request line as sent, stripped) -> the reply line.
Handler = Callable[[Controller, str], str]


@dataclass(frozen=True)
class _Command:
    handler: Handler
    closes: bool  # close the connection after the reply


_EXACT: dict[str, _Command] = {}  # the lower-cased line -> its command
_PREFIX: dict[str, _Command] = {}  # lower-cased prefix -> a command taking an argument


def _command(*lines: str, prefix: bool = False, closes: bool = False) -> Callable[[Handler], Handler]:
    """Register a handler for lines equal to (or, with `prefix`, starting with) one of `lines`,
    compared lower-cased."""
    def register(fn: Handler) -> Handler:
        for line in lines:
            if prefix:
                _PREFIX[line] = _Command(fn, closes)
            else:
                _EXACT[line] = _Command(fn, closes)
        return fn
    return register


def polyscope_version(ctl: Controller) -> str:
    return f"URSoftware {ctl.mock.controller_version} (Nov 26 2021)"


def handle(ctl: Controller, line: str) -> tuple[str, bool]:
    """Answer one command; returns (reply, close the connection afterwards)."""
    cmd = line.strip()
    low = cmd.lower()
    command = _EXACT.get(low)
    if command is None:
        # the longest prefix wins ("load installation x" is not "load <program>")
        prefix = max((p for p in _PREFIX if low.startswith(p)), key=len, default=None)
        command = _PREFIX[prefix] if prefix is not None else None
    if command is None:
        return f"could not understand: '{cmd}'", False
    return command.handler(ctl, cmd), command.closes


def _reply(text: str) -> Handler:
    """A command answered with a fixed line and no effect."""
    return lambda ctl, cmd: text


_FIXED_REPLIES = {
    "get robot model": "UR5e",
    "is in remote control": "true",
    "close popup": "closing popup",
    "close safety popup": "closing safety popup",
    "get operational mode": "NONE",
    "clear operational mode": "No longer controlling the operational mode. Current operational mode: 'NONE'.",
    "shutdown": "Shutting down",
}
for _line, _text in _FIXED_REPLIES.items():
    _command(_line)(_reply(_text))
_command("popup ", prefix=True)(_reply("showing popup"))
_command("addtolog ", prefix=True)(_reply("Added log message"))
_command("quit", closes=True)(_reply("Disconnected"))


# ---------------------------------------------------------------------- versions and state


@_command("polyscopeversion")
def _polyscope_version(ctl: Controller, cmd: str) -> str:
    return polyscope_version(ctl)


@_command("version")
def _version(ctl: Controller, cmd: str) -> str:
    return ctl.mock.controller_version


@_command("get serial number")
def _serial_number(ctl: Controller, cmd: str) -> str:
    return ctl.mock.serial_number


@_command("robotmode")
def _robot_mode(ctl: Controller, cmd: str) -> str:
    return f"Robotmode: {ctl.safety.robot_mode.name}"


@_command("safetymode")
def _safety_mode(ctl: Controller, cmd: str) -> str:
    return f"Safetymode: {ctl.safety.safety_mode.name}"


@_command("safetystatus")
def _safety_status(ctl: Controller, cmd: str) -> str:
    return f"Safetystatus: {ctl.safety.safety_mode.name}"


@_command("programstate")
def _program_state(ctl: Controller, cmd: str) -> str:
    return f"{ctl.runtime_state.name} {ctl.loaded_program}"


@_command("running")
def _running(ctl: Controller, cmd: str) -> str:
    return f"Program running: {'true' if ctl.runtime_state == RuntimeState.PLAYING else 'false'}"


@_command("isprogramsaved")
def _program_saved(ctl: Controller, cmd: str) -> str:
    return f"true {ctl.loaded_program}"


# ---------------------------------------------------------------------- programs


@_command("get loaded program")
def _loaded_program(ctl: Controller, cmd: str) -> str:
    program = ctl.loaded_program
    return f"Loaded program: {program}" if program != "<unnamed>" else "No program loaded"


@_command("load installation ", prefix=True)
def _load_installation(ctl: Controller, cmd: str) -> str:
    return f"Loading installation: {cmd[18:].strip()}"


@_command("load ", prefix=True)
def _load(ctl: Controller, cmd: str) -> str:
    ctl.loaded_program = cmd[5:].strip()
    return f"Loading program: {ctl.loaded_program}"


@_command("play")
def _play(ctl: Controller, cmd: str) -> str:
    return "Starting program" if ctl.play() else "Failed to execute: play"


@_command("pause")
def _pause(ctl: Controller, cmd: str) -> str:
    return "Pausing program" if ctl.pause() else "Failed to execute: pause"


@_command("stop")
def _stop(ctl: Controller, cmd: str) -> str:
    ctl.stop_program("dashboard stop")
    return "Stopped"


# ---------------------------------------------------------------------- power and safety


@_command("power on")
def _power_on(ctl: Controller, cmd: str) -> str:
    ctl.safety.power_on()
    return "Powering on"


@_command("power off")
def _power_off(ctl: Controller, cmd: str) -> str:
    ctl.stop_program("power off")
    ctl.safety.power_off()
    return "Powering off"


@_command("brake release")
def _brake_release(ctl: Controller, cmd: str) -> str:
    ctl.safety.brake_release()
    return "Brake releasing"


@_command("unlock protective stop")
def _unlock_protective_stop(ctl: Controller, cmd: str) -> str:
    return ctl.unlock_protective_stop()


@_command("restart safety")
def _restart_safety(ctl: Controller, cmd: str) -> str:
    ctl.stop_program("restart safety")
    if ctl.safety.safety_mode == SafetyMode.PROTECTIVE_STOP:
        ctl.unlock_protective_stop()
    ctl.safety.power_off(via="restart safety")
    return "Restarting safety"
