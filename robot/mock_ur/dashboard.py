"""Dashboard server commands (port 29999): one line in, one line out, in the controller's formats
(../shared/docs/rtde-mock-protocol.md section 8)."""

from __future__ import annotations

import logging
import re

from robot.mock_ur import controller as C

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


def polyscope_version(ctl: C.Controller) -> str:
    return f"URSoftware {ctl.mock.controller_version} (Nov 26 2021)"


def handle(ctl: C.Controller, line: str) -> tuple[str, bool]:
    """Answer one command; returns (reply, close the connection afterwards)."""
    cmd = line.strip()
    low = cmd.lower()
    program = ctl.loaded_program
    if low == "polyscopeversion":
        return polyscope_version(ctl), False
    if low == "version":
        return ctl.mock.controller_version, False
    if low == "get serial number":
        return ctl.mock.serial_number, False
    if low == "get robot model":
        return "UR5e", False
    if low == "robotmode":
        return f"Robotmode: {C.ROBOT_MODES[ctl.robot_mode]}", False
    if low == "safetymode":
        return f"Safetymode: {C.SAFETY_MODES[ctl.safety_mode]}", False
    if low == "safetystatus":
        return f"Safetystatus: {C.SAFETY_MODES[ctl.safety_mode]}", False
    if low == "programstate":
        return f"{C.RUNTIME_NAMES[ctl.runtime_state]} {program}", False
    if low == "running":
        return f"Program running: {'true' if ctl.runtime_state == C.PLAYING else 'false'}", False
    if low == "is in remote control":
        return "true", False
    if low == "isprogramsaved":
        return f"true {program}", False
    if low == "get loaded program":
        return (f"Loaded program: {program}" if program != "<unnamed>" else "No program loaded"), False
    if low.startswith("load installation "):
        return f"Loading installation: {cmd[18:].strip()}", False
    if low.startswith("load "):
        ctl.loaded_program = cmd[5:].strip()
        return f"Loading program: {ctl.loaded_program}", False
    if low == "play":
        return ("Starting program" if ctl.play() else "Failed to execute: play"), False
    if low == "pause":
        return ("Pausing program" if ctl.pause() else "Failed to execute: pause"), False
    if low == "stop":
        ctl.stop_program("dashboard stop")
        return "Stopped", False
    if low == "power on":
        if ctl.robot_mode == C.POWER_OFF and ctl.safety_mode == C.NORMAL:
            ctl.robot_mode = C.IDLE
            ctl.emit("robot_mode", mode="IDLE")
        return "Powering on", False
    if low == "power off":
        ctl.stop_program("power off")
        ctl.robot_mode = C.POWER_OFF
        ctl.emit("robot_mode", mode="POWER_OFF")
        return "Powering off", False
    if low == "brake release":
        if ctl.robot_mode in (C.IDLE, 4):
            ctl.robot_mode = C.RUNNING
            ctl.emit("robot_mode", mode="RUNNING")
        return "Brake releasing", False
    if low == "unlock protective stop":
        return ctl.unlock_protective_stop(), False
    if low == "close popup":
        return "closing popup", False
    if low == "close safety popup":
        return "closing safety popup", False
    if low == "restart safety":
        ctl.stop_program("restart safety")
        if ctl.safety_mode == C.PROTECTIVE_STOP:
            ctl.unlock_protective_stop()
        ctl.robot_mode = C.POWER_OFF
        ctl.emit("robot_mode", mode="POWER_OFF", via="restart safety")
        return "Restarting safety", False
    if low.startswith("popup "):
        return "showing popup", False
    if low.startswith("addtolog "):
        return "Added log message", False
    if low == "get operational mode":
        return "NONE", False
    if low == "clear operational mode":
        return "No longer controlling the operational mode. Current operational mode: 'NONE'.", False
    if low == "shutdown":
        return "Shutting down", False
    if low == "quit":
        return "Disconnected", True
    return f"could not understand: '{cmd}'", False
