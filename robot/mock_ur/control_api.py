"""The mock's control API operations (JSON lines on `control_port`; client:
`robot.mock_ur.control.MockControl`): a registry from op name to handler.

A handler gets the server and the request's `args` and returns the JSON-able result; a
ValueError, KeyError or TypeError becomes an `{"ok": false, "error": ...}` reply. Every op but
`connections` runs under the controller's lock.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from schemas.stats import percentile

if TYPE_CHECKING:
    from robot.mock_ur.server import MockServer

Args = dict[str, Any]
Handler = Callable[["MockServer", Args], Any]


@dataclass(frozen=True)
class _Op:
    handler: Handler
    locked: bool  # run under the controller's lock


_OPS: dict[str, _Op] = {}


def _op(name: str, locked: bool = True) -> Callable[[Handler], Handler]:
    def register(fn: Handler) -> Handler:
        _OPS[name] = _Op(fn, locked)
        return fn
    return register


def call(server: MockServer, op: str, args: Args) -> Any:
    """Run one request; ValueError for an unknown op."""
    entry = _OPS.get(op)
    if entry is None:
        raise ValueError(f"unknown op {op!r}")
    if not entry.locked:
        return entry.handler(server, args)
    with server.ctl.lock:
        return entry.handler(server, args)


# ---------------------------------------------------------------------- views


@_op("connections", locked=False)
def _connections(server: MockServer, args: Args) -> Any:
    return server.connections()


@_op("ping")
def _ping(server: MockServer, args: Args) -> Any:
    return {"host": server.host, "now_s": time.monotonic()}


@_op("world")
def _world(server: MockServer, args: Args) -> Any:
    st = server.ctl.world_state()
    st["connections"] = server.connections()
    return st


@_op("events")
def _events(server: MockServer, args: Args) -> Any:
    return server.ctl.events.since(args.get("since"), args.get("after_seq"), args.get("types"))


@_op("stats")
def _stats(server: MockServer, args: Args) -> Any:
    late = list(server.ctl.tick_late_s)
    n = len(late)
    return {"ticks": n, "late_p50_s": percentile(late, 50) if n else None,
            "late_p99_s": percentile(late, 99) if n else None, "late_max_s": max(late) if n else None}


# ---------------------------------------------------------------------- the world


@_op("place_part")
def _place_part(server: MockServer, args: Args) -> Any:
    ctl = server.ctl
    size = args.get("size_m") or (args.get("width_m", 0.04), args.get("depth_m", args.get("width_m", 0.04)),
                                  args.get("thickness_m", 0.02))
    pose = [float(x) for x in args["pose"]]
    if len(pose) != 6:
        raise ValueError(f"pose needs 6 values [x,y,z,rx,ry,rz], got {len(pose)}")
    ctl.world.T_base_tcp = ctl.arm.T_base_tcp  # the TCP as it is now (a part handed to the gripper)
    location = str(args.get("location", "table"))
    ctl.world.place_part(str(args["part_id"]), str(args.get("label", "")), pose,
                         tuple(float(s) for s in size), location, look=args.get("look"))
    if location == "gripper":
        # handed to the gripper = the gripper closed on it, in the same control cycle
        # (the world follows the output's level: a low output would drop it at once)
        ctl.io.set_output(ctl.world.gripper_cfg.close_output_bit, True)
    return None


@_op("remove_part")
def _remove_part(server: MockServer, args: Args) -> Any:
    server.ctl.world.remove_part(str(args["part_id"]))
    return None


@_op("set_camera")
def _set_camera(server: MockServer, args: Args) -> Any:
    ctl = server.ctl
    ctl.camera_connected = bool(args["connected"])
    ctl.emit("camera", connected=ctl.camera_connected)
    return None


# ---------------------------------------------------------------------- IO and the arm


@_op("set_output")
def _set_output(server: MockServer, args: Args) -> Any:
    ctl = server.ctl
    bit = int(args["bit"])
    ctl.io.check_bit(bit, "output")
    ctl.io.set_output(bit, args["value"])
    ctl.emit("operator_output", bit=bit, value=bool(args["value"]))
    return None


@_op("set_input")
def _set_input(server: MockServer, args: Args) -> Any:
    server.ctl.io.force_input(int(args["bit"]), args.get("value"))
    return None


@_op("set_analog_input")
def _set_analog_input(server: MockServer, args: Args) -> Any:
    i = int(args["index"])
    if i not in (0, 1):
        raise ValueError(f"analog input index must be 0 or 1, got {i}")
    server.ctl.io.analog_in[i] = float(args["value"])
    return None


@_op("set_joints")
def _set_joints(server: MockServer, args: Args) -> Any:
    server.ctl.set_joints([float(x) for x in args["q"]])
    return None


# ---------------------------------------------------------------------- faults and resets


@_op("inject")
def _inject(server: MockServer, args: Args) -> Any:
    server.ctl.faults.inject_named(str(args["fault"]), dict(args.get("params") or {}))
    return None


@_op("clear_faults")
def _clear_faults(server: MockServer, args: Args) -> Any:
    server.ctl.faults.clear()
    return None


@_op("release_estop")
def _release_estop(server: MockServer, args: Args) -> Any:
    server.ctl.safety.release_estop()
    return None


@_op("reset")
def _reset(server: MockServer, args: Args) -> Any:
    server.ctl.reset()
    return None
