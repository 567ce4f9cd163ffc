"""`pickcell router`: a Zenoh router (eclipse-zenoh in router mode) until SIGINT/SIGTERM."""

from __future__ import annotations

import json
import logging
import signal
import threading
from pathlib import Path

from schemas.bus import open_session, zenoh_config_json
from schemas.errors import ConfigError

log = logging.getLogger(__name__)


def run_router(listen: list[str], connect: list[str], zenoh_config: Path | None = None,
               stop: threading.Event | None = None) -> None:
    """Serve until SIGINT/SIGTERM (or until `stop` is set)."""
    import zenoh

    if zenoh_config is not None:
        try:
            conf = zenoh.Config.from_file(str(zenoh_config))
        except Exception as e:
            raise ConfigError(f"invalid zenoh config {zenoh_config}: {str(e).split(' at /', 1)[0]}") from None
        conf.insert_json5("mode", '"router"')
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        zenoh.init_log_from_env_or("error")
        try:
            session = zenoh.open(conf)
        except Exception as e:
            raise ConfigError(f"cannot start router: {str(e).split(' at /', 1)[0]}") from None
    else:
        session = open_session(zenoh_config_json(mode="router", listen=listen, connect=connect))
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    log.warning("router %s listening on %s", session.zid(), ", ".join(listen))

    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
