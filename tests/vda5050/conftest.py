"""Fixtures of the VDA 5050 tests: a real Mosquitto, a real zenoh router, a zenoh session."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator

import pytest

from agent.vda5050.broker import Mosquitto
from schemas.bus import ZenohBus, zenoh_config_json
from tests.conftest import REPO, free_port, pickcell_cmd, port_open, stop_process, wait_for
from tests.vda5050.helpers import HAVE_MOSQUITTO


@pytest.fixture(scope="module")
def broker(tmp_path_factory) -> Iterator[Mosquitto]:
    if not HAVE_MOSQUITTO:
        pytest.skip("needs Debian's mosquitto package (apt-get install mosquitto)")
    b = Mosquitto(tmp_path_factory.mktemp("mosquitto"))
    b.start()
    yield b
    b.stop()


@pytest.fixture(scope="module")
def zenoh_router() -> Iterator[str]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen([*pickcell_cmd(), "router", "--listen", endpoint], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: port_open("127.0.0.1", port) or proc.poll() is not None, 15, what="router port")
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else "router exited"
        yield endpoint
    finally:
        stop_process(proc)


@pytest.fixture(scope="module")
def zbus(zenoh_router) -> Iterator[ZenohBus]:
    bus = ZenohBus(zenoh_config_json(connect=[zenoh_router]))
    yield bus
    bus.close()
