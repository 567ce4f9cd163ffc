"""Fixtures of the VDA 5050 tests: a real Mosquitto, a real zenoh router, a zenoh session."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from agent.vda5050.broker import Mosquitto
from schemas.bus import ZenohBus, zenoh_config_json
from tests.conftest import running_router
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
    """One router for the module's tests (`tests.conftest.running_router`)."""
    with running_router() as endpoint:
        yield endpoint


@pytest.fixture(scope="module")
def zbus(zenoh_router) -> Iterator[ZenohBus]:
    bus = ZenohBus(zenoh_config_json(connect=[zenoh_router]))
    yield bus
    bus.close()
