"""Client of the mock controller's control API (JSON lines over TCP on host:control_port).

Used by tests and the simulation to place parts, read the world's true state, inject faults and
read the event log. Times (`t_s`, `now_s`, `since`) are the mock's `time.monotonic()`, the same
clock as `time.monotonic()` in any process on this machine.
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
from collections.abc import Sequence
from typing import Any

from schemas.errors import ArmError

DEFAULT_CONTROL_PORT = 30100


class MockControl:
    """One connection to a mock's control API; thread-safe; reconnects once on a broken link."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_CONTROL_PORT, timeout_s: float = 10.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._sock: socket.socket | None = None
        self._file: Any = None
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ plumbing

    def _connect(self) -> None:
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except OSError as e:
            raise ArmError(f"cannot reach the mock-ur control API at {self.host}:{self.port}: {e}; "
                           "is `pickcell mock-ur` running?") from None
        self._file = self._sock.makefile("rwb")

    def call(self, op: str, **args: Any) -> Any:
        """Send one request; return its result or raise ArmError with the mock's message."""
        line = (json.dumps({"op": op, "args": args}) + "\n").encode()
        with self._lock:
            for attempt in (0, 1):
                if self._sock is None:
                    self._connect()
                try:
                    self._file.write(line)
                    self._file.flush()
                    raw = self._file.readline()
                    if not raw:
                        raise ConnectionError("control API closed the connection")
                    break
                except (OSError, ConnectionError) as e:
                    self.close_locked()
                    if attempt == 1:
                        raise ArmError(f"mock-ur control API {self.host}:{self.port}: {e}") from None
        reply = json.loads(raw)
        if not reply.get("ok"):
            raise ArmError(f"mock-ur control API {op}: {reply.get('error')}")
        return reply.get("result")

    def close_locked(self) -> None:
        for obj in (self._file, self._sock):
            if obj is not None:
                with contextlib.suppress(OSError):
                    obj.close()
        self._sock = self._file = None

    def close(self) -> None:
        with self._lock:
            self.close_locked()

    def __enter__(self) -> MockControl:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ API

    def ping(self) -> dict[str, Any]:
        return self.call("ping")

    def place_part(self, part_id: str, label: str, pose: Sequence[float], width_m: float = 0.04,
                   depth_m: float | None = None, thickness_m: float = 0.02, location: str = "table",
                   look: dict[str, Any] | None = None) -> None:
        """Put a part in the world. `pose` = UR pose [x,y,z,rx,ry,rz] (base = table frame) of the
        part's top-face centre, +z out of the face; size: width along the part's x, depth along y,
        thickness below the top face. `location`: table | vise | gripper (handed to the gripper:
        its output set, the part held at `pose` relative to the TCP as it is now, e.g. a
        calibration target). `look`: how the simulated camera renders it
        (`robot.mock_ur.world.check_look`: shape, colours; a tray part of the bin cell)."""
        extra = {} if look is None else {"look": look}
        self.call("place_part", part_id=part_id, label=label, pose=[float(x) for x in pose],
                  size_m=[width_m, width_m if depth_m is None else depth_m, thickness_m], location=location, **extra)

    def set_output(self, bit: int, value: bool) -> None:
        """Set a digital output bit (0-17) as an operator would from the pendant."""
        self.call("set_output", bit=bit, value=value)

    def set_camera(self, connected: bool) -> None:
        """Plug or unplug the simulated camera that renders this world (`mock:` frame source)."""
        self.call("set_camera", connected=connected)

    def remove_part(self, part_id: str) -> None:
        self.call("remove_part", part_id=part_id)

    def world(self) -> dict[str, Any]:
        """TCP pose, q, modes, IO bits, parts (true poses, location table|gripper|vise), gripper, mill."""
        return self.call("world")

    def part(self, part_id: str) -> dict[str, Any]:
        for p in self.world()["parts"]:
            if p["part_id"] == part_id:
                return p
        raise ArmError(f"no part {part_id!r} in the mock's world")

    def inject(self, fault: str, **params: Any) -> None:
        """Inject a fault (names and parameters: robot.mock_ur.faults.FAULTS), e.g.
        `inject("drop_rtde", which="receive")`, `inject("pstop_next_move", fraction=0.3)`."""
        self.call("inject", fault=fault, params=params)

    def clear_faults(self) -> None:
        self.call("clear_faults")

    def release_estop(self) -> None:
        self.call("release_estop")

    def events(self, since: float | None = None, after_seq: int | None = None,
               types: Sequence[str] | None = None) -> list[dict[str, Any]]:
        """The event log in order: {seq, t_s, type, ...}; `since` = a monotonic time (s)."""
        return self.call("events", since=since, after_seq=after_seq, types=list(types) if types else None)

    def reset(self) -> None:
        self.call("reset")

    def set_input(self, bit: int, value: bool | None) -> None:
        """Force a digital input bit (0-17) on or off; None gives it back to the world model."""
        self.call("set_input", bit=bit, value=value)

    def set_analog_input(self, index: int, value: float) -> None:
        self.call("set_analog_input", index=index, value=value)

    def set_joints(self, q: Sequence[float]) -> None:
        """Teleport the arm (test setup); aborts any motion."""
        self.call("set_joints", q=[float(x) for x in q])

    def connections(self) -> list[dict[str, Any]]:
        """Open RTDE connections: index, kind (receive|control|io|unknown), started, sent, ..."""
        return self.call("connections")

    def stats(self) -> dict[str, Any]:
        """Control-cycle lateness percentiles (s)."""
        return self.call("stats")
