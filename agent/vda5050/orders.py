"""The order book: each vehicle's orders as master control sent them, merged over `orderUpdateId`s (pure).

VDA 5050 2.x order semantics (section 6.6 of the specification), as the vehicle applies them:
- a different `orderId` is a new order: it replaces the current one;
- the same `orderId` with a higher `orderUpdateId` extends it: the update's first node is the
  stitching node (the last base node already sent), whose content — its actions — stays as first
  sent; the rest of the previous base is kept, the previous horizon is replaced by the update;
- the same `orderUpdateId` again is a resend (ignored); a lower one is stale (ignored).

The book answers one question for the drop watcher: which action of which node (or edge) is the
`actionId` a vehicle reports in its state. It keeps the last `keep_orders` orders per vehicle, so
a late state of the previous order still finds its actions.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import dataclass, field
from enum import StrEnum

from agent.vda5050.topics import VehicleId
from schemas.vda5050 import Action, Edge, Node, Order


class OrderOutcome(StrEnum):
    NEW = "new"
    UPDATED = "updated"
    RESENT = "resent"  # same orderUpdateId again: nothing changes
    STALE = "stale"  # lower orderUpdateId than the one held: ignored, as the vehicle does


@dataclass(frozen=True)
class OrderResult:
    outcome: OrderOutcome
    order_id: str
    order_update_id: int
    warning: str | None = None  # e.g. an update that does not continue from the base


@dataclass(frozen=True)
class PlacedAction:
    """An action and where it is: on node `node_id`, or on edge `edge_id`."""

    action: Action
    node_id: str | None
    edge_id: str | None
    sequence_id: int
    released: bool


@dataclass
class _Record:
    order_id: str
    order_update_id: int
    nodes: dict[int, Node] = field(default_factory=dict)  # by sequenceId
    edges: dict[int, Edge] = field(default_factory=dict)
    actions: dict[str, PlacedAction] = field(default_factory=dict)  # by actionId

    def reindex(self) -> None:
        self.actions = {}
        for n in self.nodes.values():
            for a in n.actions:
                self.actions[a.action_id] = PlacedAction(a, n.node_id, None, n.sequence_id, n.released)
        for e in self.edges.values():
            for a in e.actions:
                self.actions[a.action_id] = PlacedAction(a, None, e.edge_id, e.sequence_id, e.released)

    def last_base_node(self) -> Node | None:
        base = [n for n in self.nodes.values() if n.released]
        return max(base, key=lambda n: n.sequence_id) if base else None


class OrderBook:
    def __init__(self, keep_orders: int = 8) -> None:
        if keep_orders < 1:
            raise ValueError("keep_orders must be >= 1")
        self.keep_orders = keep_orders
        self._orders: dict[VehicleId, OrderedDict[str, _Record]] = {}

    def apply(self, vehicle: VehicleId, order: Order) -> OrderResult:
        """Take one order message of `vehicle` into the book."""
        book = self._orders.setdefault(vehicle, OrderedDict())
        current = next(reversed(book.values())) if book else None
        if current is None or current.order_id != order.order_id:
            rec = _Record(order.order_id, order.order_update_id,
                          {n.sequence_id: n for n in order.nodes}, {e.sequence_id: e for e in order.edges})
            rec.reindex()
            book.pop(order.order_id, None)
            book[order.order_id] = rec
            while len(book) > self.keep_orders:
                book.popitem(last=False)
            return OrderResult(OrderOutcome.NEW, order.order_id, order.order_update_id)
        if order.order_update_id == current.order_update_id:
            return OrderResult(OrderOutcome.RESENT, order.order_id, order.order_update_id)
        if order.order_update_id < current.order_update_id:
            return OrderResult(OrderOutcome.STALE, order.order_id, order.order_update_id,
                               f"orderUpdateId {order.order_update_id} is below the {current.order_update_id} held")
        warning = None
        stitch = current.last_base_node()
        first = min(order.nodes, key=lambda n: n.sequence_id)
        if stitch is not None and (first.node_id, first.sequence_id) != (stitch.node_id, stitch.sequence_id):
            warning = (f"update {order.order_update_id} starts at node {first.node_id}/{first.sequence_id}, not at the "
                       f"last base node {stitch.node_id}/{stitch.sequence_id}: the vehicle should reject it")
        nodes = {s: n for s, n in current.nodes.items() if n.released}
        edges = {s: e for s, e in current.edges.items() if e.released}
        for n in order.nodes:
            if n.sequence_id not in nodes:  # a base node already sent (the stitching node) keeps its first content
                nodes[n.sequence_id] = n
        for e in order.edges:
            if e.sequence_id not in edges:
                edges[e.sequence_id] = e
        current.nodes, current.edges, current.order_update_id = nodes, edges, order.order_update_id
        current.reindex()
        return OrderResult(OrderOutcome.UPDATED, order.order_id, order.order_update_id, warning)

    # ------------------------------------------------------------------ persistence

    def dumps(self) -> str:
        """The book as JSON (what `loads` reads back): each vehicle's kept orders, oldest first."""
        out = []
        for v, book in self._orders.items():
            for rec in book.values():
                out.append({"manufacturer": v.manufacturer, "serial_number": v.serial_number,
                            "order_id": rec.order_id, "order_update_id": rec.order_update_id,
                            "nodes": [json.loads(n.to_json()) for n in rec.nodes.values()],
                            "edges": [json.loads(e.to_json()) for e in rec.edges.values()]})
        return json.dumps({"version": 1, "orders": out})

    @classmethod
    def loads(cls, text: str, keep_orders: int = 8) -> OrderBook:
        """Raises ValueError (or pydantic's ValidationError, a ValueError) for text that is not a dumped book."""
        data = json.loads(text)
        if not isinstance(data, dict) or data.get("version") != 1 or not isinstance(data.get("orders"), list):
            raise ValueError("not an order book (version 1)")
        book = cls(keep_orders)
        for o in data["orders"]:
            v = VehicleId(str(o["manufacturer"]), str(o["serial_number"]))
            rec = _Record(str(o["order_id"]), int(o["order_update_id"]))
            rec.nodes = {n.sequence_id: n for n in (Node.model_validate(x) for x in o["nodes"])}
            rec.edges = {e.sequence_id: e for e in (Edge.model_validate(x) for x in o["edges"])}
            rec.reindex()
            vb = book._orders.setdefault(v, OrderedDict())
            vb[rec.order_id] = rec
            while len(vb) > keep_orders:
                vb.popitem(last=False)
        return book

    # ------------------------------------------------------------------ queries

    def action(self, vehicle: VehicleId, order_id: str, action_id: str) -> PlacedAction | None:
        """The action `action_id` of order `order_id` of `vehicle`, with its node or edge; None if unknown."""
        rec = self._orders.get(vehicle, {}).get(order_id)
        return None if rec is None else rec.actions.get(action_id)

    def knows(self, vehicle: VehicleId, order_id: str) -> bool:
        return order_id in self._orders.get(vehicle, {})

    def current_orders(self) -> dict[str, tuple[str, int]]:
        """{"manufacturer/serial": (orderId, orderUpdateId)} of every vehicle's newest order."""
        return {str(v): c for v in self._orders if (c := self.current(v)) is not None}

    def current(self, vehicle: VehicleId) -> tuple[str, int] | None:
        """(orderId, orderUpdateId) of the vehicle's newest order, or None."""
        book = self._orders.get(vehicle)
        if not book:
            return None
        rec = next(reversed(book.values()))
        return rec.order_id, rec.order_update_id
