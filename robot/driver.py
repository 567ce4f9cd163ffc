"""The real arm: `ur_rtde` in a supervised child process (`python -m robot.driver`), and its client `UrDriverArm`.

Why a child process (docs/notes/rtde-protocol.md, deployment constraints): the `ur_rtde` 1.6.5 bindings hold
the GIL during blocking calls (a blocking moveL would freeze every thread of the agent, Zenoh
callbacks included), and when the control interface's RTDE link drops its reconnect loop segfaults
the process. In the child a segfault costs only the child: the agent sees the pipe close, fails the
job in flight, and the supervisor starts a new driver with back-off. Moves are asynchronous
(`moveL(..., asynchronous=True)`), polled through `getAsyncOperationProgressEx` and the receive
interface, so no call blocks for the length of a motion.

Wire between agent and child: one JSON object per line. Request `{"id": n, "op": ..., "args": {...}}`
on the child's stdin, reply `{"id": n, "ok": true, "result": ...}` or `{"id": n, "ok": false,
"error": "..."}` on a private copy of its stdout (fd 1 itself is pointed at stderr, because the C++
library prints its diagnostics to stdout). When stdin closes (the agent died, even by SIGKILL),
the child stops the arm (stopL) and exits; the controller watchdog covers a hung agent.

On every (re)connect the child sets the TCP offset (`setTcp`, so `actual_TCP_pose` is the grasp
point), the payload and the watchdog, then verifies that control really works before it reports
success: the program runs (`isProgramRunning`) and the control script answers a register round trip
(`isPoseWithinSafetyLimits` / `getInverseKinematicsHasSolution` of the actual pose). A reconnect that
"succeeds" with a dead script fails this check and is retried.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from robot.arm import ArmConnectionLost, ArmState, Readiness, checked_target
from schemas.errors import ArmError

log = logging.getLogger(__name__)

# What ur_rtde prints on stdout when it has lost a link and starts its own reconnect loop.
_LIB_LINK_MESSAGES = ("Reconnecting", "reconnecting", "Could not receive data", "Lost connection",
                      "closed the connection")
RECEIVE_STALL_S = 1.0  # a receive stream (500 Hz) whose controller clock stands still this long is a lost link
# Error texts of ur_rtde that mean the socket underneath is gone.
_LINK_ERRORS = ("Broken pipe", "End of file", "Connection reset", "Connection refused", "not connected",
                "Bad file descriptor")


# ============================================================================= child side


class _Driver:
    """Runs inside the child: owns the four ur_rtde clients."""

    def __init__(self) -> None:
        self.ctrl: Any = None
        self.rcv: Any = None
        self.io: Any = None
        self.dash: Any = None
        self.opts: dict[str, Any] = {}
        self.link_broken: str | None = None  # set by the stdout monitor (see child_main)

    def handle(self, op: str, a: dict[str, Any]) -> Any:
        fn = getattr(self, f"op_{op}", None)
        if fn is None:
            raise ValueError(f"unknown driver op {op!r}")
        if op != "connect" and self.ctrl is None:
            raise RuntimeError("not connected")
        if self.link_broken and op != "close":
            # The library noticed a dropped link and started its own reconnect (new script, TCP and
            # payload not re-applied, a known segfault): nothing more goes through this process.
            raise RuntimeError(f"not connected: RTDE link broken ({self.link_broken})")
        return fn(**a)

    # -- connection
    def op_connect(self, host: str, tcp_pose: list[float], payload_kg: float, watchdog_hz: float) -> dict:
        import dashboard_client
        import rtde_control
        import rtde_io
        import rtde_receive

        self.opts = {"tcp_pose": tcp_pose, "payload_kg": payload_kg, "watchdog_hz": watchdog_hz}
        t0 = time.monotonic()
        self.dash = dashboard_client.DashboardClient(host)
        self.dash.connect()
        log.info("dashboard connected")
        self.rcv = rtde_receive.RTDEReceiveInterface(host)
        if not self.rcv.isConnected():
            raise RuntimeError(f"RTDE receive interface to {host}:30004 did not start streaming")
        log.info("receive interface connected")
        self.io = rtde_io.RTDEIOInterface(host)
        log.info("io interface connected")
        self.ctrl = rtde_control.RTDEControlInterface(host)
        log.info("control interface connected (program running: %s)", self.ctrl.isProgramRunning())
        self._configure()
        verify = self._verify()
        verify["connect_s"] = time.monotonic() - t0
        return verify

    def _configure(self) -> None:
        o = self.opts
        if not self.ctrl.setTcp(list(o["tcp_pose"])):
            raise RuntimeError("setTcp refused by the controller")
        if not self.ctrl.setPayload(float(o["payload_kg"]), [0.0, 0.0, 0.0]):
            raise RuntimeError("setPayload refused by the controller")
        if not self.ctrl.setWatchdog(float(o["watchdog_hz"])):
            raise RuntimeError("setWatchdog refused by the controller")
        self.ctrl.kickWatchdog()

    def _verify(self) -> dict:
        """Control really works: the program runs and the script answers a register round trip."""
        if not self.ctrl.isProgramRunning():
            raise RuntimeError("control script not running after (re)connect")
        pose = list(self.rcv.getActualTCPPose())
        t0 = time.monotonic()
        answered = self.ctrl.isPoseWithinSafetyLimits(pose) or self.ctrl.getInverseKinematicsHasSolution(pose)
        rt_s = time.monotonic() - t0
        if not answered or not self.ctrl.isProgramRunning():
            raise RuntimeError("control script does not answer (register round trip failed): not moving")
        return {"round_trip_s": rt_s, "tcp_pose": pose}

    def op_restart_control(self) -> dict:
        self.ctrl.reuploadScript()
        deadline = time.monotonic() + 5.0
        while not self.ctrl.isProgramRunning():
            if time.monotonic() > deadline:
                raise RuntimeError("control script did not start after re-upload")
            time.sleep(0.01)
        self._configure()
        return self._verify()

    def op_close(self) -> None:
        self.shutdown()

    def shutdown(self, stop_arm: bool = False) -> None:
        if self.ctrl is not None:
            if stop_arm:
                try:
                    self.ctrl.stopL(1.0, False)
                except Exception as e:  # the link may already be gone; we are exiting anyway
                    log.warning("stopL on exit failed: %s", e)
            for c in (self.ctrl, self.rcv, self.io):
                try:
                    c.disconnect()
                except Exception as e:
                    log.debug("disconnect: %s", e)
            try:
                self.dash.disconnect()
            except Exception as e:
                log.debug("dashboard disconnect: %s", e)
        self.ctrl = self.rcv = self.io = self.dash = None

    # -- state and checks
    def op_state(self) -> dict:
        r, c = self.rcv, self.ctrl
        connected = bool(r.isConnected() and c.isConnected())
        bits = int(r.getSafetyStatusBits())
        prog = c.getAsyncOperationProgressEx()
        return {
            "connected": connected,
            "program_running": bool(c.isProgramRunning()),
            "tcp_pose": list(r.getActualTCPPose()),
            "q_rad": list(r.getActualQ()),
            "robot_mode": int(r.getRobotMode()),
            "safety_mode": int(r.getSafetyMode()),
            "runtime_state": int(r.getRuntimeState()),
            "safety_status_bits": bits,
            "protective_stopped": bool(r.isProtectiveStopped()),
            "emergency_stopped": bool(r.isEmergencyStopped()),
            "digital_in_bits": int(r.getActualDigitalInputBits()),
            "digital_out_bits": int(r.getActualDigitalOutputBits()),
            "async_running": bool(prog.isAsyncOperationRunning()),
            "async_op_id": int(prog.operationId()),
            "controller_time_s": float(r.getTimestamp()),
        }

    def op_check_targets(self, poses: list[list[float]]) -> list[list[bool]]:
        return [[bool(self.ctrl.isPoseWithinSafetyLimits(p)), bool(self.ctrl.getInverseKinematicsHasSolution(p))]
                for p in poses]

    def op_remote(self) -> bool:
        return bool(self.dash.isInRemoteControl())

    def op_readiness(self, poses: list[list[float]]) -> dict:
        """state + remote + check_targets in one request (the agent's last look before a motion)."""
        return {"state": self.op_state(), "remote": self.op_remote(), "targets": self.op_check_targets(poses)}

    # -- commands
    def op_move_l(self, pose: list[float], speed_mps: float, accel_mps2: float) -> bool:
        if not self.ctrl.moveL(pose, speed_mps, accel_mps2, True):
            raise RuntimeError("moveL refused by the controller (protective stop, script not running, or busy)")
        return True

    def op_move_j_ik(self, pose: list[float], speed_radps: float, accel_radps2: float) -> bool:
        if not self.ctrl.moveJ_IK(pose, speed_radps, accel_radps2, True):
            raise RuntimeError("moveJ_IK refused by the controller (protective stop, script not running, or busy)")
        return True

    def op_stop_l(self, decel_mps2: float) -> None:
        self.ctrl.stopL(decel_mps2, False)

    def op_set_do(self, bit: int, value: bool) -> None:
        if 0 <= bit <= 7:
            self.io.setStandardDigitalOut(bit, value)
        elif 8 <= bit <= 15:
            self.io.setConfigurableDigitalOut(bit - 8, value)
        elif 16 <= bit <= 17:
            self.io.setToolDigitalOut(bit - 16, value)
        else:
            raise ValueError(f"digital output bit {bit} is not 0-17")

    def op_kick(self) -> None:
        self.ctrl.kickWatchdog()

    def op_unlock(self) -> None:
        self.dash.closeSafetyPopup()
        self.dash.unlockProtectiveStop()


def child_main() -> int:
    """`python -m robot.driver`: serve JSON-line requests on stdin until it closes."""
    proto = os.fdopen(os.dup(1), "w", buffering=1, encoding="utf-8")
    # The C++ library prints to fd 1: keep the protocol channel clean, and watch what it prints,
    # because its messages are the only sign of its silent reconnect after a dropped link.
    r_fd, w_fd = os.pipe()
    os.dup2(w_fd, 1)
    os.close(w_fd)
    sys.stdout = sys.stderr
    logging.basicConfig(level=os.environ.get("PICKCELL_DRIVER_LOG", "WARNING"), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s robot.driver[child]: %(message)s")
    drv = _Driver()

    def monitor() -> None:
        with os.fdopen(r_fd, "r", encoding="utf-8", errors="replace") as lib_out:
            for text in lib_out:
                sys.stderr.write(text)
                if drv.link_broken is None and any(sig in text for sig in _LIB_LINK_MESSAGES):
                    drv.link_broken = text.strip()
                    log.warning("ur_rtde reports a broken link: %s", drv.link_broken)

    threading.Thread(target=monitor, name="ur_rtde-stdout", daemon=True).start()
    while True:
        line = sys.stdin.readline()
        if not line:  # the agent is gone (exit, crash, SIGKILL): stop the arm and leave
            log.warning("agent pipe closed: stopping the arm and exiting")
            drv.shutdown(stop_arm=True)
            return 0
        try:
            req = json.loads(line)
            rid = req["id"]
        except (ValueError, KeyError, TypeError) as e:
            log.error("bad request line %r: %s", line[:200], e)
            continue
        try:
            reply = {"id": rid, "ok": True, "result": drv.handle(req["op"], req.get("args") or {})}
        except Exception as e:  # every failure goes back to the agent as an error reply
            reply = {"id": rid, "ok": False, "error": f"{type(e).__name__}: {e}"}
        proto.write(json.dumps(reply) + "\n")
        if req["op"] == "close":
            return 0


# ============================================================================= agent side


class UrDriverArm:
    """`Arm` over the driver child process. Thread-safe: calls are serialised on one pipe."""

    def __init__(self, cfg: Any, *, python: str = sys.executable) -> None:
        self.cfg = cfg
        self._python = python
        self._proc: subprocess.Popen | None = None
        self._replies: queue.Queue[dict | None] = queue.Queue()
        self._lock = threading.RLock()
        self._next_id = 0
        self._connected = False
        self._generation = 0
        self.restarts = 0
        self.last_connect: dict | None = None
        self._controller_clock: tuple[float, float] | None = None  # (controller time, our monotonic time)

    # -- lifecycle
    @property
    def generation(self) -> int:
        return self._generation

    @property
    def connected(self) -> bool:
        return self._connected and self._proc is not None and self._proc.poll() is None

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def ensure_connected(self) -> bool:
        with self._lock:
            if self.connected:
                return True
            self._kill()
            rc = self.cfg.robot
            try:
                tcp_pose = checked_target("connect", rc.tcp_offset_pose, pose_name="tcp_offset_pose",
                                          payload_kg=rc.payload_kg, watchdog_min_hz=rc.watchdog_min_hz)
                self._spawn()
                self.last_connect = self._call("connect", {
                    "host": rc.host, "tcp_pose": tcp_pose, "payload_kg": rc.payload_kg,
                    "watchdog_hz": rc.watchdog_min_hz,
                }, timeout_s=rc.driver_call_timeout_s + 10.0, require_connected=False)
            except ArmError as e:
                log.warning("driver connect to %s failed: %s", rc.host, e)
                self._kill()
                return False
            self._connected = True
            self._generation += 1
            self.restarts += 1
            log.info("driver pid %d connected to %s in %.2f s (register round trip %.1f ms)", self._proc.pid,
                     rc.host, self.last_connect["connect_s"], 1e3 * self.last_connect["round_trip_s"])
            return True

    def _spawn(self) -> None:
        env = dict(os.environ)
        env.setdefault("PICKCELL_DRIVER_LOG", logging.getLevelName(min(logging.getLogger().level or 30, 30)))
        self._proc = subprocess.Popen([self._python, "-m", "robot.driver"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=None, env=env, bufsize=0)
        self._replies = replies = queue.Queue()
        out = self._proc.stdout

        def read() -> None:
            try:
                for raw in out:  # type: ignore[union-attr]
                    try:
                        replies.put(json.loads(raw))
                    except ValueError:
                        log.debug("driver: non-protocol line %r", raw[:200])
            except (OSError, ValueError):  # the pipe was closed under us by _kill(): same as EOF
                pass
            replies.put(None)  # EOF: the child exited or crashed

        threading.Thread(target=read, name="driver-reader", daemon=True).start()

    def _kill(self) -> None:
        self._connected = False
        self._controller_clock = None
        p, self._proc = self._proc, None
        if p is None:
            return
        if p.poll() is None:
            p.kill()  # a dead RTDE link can make a polite disconnect hang (P without reply)
        try:
            p.wait(5.0)
        except subprocess.TimeoutExpired:
            log.error("driver pid %d did not exit after SIGKILL", p.pid)
        for f in (p.stdin, p.stdout):
            try:
                if f is not None:
                    f.close()
            except OSError:
                pass
        if p.returncode not in (0, -9, None):
            log.warning("driver pid %d had exited with code %s", p.pid, p.returncode)

    def _lost(self, why: str) -> ArmConnectionLost:
        code = self._proc.poll() if self._proc is not None else None
        self._kill()
        return ArmConnectionLost(f"{why}" + (f" (driver exit code {code})" if code is not None else ""))

    def _call(self, op: str, args: dict | None = None, *, timeout_s: float | None = None,
              require_connected: bool = True) -> Any:
        with self._lock:
            if self._proc is None or self._proc.poll() is not None or (require_connected and not self._connected):
                raise self._lost("controller not connected")
            self._next_id += 1
            rid = self._next_id
            try:
                self._proc.stdin.write((json.dumps({"id": rid, "op": op, "args": args or {}}) + "\n").encode())  # type: ignore[union-attr]
            except (BrokenPipeError, OSError):
                raise self._lost("driver process gone") from None
            deadline = time.monotonic() + (timeout_s or self.cfg.robot.driver_call_timeout_s)
            while True:
                left = deadline - time.monotonic()
                try:
                    msg = self._replies.get(timeout=max(left, 0.0))
                except queue.Empty:
                    raise self._lost(f"driver did not answer {op} within {timeout_s or self.cfg.robot.driver_call_timeout_s:.1f} s") from None
                if msg is None:
                    raise self._lost(f"driver process died during {op}")
                if msg.get("id") != rid:
                    continue
                if not msg.get("ok"):
                    err = str(msg.get("error"))
                    if any(sig in err for sig in _LINK_ERRORS):
                        # ur_rtde's own reconnect after a dropped link is not to be trusted (it has
                        # left the control interface writing into a dead socket, or segfaulted):
                        # replace the whole driver process instead.
                        raise self._lost(f"{op}: RTDE link broken ({err})")
                    raise ArmError(f"{op}: {err}")
                return msg.get("result")

    def close(self) -> None:
        with self._lock:
            if self._proc is not None and self._proc.poll() is None and self._connected:
                try:
                    self._call("close", timeout_s=3.0)
                except ArmError as e:
                    log.debug("driver close: %s", e)
            self._kill()

    # -- Arm
    def _fresh(self, d: dict) -> ArmState:
        """An ArmState from the child's reading, or the lost link it shows: disconnected, or a receive
        stream whose controller clock stopped (a link dropped under ur_rtde's feet, not noticed yet)."""
        now = time.monotonic()
        controller_time_s = d.pop("controller_time_s", None)
        st = ArmState.from_dict({**d, "stamp_s": now})
        if not st.connected:
            # The link is gone but the child survived (receive side): restart it rather than limp on.
            raise self._lost("RTDE link lost")
        if controller_time_s is not None:
            last = self._controller_clock
            if last is None or controller_time_s != last[0]:
                self._controller_clock = (controller_time_s, now)
            elif now - last[1] > RECEIVE_STALL_S:
                raise self._lost(f"RTDE link lost: the receive stream stalled (no new data for {now - last[1]:.1f} s)")
        return st

    def state(self) -> ArmState:
        return self._fresh(self._call("state"))

    # Every op that carries a pose, speed or acceleration checks it (`checked_target`) before
    # anything is written to the child: a NaN never reaches ur_rtde or the controller.
    def check_targets(self, poses: Sequence[Sequence[float]]) -> list[tuple[bool, bool]]:
        checked = [checked_target("check_targets", p, pose_name=f"poses[{i}]") for i, p in enumerate(poses)]
        res = self._call("check_targets", {"poses": checked})
        return [(bool(a), bool(b)) for a, b in res]

    def in_remote_control(self) -> bool:
        return bool(self._call("remote"))

    def readiness(self, poses: Sequence[Sequence[float]] = ()) -> Readiness:
        checked = [checked_target("readiness", p, pose_name=f"poses[{i}]") for i, p in enumerate(poses)]
        res = self._call("readiness", {"poses": checked})
        st = self._fresh(res["state"])
        return Readiness(state=st, remote=bool(res["remote"]),
                         targets=tuple((bool(a), bool(b)) for a, b in res["targets"]))

    def move_linear(self, pose: Sequence[float], speed_mps: float, accel_mps2: float) -> None:
        target = checked_target("move_linear", pose, speed_mps=speed_mps, accel_mps2=accel_mps2)
        self._call("move_l", {"pose": target, "speed_mps": float(speed_mps), "accel_mps2": float(accel_mps2)})

    def move_joint_to_pose(self, pose: Sequence[float], speed_radps: float, accel_radps2: float) -> None:
        target = checked_target("move_joint_to_pose", pose, speed_radps=speed_radps, accel_radps2=accel_radps2)
        self._call("move_j_ik", {"pose": target, "speed_radps": float(speed_radps),
                                 "accel_radps2": float(accel_radps2)})

    def stop_linear(self, decel_mps2: float) -> None:
        checked_target("stop_linear", decel_mps2=decel_mps2)
        self._call("stop_l", {"decel_mps2": float(decel_mps2)})

    def set_output(self, bit: int, value: bool) -> None:
        self._call("set_do", {"bit": bit, "value": bool(value)})

    def kick(self) -> None:
        self._call("kick")

    def unlock_protective_stop(self) -> None:
        self._call("unlock")

    def restart_control(self) -> None:
        self._call("restart_control", timeout_s=self.cfg.robot.driver_call_timeout_s + 10.0)


class WatchdogKicker:
    """Kick the controller watchdog from a thread while a short-lived tool drives the arm
    (the robot agent's supervisor does this itself). A context manager."""

    def __init__(self, arm: UrDriverArm, min_hz: float) -> None:
        self._arm = arm
        self._period_s = 1.0 / (3.0 * min_hz)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="watchdog-kicker", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            try:
                self._arm.kick()
            except ArmError as e:
                log.warning("watchdog kick failed: %s", e)

    def __enter__(self) -> WatchdogKicker:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)


if __name__ == "__main__":
    sys.exit(child_main())
