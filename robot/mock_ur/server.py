"""`pickcell mock-ur`: the mock UR e-Series controller's sockets on one loopback address.

Ports: 29999 dashboard, 30001/30002/30003 script ports, 30004 RTDE, and `control_port` for the
mock's own JSON-lines control API (world, faults, events). One thread per connection; one
control-cycle thread runs the controller at `[mock] tick_hz`, packs each output recipe once per
cycle (precompiled struct) and sends it to every started RTDE client without blocking.
Malformed input on any port is logged and closes that connection only.
"""

from __future__ import annotations

import contextlib
import errno
import faulthandler
import json
import logging
import signal
import socket
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from robot.mock_ur import control_api
from robot.mock_ur import dashboard as D
from robot.mock_ur import rtde as R
from robot.mock_ur.controller import Controller
from robot.mock_ur.faults import Fault, parse_faults
from schemas.config import CellConfig, load_config
from schemas.errors import ConfigError, PickcellError

log = logging.getLogger(__name__)

DASHBOARD_PORT = 29999
SCRIPT_PORTS = (30001, 30002, 30003)
RTDE_PORT = 30004
MAX_PROGRAM_BYTES = 2_000_000


def _quickack(sock: socket.socket) -> None:
    # Re-armed before every receive: otherwise delayed ACKs and the client's Nagle stall
    # consecutive small IO writes by ~40 ms (protocol doc section 3.2).
    with contextlib.suppress(OSError, AttributeError):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)


class RtdeConn:
    """One RTDE client connection: its recipes and its non-blocking outgoing stream."""

    def __init__(self, server: MockServer, sock: socket.socket, index: int, peer: Any) -> None:
        self.server, self.sock, self.index, self.peer = server, sock, index, peer
        self.send_lock = threading.Lock()
        self.pending = b""
        self.output: R.OutputRecipe | None = None
        self.started = False
        self.div = 1
        self.count = 0
        self.inputs: dict[int, R.InputRecipe] = {}
        self.kind = "unknown"
        self.closed = False
        self.sent = 0
        self.skipped = 0

    # -- sending
    def send(self, data: bytes) -> None:
        """A reply: blocking, after whatever stream bytes are pending."""
        with self.send_lock:
            if self.pending:
                self.sock.sendall(self.pending)
                self.pending = b""
            self.sock.sendall(data)

    def send_package(self, data: bytes) -> None:
        """A data package from the control cycle: never blocks; skipped while the socket is full."""
        if not self.send_lock.acquire(blocking=False):
            self.skipped += 1
            return
        try:
            if self.pending:
                n = self.sock.send(self.pending, socket.MSG_DONTWAIT)
                self.pending = self.pending[n:]
                if self.pending:
                    self.skipped += 1
                    return
            n = self.sock.send(data, socket.MSG_DONTWAIT)
            if n < len(data):
                self.pending = data[n:]
            self.sent += 1
        except BlockingIOError:
            self.skipped += 1
        except OSError as e:
            log.info("rtde #%d: send failed (%s), closing", self.index, e)
            self.close()
        finally:
            self.send_lock.release()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.started = False
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            self.sock.close()
        self.server.forget(self)

    # -- receiving
    def run(self) -> None:
        reader = R.FrameReader()
        ctl = self.server.ctl
        try:
            while not self.closed:
                _quickack(self.sock)
                data = self.sock.recv(65536)
                if not data:
                    break
                while ctl.faults.stalled(self.kind) and not self.closed:
                    time.sleep(0.01)
                for mtype, payload in reader.feed(data):
                    self.handle(mtype, payload)
        except R.ProtocolError as e:
            log.warning("rtde #%d %s: malformed input (%s), closing this connection", self.index, self.peer, e)
            self.server.ctl_emit("malformed", port=RTDE_PORT, conn=self.index, reason=str(e))
        except OSError as e:
            if not self.closed:
                log.info("rtde #%d: %s", self.index, e)
        finally:
            self.close()

    def _classify(self) -> None:
        names = {n for r in self.inputs.values() for n in r.names}
        if names & {"input_int_register_0", "input_int_register_24"}:
            self.kind = "control"
        elif names:
            self.kind = "io"
        elif self.output is not None:
            self.kind = "receive"

    def handle(self, mtype: int, payload: bytes) -> None:
        handler = self._HANDLERS.get(mtype)
        if handler is not None:  # TEXT_MESSAGE from a client: ignored
            handler(self, payload)

    def _protocol_version(self, payload: bytes) -> None:
        if len(payload) != 2:
            raise R.ProtocolError(f"protocol version request of {len(payload)} bytes")
        self.send(R.frame(R.REQUEST_PROTOCOL_VERSION, b"\x01"))

    def _controller_version(self, payload: bytes) -> None:
        if payload:
            raise R.ProtocolError("controller version request with a payload")
        version = R.version_tuple(self.server.ctl.mock.controller_version)
        self.send(R.frame(R.GET_URCONTROL_VERSION, struct.pack(">IIII", *version)))

    def _setup_outputs(self, payload: bytes) -> None:
        ctl = self.server.ctl
        mtype = R.CONTROL_PACKAGE_SETUP_OUTPUTS
        if len(payload) < 9:
            raise R.ProtocolError("output setup without frequency and names")
        (freq,) = struct.unpack_from(">d", payload)
        names = R.split_names(payload[8:])
        types = [R.output_type(n) or "NOT_FOUND" for n in names]
        if not freq > 0 or freq != freq or freq == float("inf"):
            self.send(R.frame(mtype, b"\x00" + ",".join(types).encode()))
            raise R.ProtocolError(f"output frequency {freq}")
        if "NOT_FOUND" in types:
            self.send(R.frame(mtype, b"\x00" + ",".join(types).encode()))
            bad = [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"]
            raise R.ProtocolError(f"output recipe with unknown variables {bad}")
        if freq > ctl.mock.tick_hz:
            log.warning("rtde #%d asked for %.1f Hz; streaming at %.1f Hz", self.index, freq, ctl.mock.tick_hz)
        with ctl.lock:
            self.output = R.OutputRecipe.compile(names, min(freq, ctl.mock.tick_hz))
            self.div = max(1, round(ctl.mock.tick_hz / min(freq, ctl.mock.tick_hz)))
            self._classify()
        log.info("rtde #%d: output recipe of %d variables at %.1f Hz", self.index, len(names), freq)
        self.send(R.frame(mtype, b"\x01" + ",".join(types).encode()))

    def _setup_inputs(self, payload: bytes) -> None:
        mtype = R.CONTROL_PACKAGE_SETUP_INPUTS
        names = R.split_names(payload)
        types = [R.input_type(n) or "NOT_FOUND" for n in names]
        if "NOT_FOUND" in types:
            self.send(R.frame(mtype, b"\x00" + ",".join(types).encode()))
            bad = [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"]
            raise R.ProtocolError(f"input recipe with unknown variables {bad}")
        in_use = self.server.claim_inputs(self, names)
        if in_use:
            types = ["IN_USE" if n in in_use else t for n, t in zip(names, types, strict=True)]
            log.warning("rtde #%d: input variables already in use by another client: %s", self.index, in_use)
            self.send(R.frame(mtype, b"\x00" + ",".join(types).encode()))
            return
        rid = len(self.inputs) + 1
        if rid > 255:
            raise R.ProtocolError("more than 255 input recipes")
        self.inputs[rid] = R.InputRecipe(tuple(names), tuple(types))
        self._classify()
        self.send(R.frame(mtype, bytes([rid]) + ",".join(types).encode()))

    def _start(self, payload: bytes) -> None:
        ok = self.output is not None
        self.count = 0
        self.started = ok
        self.send(R.frame(R.CONTROL_PACKAGE_START, b"\x01" if ok else b"\x00"))

    def _pause(self, payload: bytes) -> None:
        self.started = False
        self.send(R.frame(R.CONTROL_PACKAGE_PAUSE, b"\x01"))

    def _data(self, payload: bytes) -> None:
        if not payload:
            raise R.ProtocolError("data package without a recipe id")
        recipe = self.inputs.get(payload[0])
        if recipe is None:
            raise R.ProtocolError(f"data package for unknown input recipe {payload[0]}")
        fields = recipe.parse(payload[1:], on_extra=lambda m: log.debug("rtde #%d: %s", self.index, m))
        ctl = self.server.ctl
        with ctl.lock:
            ctl.apply_inputs(fields, control=self.kind == "control")

    _HANDLERS: dict[int, Callable[[RtdeConn, bytes], None]] = {
        R.REQUEST_PROTOCOL_VERSION: _protocol_version,
        R.GET_URCONTROL_VERSION: _controller_version,
        R.CONTROL_PACKAGE_SETUP_OUTPUTS: _setup_outputs,
        R.CONTROL_PACKAGE_SETUP_INPUTS: _setup_inputs,
        R.CONTROL_PACKAGE_START: _start,
        R.CONTROL_PACKAGE_PAUSE: _pause,
        R.DATA_PACKAGE: _data,
    }


class MockServer:
    def __init__(self, host: str, cfg: CellConfig, faults: list[Fault], control_port: int) -> None:
        self.host, self.cfg, self.control_port = host, cfg, control_port
        self.ctl = Controller(cfg, faults)
        self.ctl.on_drop = self.drop
        self.stop_event = threading.Event()
        self.conns: list[RtdeConn] = []
        self.conns_lock = threading.Lock()
        self.owners: dict[str, RtdeConn] = {}
        self.next_index = 0
        self.listeners: list[socket.socket] = []
        self.threads: list[threading.Thread] = []

    def ctl_emit(self, type_: str, **fields: Any) -> None:
        with self.ctl.lock:
            self.ctl.emit(type_, **fields)

    # ------------------------------------------------------------------ lifecycle

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.host, port))
        except OSError as e:
            s.close()
            if e.errno == errno.EADDRINUSE:
                raise PickcellError(f"{self.host}:{port} is already in use: is another mock-ur (or a "
                                    "controller) serving this address? use another 127.0.0.x") from None
            raise PickcellError(f"cannot listen on {self.host}:{port}: {e.strerror}") from None
        s.listen(16)
        self.listeners.append(s)
        return s

    def start(self) -> None:
        socks = {p: self._listen(p) for p in (DASHBOARD_PORT, *SCRIPT_PORTS, RTDE_PORT)}
        control = self._listen(self.control_port)  # last: once it answers, every port is up
        self._thread(self._cycle, "cycle")
        self._thread(lambda: self._accept(socks[RTDE_PORT], self._rtde_client), "accept-rtde")
        self._thread(lambda: self._accept(socks[DASHBOARD_PORT], self._dashboard_client), "accept-dash")
        for p in SCRIPT_PORTS:
            self._thread(lambda p=p: self._accept(socks[p], lambda c, a, p=p: self._script_client(c, a, p)),
                         f"accept-{p}")
        self._thread(lambda: self._accept(control, self._control_client), "accept-control")
        log.info("mock UR controller on %s (dashboard %d, script %s, RTDE %d, control API %d)", self.host,
                 DASHBOARD_PORT, "/".join(map(str, SCRIPT_PORTS)), RTDE_PORT, self.control_port)

    def stop(self) -> None:
        self.stop_event.set()
        for s in self.listeners:
            with contextlib.suppress(OSError):
                s.close()
        with self.conns_lock:
            conns = list(self.conns)
        for c in conns:
            c.close()

    def _thread(self, target: Any, name: str) -> threading.Thread:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self.threads.append(t)
        return t

    def _accept(self, lsock: socket.socket, handler: Any) -> None:
        while not self.stop_event.is_set():
            try:
                conn, addr = lsock.accept()
            except OSError:
                return
            with contextlib.suppress(OSError):  # the peer may already be gone
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            threading.Thread(target=self._guard, args=(handler, conn, addr), name=f"conn-{addr[1]}",
                             daemon=True).start()

    def _guard(self, handler: Any, conn: socket.socket, addr: Any) -> None:
        try:
            handler(conn, addr)
        except Exception:  # a bug in one connection's handler must not take the mock down
            log.exception("connection handler for %s failed; closing that connection", addr)
        finally:
            with contextlib.suppress(OSError):
                conn.close()

    # ------------------------------------------------------------------ RTDE

    def _rtde_client(self, sock: socket.socket, addr: Any) -> None:
        with self.conns_lock:
            c = RtdeConn(self, sock, self.next_index, addr)
            self.next_index += 1
            self.conns.append(c)
        log.info("rtde #%d connected from %s", c.index, addr)
        self.ctl_emit("rtde_connect", conn=c.index)
        c.run()
        self.ctl_emit("rtde_disconnect", conn=c.index, kind=c.kind)

    def forget(self, c: RtdeConn) -> None:
        with self.conns_lock:
            if c in self.conns:
                self.conns.remove(c)
            for n in [n for n, o in self.owners.items() if o is c]:
                del self.owners[n]

    def claim_inputs(self, c: RtdeConn, names: list[str]) -> list[str]:
        with self.conns_lock:
            in_use = [n for n in names if n in self.owners and self.owners[n] is not c and not self.owners[n].closed]
            if not in_use:
                for n in names:
                    self.owners[n] = c
            return in_use

    def drop(self, which: Any) -> None:
        """Close RTDE connections: all | receive | control | io | a connection index."""
        with self.conns_lock:
            conns = list(self.conns)
        victims = [c for c in conns if which == "all" or c.kind == which or c.index == which]
        log.warning("fault: dropping RTDE connection(s) %s (%s)", [c.index for c in victims], which)
        self.ctl.emit("rtde_drop", which=which, conns=[c.index for c in victims],
                      kinds=[c.kind for c in victims])
        for c in victims:
            threading.Thread(target=c.close, daemon=True).start()

    def connections(self) -> list[dict[str, Any]]:
        with self.conns_lock:
            return [{"index": c.index, "kind": c.kind, "started": c.started, "peer": list(c.peer),
                     "frequency_hz": c.output.frequency_hz if c.output else None,
                     "outputs": len(c.output.names) if c.output else 0, "input_recipes": len(c.inputs),
                     "sent": c.sent, "skipped": c.skipped} for c in self.conns]

    def _cycle(self) -> None:
        ctl = self.ctl
        period = ctl.period_s
        next_t = time.monotonic()
        while not self.stop_event.is_set():
            now = time.monotonic()
            sends: list[tuple[RtdeConn, bytes]] = []
            with ctl.lock:
                ctl.tick_late_s.append(now - next_t)
                ctl.tick(now)
                with self.conns_lock:
                    conns = list(self.conns)
                packed: dict[tuple[str, ...], bytes] = {}
                for c in conns:
                    if not c.started or c.output is None:
                        continue
                    c.count += 1
                    if c.count < c.div:
                        continue
                    c.count = 0
                    if ctl.faults.stalled(c.kind):
                        continue
                    data = packed.get(c.output.names)
                    if data is None:
                        data = packed[c.output.names] = c.output.pack(ctl.values)
                    sends.append((c, data))
            for c, data in sends:
                c.send_package(data)
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                next_t = time.monotonic()  # fell far behind (e.g. suspended): resynchronise

    # ------------------------------------------------------------------ dashboard

    def _dashboard_client(self, sock: socket.socket, addr: Any) -> None:
        ctl = self.ctl
        while ctl.faults.stalled("dashboard") and not self.stop_event.is_set():
            time.sleep(0.01)
        sock.sendall((D.WELCOME + "\n").encode())
        buf = b""
        while True:
            try:
                data = sock.recv(4096)
            except OSError:
                return
            if not data:
                return
            buf += data
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                try:
                    line = D.check_line(raw)
                except D.DashboardError as e:
                    log.warning("dashboard %s: malformed input (%s), closing this connection", addr, e)
                    self.ctl_emit("malformed", port=DASHBOARD_PORT, reason=str(e))
                    return
                if not line:
                    continue
                while ctl.faults.stalled("dashboard") and not self.stop_event.is_set():
                    time.sleep(0.01)
                with ctl.lock:
                    reply, close = D.handle(ctl, line)
                log.debug("dashboard %r -> %r", line, reply)
                try:
                    sock.sendall((reply + "\n").encode())
                except OSError:
                    return
                if close:
                    return
            if len(buf) > D.MAX_LINE:
                log.warning("dashboard %s: line over %d bytes, closing this connection", addr, D.MAX_LINE)
                self.ctl_emit("malformed", port=DASHBOARD_PORT, reason="over-long line")
                return

    # ------------------------------------------------------------------ script ports

    def _script_client(self, sock: socket.socket, addr: Any, port: int) -> None:
        buf = ""
        while True:
            try:
                data = sock.recv(65536)
            except OSError:
                return
            if not data:
                break
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError:
                log.warning("script port %d %s: not UTF-8 text, closing this connection", port, addr)
                self.ctl_emit("malformed", port=port, reason="not UTF-8")
                return
            if "\x00" in text:
                log.warning("script port %d %s: NUL bytes, closing this connection", port, addr)
                self.ctl_emit("malformed", port=port, reason="NUL bytes")
                return
            buf += text
            if len(buf) > MAX_PROGRAM_BYTES:
                log.warning("script port %d %s: program over %d bytes, closing", port, addr, MAX_PROGRAM_BYTES)
                self.ctl_emit("malformed", port=port, reason="program too long")
                return
            buf = self._take_programs(buf, port)

    def _take_programs(self, buf: str, port: int) -> str:
        """Run every complete program in `buf`; return the incomplete rest.

        A program starts with `def`/`sec` and ends at the first top-level `end` line; any other
        complete line is a one-line program."""
        while True:
            stripped = buf.lstrip()
            if not stripped:
                return ""
            if stripped.startswith(("def ", "sec ")):
                lines = stripped.split("\n")
                end_i = next((i for i in range(1, len(lines)) if lines[i].rstrip() == "end"), None)
                if end_i is None:
                    return buf
                with self.ctl.lock:
                    self.ctl.load_program("\n".join(lines[: end_i + 1]), port)
                buf = "\n".join(lines[end_i + 1:])
                continue
            if "\n" not in stripped:
                return buf
            line, buf = stripped.split("\n", 1)
            with self.ctl.lock:
                self.ctl.load_program(line, port)

    # ------------------------------------------------------------------ control API

    def _control_client(self, sock: socket.socket, addr: Any) -> None:
        f = sock.makefile("rwb")
        while True:
            raw = f.readline(1_000_000)
            if not raw:
                return
            try:
                req = json.loads(raw)
                if not isinstance(req, dict) or not isinstance(req.get("op"), str):
                    raise ValueError("a request is a JSON object with an 'op' string")
            except ValueError as e:
                f.write((json.dumps({"ok": False, "error": f"malformed request: {e}"}) + "\n").encode())
                f.flush()
                log.warning("control API %s: malformed request, closing this connection", addr)
                return
            try:
                result = control_api.call(self, req["op"], req.get("args") or {})
                reply = {"ok": True, "result": result}
            except (ValueError, KeyError, TypeError) as e:
                reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
            f.write((json.dumps(reply, default=_json_default) + "\n").encode())
            f.flush()


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


def run_mock_ur(host: str, config_path: Path | str | None, faults: str | None, control_port: int) -> None:
    """Serve the mock controller on `host` until SIGINT/SIGTERM."""
    if not host.startswith("127."):
        raise ConfigError(f"--host must be a loopback address 127.x.x.x (the mock never serves a network), got {host!r}")
    cfg = load_config(config_path)
    try:
        fault_list = parse_faults(faults)
    except ValueError as e:
        raise ConfigError(f"--faults: {e}") from None
    server = MockServer(host, cfg, fault_list, control_port)
    server.start()

    def _stop(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping the mock on %s", signum, host)
        server.stop_event.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    faulthandler.register(signal.SIGUSR1)  # `kill -USR1 <pid>` dumps every thread's stack to stderr
    try:
        while not server.stop_event.wait(0.5):
            pass
    finally:
        server.stop()
