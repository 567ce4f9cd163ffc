"""The drop watcher: one outcome per drop, however often the vehicle repeats it."""

from __future__ import annotations

from agent.vda5050.drops import DropKind, DropWatcher, delivery_id_for, key_safe
from agent.vda5050.orders import OrderBook
from agent.vda5050.topics import VehicleId
from agent.vda5050.vehicle import make_state
from schemas.base import KEY_CHUNK_PATTERN
from schemas.cell import DeliveryEvent
from tests.vda5050.helpers import STATION, action_state, drop, drop_order

V = VehicleId("Acme", "0001")
LOAD_TYPES = {"EPAL": "red-puck"}


def watcher() -> tuple[OrderBook, DropWatcher]:
    book = OrderBook()
    return book, DropWatcher(book, STATION, LOAD_TYPES)


def state(order_id: str, *states):
    return make_state(1, V.manufacturer, V.serial_number, order_id=order_id, action_states=states)


def test_running_then_finished_repeated_gives_one_delivery():
    book, w = watcher()
    book.apply(V, drop_order("o1", drop("d1", load_id="part-7")))
    assert w.observe(V, state("o1", action_state("d1", "WAITING"))) == []
    assert w.observe(V, state("o1", action_state("d1", "RUNNING"))) == []
    outs = w.observe(V, state("o1", action_state("d1", "FINISHED")))
    assert [(o.kind, o.delivery_id, o.label, o.load_id) for o in outs] == [
        (DropKind.DELIVER, "Acme-0001-o1-d1", "red-puck", "part-7")]
    for _ in range(5):
        assert w.observe(V, state("o1", action_state("d1", "FINISHED"))) == []
    # a second watcher (a restarted bridge) names the same delivery: the robot agent deduplicates it
    book2, w2 = watcher()
    book2.apply(V, drop_order("o1", drop("d1")))
    assert [o.delivery_id for o in w2.observe(V, state("o1", action_state("d1", "FINISHED")))] == ["Acme-0001-o1-d1"]


def test_the_station_is_the_node_or_the_station_name():
    book, w = watcher()
    book.apply(V, drop_order("o1", drop("by-name", station_name=STATION), node_id="node-17"))
    outs = w.observe(V, state("o1", action_state("by-name", "FINISHED")))
    assert [o.kind for o in outs] == [DropKind.DELIVER]


def test_failed_elsewhere_and_unknown_load_type_deliver_nothing_once_each():
    book, w = watcher()
    book.apply(V, drop_order("o1", drop("d1")))
    book.apply(VehicleId("Acme", "0002"), drop_order("o2", drop("d2", station_name="other"), node_id="other-node"))
    book.apply(VehicleId("Acme", "0003"), drop_order("o3", drop("d3", load_type="CRATE")))
    outs = w.observe(V, state("o1", action_state("d1", "FAILED", result="station occupied")))
    assert [(o.kind, o.reason) for o in outs] == [
        (DropKind.FAILED, "the vehicle reports the drop FAILED: station occupied")]
    o2 = w.observe(VehicleId("Acme", "0002"), make_state(1, "Acme", "0002", order_id="o2",
                                                         action_states=(action_state("d2", "FINISHED"),)))
    assert [o.kind for o in o2] == [DropKind.ELSEWHERE] and "not at station" in o2[0].reason
    o3 = w.observe(VehicleId("Acme", "0003"), make_state(1, "Acme", "0003", order_id="o3",
                                                         action_states=(action_state("d3", "FINISHED"),)))
    assert [o.kind for o in o3] == [DropKind.UNKNOWN_LOAD_TYPE] and "CRATE" in o3[0].reason
    # repeated: nothing new
    assert w.observe(V, state("o1", action_state("d1", "FAILED"))) == []


def test_a_drop_without_load_type_is_any_object():
    book, w = watcher()
    book.apply(V, drop_order("o1", drop("d1", load_type=None)))
    (o,) = w.observe(V, state("o1", action_state("d1", "FINISHED")))
    assert o.kind is DropKind.DELIVER and o.label is None


def test_an_unknown_order_is_said_once_and_delivered_when_the_order_turns_up():
    book, w = watcher()
    outs = w.observe(V, state("o9", action_state("d9", "FINISHED")))
    assert [o.kind for o in outs] == [DropKind.UNKNOWN_ORDER]
    assert w.observe(V, state("o9", action_state("d9", "FINISHED"))) == []
    book.apply(V, drop_order("o9", drop("d9")))
    assert [o.kind for o in w.observe(V, state("o9", action_state("d9", "FINISHED")))] == [DropKind.DELIVER]


def test_other_actions_and_instant_actions_are_not_drops():
    from schemas.vda5050 import Action

    book, w = watcher()
    pick = Action(action_type="pick", action_id="p1", blocking_type="HARD")
    book.apply(V, drop_order("o1", pick))
    assert w.observe(V, state("o1", action_state("p1", "FINISHED", action_type="pick"),
                              action_state("instant-1", "FINISHED", action_type="stateRequest"))) == []


def test_delivery_ids_are_deterministic_and_key_safe():
    assert delivery_id_for(V, "o1", "a1") == "Acme-0001-o1-a1"
    uuid_a, uuid_b = "0b6f7f8e-3c5e-4d2a-9d8e-1f2a3b4c5d6e", "7a1b2c3d-4e5f-6071-8293-a4b5c6d7e8f9"
    long_id = delivery_id_for(VehicleId("Acme:Robotics", "SN:42"), uuid_a, uuid_b)
    assert long_id == delivery_id_for(VehicleId("Acme:Robotics", "SN:42"), uuid_a, uuid_b)
    assert long_id != delivery_id_for(VehicleId("Acme:Robotics", "SN:42"), uuid_a, uuid_a)
    DeliveryEvent(cell_id="cell-1", stamp_ns=1, delivery_id=long_id)  # accepted on the wire
    assert key_safe("a:b") != key_safe("a_b") and key_safe("a_b") == "a_b"
    import re

    assert re.fullmatch(KEY_CHUNK_PATTERN, key_safe("x" * 200)) and len(key_safe("x" * 200)) == 64
