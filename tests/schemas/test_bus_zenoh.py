"""Two real zenoh client sessions through a real router on loopback."""

import threading

import pytest

from schemas import keys
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.cell import DeliveryEvent
from schemas.errors import BusError
from tests.conftest import free_port, wait_for

pytestmark = pytest.mark.integration


def test_pub_sub_query_through_router(router_endpoint):
    conf = zenoh_config_json(connect=[router_endpoint])
    with ZenohBus(conf) as a, ZenohBus(conf) as b:
        got: list[DeliveryEvent] = []
        lock = threading.Lock()

        def on(e):
            with lock:
                got.append(e)

        b.subscribe(keys.delivery_key("c1"), DeliveryEvent, on)
        b.queryable(keys.latest_key("c1"), lambda params, payload: DeliveryEvent(cell_id="c1", stamp_ns=9, delivery_id="q"))

        def sent():
            a.publish(keys.delivery_key("c1"), DeliveryEvent(cell_id="c1", stamp_ns=1, delivery_id="d1"), reliable=True)
            with lock:
                return bool(got)

        wait_for(sent, 10, interval_s=0.05, what="delivery through the router")
        a.session.put(keys.delivery_key("c1"), b"garbage")
        wait_for(lambda: b.rejected[keys.delivery_key("c1")] >= 1, 5, what="rejection counted")
        replies = a.query(keys.latest_key("c1"), DeliveryEvent, timeout_s=2.0)
        assert [r.delivery_id for r in replies] == ["q"]
        assert got[0].delivery_id == "d1"


def test_no_router_is_a_clear_error():
    with pytest.raises(BusError, match="cannot open zenoh session"):
        ZenohBus(zenoh_config_json(connect=[f"tcp/127.0.0.1:{free_port()}"], open_timeout_ms=200))
