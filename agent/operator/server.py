"""`pickcell operator`: the operator view — a Zenoh client of the cell router and a web server.

    pickcell operator --config PATH [--connect EP]... [--listen 127.0.0.1:8080] [--token-file FILE]
                      [--tls DIR --identity operator] [--certfile F --keyfile F]

It subscribes to the cell's detections, preview, jobs and robot state and to the agents'
liveliness tokens (`agent.operator.cache.CellView`), asks the robot agent for its job history
(`robot/jobs`, `robot/picture`), and serves the page and its API (`agent.operator.app`) with
uvicorn. Actions go to the robot agent's `operator/*` queryables with the view's identity.
"""

from __future__ import annotations

import logging
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agent.operator.actions import HistoryLoader, RobotLink
from agent.operator.auth import Auth, is_loopback, load_token
from agent.operator.cache import CellView
from agent.operator.hub import EventHub
from schemas import keys
from schemas.bus import Bus, Handle
from schemas.cell import JobStatus
from schemas.config import CellConfig
from schemas.errors import ConfigError
from schemas.robot import RobotState
from schemas.vision import DetectionFrame

log = logging.getLogger(__name__)

TICK_S = 0.25


def parse_listen(listen: str) -> tuple[str, int]:
    host, sep, port = listen.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--listen {listen!r}: give HOST:PORT, e.g. 127.0.0.1:8080")
    return host, int(port)


@dataclass
class Feeds:
    """The view's subscriptions; `close()` undeclares them."""

    handles: list[Handle]

    def close(self) -> None:
        for h in self.handles:
            h.undeclare()
        self.handles.clear()


def subscribe_view(bus: Bus, cfg: CellConfig, view: CellView, on_robot_back: Any = lambda: None) -> Feeds:
    c, lim = cfg.cell.id, cfg.limits

    def liveliness(key: str, alive: bool) -> None:
        view.on_liveliness(key, alive)
        if alive and key == keys.alive_key(c, "robot", "arm"):
            on_robot_back()  # a (re)started robot agent: ask for its history again

    return Feeds([
        bus.subscribe(keys.robot_state_key(c), RobotState, view.on_robot_state),
        bus.subscribe(keys.detections_key(c), DetectionFrame, view.on_detections,
                      max_bytes=lim.detection_frame_bytes),
        bus.subscribe_bytes(keys.preview_key(c), view.on_preview, max_bytes=lim.preview_bytes),
        bus.subscribe(keys.jobs_wildcard(c), JobStatus, view.on_job, max_bytes=lim.job_status_bytes),
        bus.watch_liveliness(f"{keys.ROOT}/{c}/alive/**", liveliness),
    ])


class OperatorView:
    """The view's parts, wired: cache, fan-out, history, the app. `start()` / `stop()`."""

    def __init__(self, cfg: CellConfig, bus: Bus, *, token: str, reads_need_token: bool,
                 config_path: Path | None = None, identity: str = "operator") -> None:
        from agent.operator.app import create_app

        self.cfg, self.bus = cfg, bus
        self.hub = EventHub()
        self.view = CellView(cfg, config_path=config_path, emit=self.hub.publish,
                             on_new_job=lambda: self.history.again())
        self.link = RobotLink(bus, cfg.cell.id, max_picture_bytes=cfg.limits.preview_bytes,
                              max_reply_bytes=cfg.limits.query_bytes)
        self._stop = threading.Event()
        self.history = HistoryLoader(self.link, self.view, self._stop)
        self.auth = Auth(token, reads_need_token=reads_need_token)
        self.app = create_app(self.view, self.hub, self.auth, self.link, identity=identity)
        self.feeds: Feeds | None = None
        self._ticker = threading.Thread(target=self._tick, name="operator-tick", daemon=True)

    def start(self) -> None:
        self.feeds = subscribe_view(self.bus, self.cfg, self.view, on_robot_back=self.history.again)
        self.history.start()
        self._ticker.start()

    def _tick(self) -> None:
        while not self._stop.wait(TICK_S):
            try:
                self.view.tick()
            except Exception:
                log.exception("view tick failed")

    def stop(self) -> None:
        self._stop.set()
        if self.feeds is not None:
            self.feeds.close()
        self.history.join(3.0)
        if self._ticker.is_alive():
            self._ticker.join(3.0)


def run_operator(config_path: Path | None, *, connect: list[str], listen: str = "127.0.0.1:8080",
                 token_file: Path | None = None, tls_dir: Path | None = None, identity: str | None = None,
                 certfile: Path | None = None, keyfile: Path | None = None) -> None:
    import uvicorn

    from schemas.config import load_config
    from schemas.tls import open_bus

    host, port = parse_listen(listen)
    if (certfile is None) != (keyfile is None):
        raise ConfigError("--certfile and --keyfile go together (the server's certificate and its key)")
    for f in (certfile, keyfile):
        if f is not None and not Path(f).is_file():
            raise ConfigError(f"TLS file not found: {f}")
    cfg = load_config(config_path)  # type: ignore[arg-type]
    token, generated = load_token(token_file)
    loopback = is_loopback(host)
    scheme = "https" if certfile else "http"
    url = f"{scheme}://{host if ':' not in host else f'[{host}]'}:{port}/"
    with open_bus(cfg.zenoh, connect=connect, tls_dir=tls_dir, identity=identity) as bus:
        ov = OperatorView(cfg, bus, token=token, reads_need_token=not loopback,
                          config_path=Path(config_path) if config_path else None, identity=identity or "operator")
        ov.start()
        if generated:
            print(f"pickcell operator: token (for the actions): {token}", file=sys.stderr, flush=True)
        if not loopback:
            log.warning("listening on %s (not loopback): every endpoint needs the token%s", host,
                        "" if certfile else "; without --certfile the token crosses the network in clear")
        print(f"pickcell operator: {url} (cell {cfg.cell.id})", file=sys.stderr, flush=True)

        class Server(uvicorn.Server):
            def handle_exit(self, sig: int, frame: Any) -> None:  # end the event streams first
                ov.hub.close_threadsafe()
                super().handle_exit(sig, frame)

        config = uvicorn.Config(ov.app, host=host, port=port, log_level="warning", access_log=False,
                                ssl_certfile=str(certfile) if certfile else None,
                                ssl_keyfile=str(keyfile) if keyfile else None, timeout_graceful_shutdown=2,
                                lifespan="on")
        server = Server(config)
        try:
            server.run()
        except SystemExit:  # uvicorn exits when it cannot bind
            if server.started:
                raise
        finally:
            ov.stop()
        if not server.started:
            raise ConfigError(f"cannot serve on {host}:{port} (in use, or not an address of this machine?)")
