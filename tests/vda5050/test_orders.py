"""The order book merges orders over orderUpdateId as the specification's vehicle does."""

from __future__ import annotations

import pytest

from agent.vda5050.orders import OrderBook, OrderOutcome
from agent.vda5050.topics import VehicleId
from tests.vda5050.helpers import drop, order

V = VehicleId("Acme", "0001")


def test_a_new_order_is_learned():
    book = OrderBook()
    res = book.apply(V, order("o1", [("a", 0, True, ()), ("b", 2, True, (drop("d1"),))]))
    assert res.outcome is OrderOutcome.NEW
    placed = book.action(V, "o1", "d1")
    assert placed is not None and placed.node_id == "b" and placed.action.action_type == "drop"
    assert book.action(V, "o1", "nope") is None and book.action(VehicleId("Acme", "0002"), "o1", "d1") is None
    assert book.current(V) == ("o1", 0)


def test_an_update_extends_the_base_and_replaces_the_horizon():
    book = OrderBook()
    # base a, b; horizon c (with a drop that is later withdrawn)
    book.apply(V, order("o1", [("a", 0, True, ()), ("b", 2, True, (drop("keep"),)), ("c", 4, False, (drop("gone"),))]))
    # the update starts at the stitching node b (trying to change its action), releases d with a new drop
    res = book.apply(V, order("o1", [("b", 2, True, (drop("changed"),)), ("d", 4, True, (drop("new"),))], update=1))
    assert res.outcome is OrderOutcome.UPDATED and res.warning is None
    assert book.action(V, "o1", "keep").node_id == "b"  # the stitching node keeps its first content
    assert book.action(V, "o1", "changed") is None
    assert book.action(V, "o1", "gone") is None  # the old horizon is replaced
    assert book.action(V, "o1", "new").node_id == "d"
    assert book.current(V) == ("o1", 1)


def test_resent_and_stale_updates_change_nothing():
    book = OrderBook()
    book.apply(V, order("o1", [("a", 0, True, ()), ("b", 2, True, (drop("d1"),))]))
    book.apply(V, order("o1", [("b", 2, True, ()), ("c", 4, True, (drop("d2"),))], update=2))
    assert book.apply(V, order("o1", [("b", 2, True, ()), ("c", 4, True, ())], update=2)).outcome is OrderOutcome.RESENT
    stale = book.apply(V, order("o1", [("b", 2, True, ()), ("x", 4, True, (drop("d3"),))], update=1))
    assert stale.outcome is OrderOutcome.STALE and "below" in stale.warning
    assert book.action(V, "o1", "d2") is not None and book.action(V, "o1", "d3") is None


def test_an_update_that_does_not_stitch_is_flagged():
    book = OrderBook()
    book.apply(V, order("o1", [("a", 0, True, ()), ("b", 2, True, ())]))
    res = book.apply(V, order("o1", [("z", 6, True, (drop("d"),))], update=1))
    assert res.outcome is OrderOutcome.UPDATED and "last base node b/2" in res.warning


def test_a_new_order_id_replaces_and_old_ones_are_kept_a_while():
    book = OrderBook(keep_orders=2)
    for i in range(3):
        book.apply(V, order(f"o{i}", [("a", 0, True, (drop(f"d{i}"),))]))
    assert book.current(V) == ("o2", 0)
    assert book.action(V, "o1", "d1") is not None  # a late state of the previous order still finds it
    assert book.action(V, "o0", "d0") is None and not book.knows(V, "o0")
    with pytest.raises(ValueError):
        OrderBook(keep_orders=0)


def test_drops_on_edges_are_found():
    from schemas.vda5050 import Edge, Node, Order, utc_timestamp

    o = Order(header_id=0, timestamp=utc_timestamp(), version="2.0.0", manufacturer="Acme", serial_number="0001",
              order_id="o1", order_update_id=0,
              nodes=(Node(node_id="a", sequence_id=0, released=True, actions=()),
                     Node(node_id="b", sequence_id=2, released=True, actions=())),
              edges=(Edge(edge_id="ab", sequence_id=1, released=True, start_node_id="a", end_node_id="b",
                          actions=(drop("on-edge", station_name="mill-1"),)),))
    book = OrderBook()
    book.apply(V, o)
    placed = book.action(V, "o1", "on-edge")
    assert placed.edge_id == "ab" and placed.node_id is None


def test_the_book_survives_a_restart_through_its_file():
    book = OrderBook()
    book.apply(V, order("o1", [("a", 0, True, ()), ("b", 2, True, (drop("keep"),)), ("c", 4, False, ())]))
    book.apply(V, order("o1", [("b", 2, True, (drop("changed"),)), ("d", 4, True, (drop("new"),))], update=1))
    again = OrderBook.loads(book.dumps())
    assert again.current(V) == ("o1", 1)
    assert again.action(V, "o1", "keep").node_id == "b" and again.action(V, "o1", "new").node_id == "d"
    assert again.action(V, "o1", "changed") is None
    # and it keeps merging as before
    again.apply(V, order("o1", [("d", 4, True, ()), ("e", 6, True, (drop("later"),))], update=2))
    assert again.action(V, "o1", "later").node_id == "e"
    for bad in ("[]", '{"version": 2, "orders": []}', '{"version": 1, "orders": [{"manufacturer": "x"}]}'):
        with pytest.raises((ValueError, KeyError)):
            OrderBook.loads(bad)
