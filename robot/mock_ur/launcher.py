"""Start `pickcell mock-ur` as a child process and wait until it serves (tests, `pickcell sim`).

The mock must run in its own process: ur_rtde's bindings hold the GIL during blocking calls.

    with MockUR("127.0.0.2") as mock:
        mock.control.place_part("p1", "cube", [0.35, 0.0, 0.02, 0, 0, 0])
        ...  # RTDEControlInterface(mock.host) ...

Disconnect every RTDEControlInterface before the mock stops: a 1.6.5 control client whose link
dies starts a reconnect loop that has crashed its process (see tests/robot/test_mock_faults.py).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO

from robot.mock_ur.control import DEFAULT_CONTROL_PORT, MockControl
from schemas.errors import ArmError
from schemas.procs import port_open, stop_process

PORTS = (29999, 30001, 30002, 30003, 30004)


class MockUR:
    """A `pickcell mock-ur` child process on `host` (127.0.0.x); a context manager."""

    def __init__(self, host: str = "127.0.0.1", config_path: str | Path | None = None,
                 faults: str | None = None, control_port: int = DEFAULT_CONTROL_PORT,
                 startup_timeout_s: float = 20.0, verbose: bool = False,
                 python: str | None = None) -> None:
        self.host, self.config_path, self.faults = host, config_path, faults
        self.control_port, self.startup_timeout_s, self.verbose = control_port, startup_timeout_s, verbose
        self.python = python or sys.executable
        self.proc: subprocess.Popen[bytes] | None = None
        self._stderr: IO[bytes] | None = None
        self.control = MockControl(host, control_port)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def command(self) -> list[str]:
        cmd = [self.python, "-m", "agent.cell.cli"]
        if self.verbose:
            cmd.append("-v")
        cmd += ["mock-ur", "--host", self.host, "--control-port", str(self.control_port)]
        if self.config_path is not None:
            cmd += ["--config", str(self.config_path)]
        if self.faults:
            cmd += ["--faults", self.faults]
        return cmd

    def stderr_text(self) -> str:
        if self._stderr is None:
            return ""
        self._stderr.flush()
        self._stderr.seek(0)
        return self._stderr.read().decode(errors="replace")

    def start(self) -> MockUR:
        if self.proc is not None:
            return self
        if port_open(self.host, 30004) or port_open(self.host, self.control_port):
            raise ArmError(f"{self.host} already serves RTDE or the control port: another mock-ur is running "
                           "there; use another 127.0.0.x")
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 - lives as long as the child
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(self.command(), stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=self._stderr, env=env)
        deadline = time.monotonic() + self.startup_timeout_s
        while True:
            if self.proc.poll() is not None:
                err, code = self.stderr_text(), self.proc.returncode
                self._cleanup()
                raise ArmError(f"mock-ur on {self.host} exited with {code} at start:\n{err.strip()}")
            try:
                self.control.ping()
                if all(port_open(self.host, p) for p in PORTS):
                    return self
            except ArmError:
                pass
            if time.monotonic() > deadline:
                err = self.stderr_text()
                self.stop()
                raise ArmError(f"mock-ur on {self.host} did not answer within {self.startup_timeout_s} s; "
                               f"its stderr:\n{err.strip()}")
            time.sleep(0.05)

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, then SIGKILL after `timeout_s`; returns the exit code."""
        self.control.close()
        if self.proc is None:
            return None
        code = stop_process(self.proc, timeout_s)
        self._cleanup()
        return code

    def _cleanup(self) -> None:
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None
        self.proc = None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def __enter__(self) -> MockUR:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
