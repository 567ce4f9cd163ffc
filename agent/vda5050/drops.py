"""The drop watcher: a vehicle's state -> the drops at this cell's station that just ended (pure).

A VDA 5050 vehicle keeps an order's action states until its next order, so a FINISHED drop is
reported again in every later state message (1 Hz and on every change). The delivery id is
deterministic — `{manufacturer}-{serial}-{orderId}-{actionId}` — so every repetition (and a
bridge restarted in between) names the same delivery, and each drop gives one outcome here once.

Outcomes: `deliver` (a FINISHED drop at the station, its loadType known or absent), `failed` (a
FAILED drop at the station), `elsewhere` (a drop at another station), `unknown_load_type`, and
`unknown_order` (a drop reported for an order the bridge never saw; said once per action, and not
final: if the order turns up, the next state delivers it).
"""

from __future__ import annotations

import hashlib
import re
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum

from agent.vda5050.orders import OrderBook, PlacedAction
from agent.vda5050.topics import VehicleId
from schemas.base import KEY_CHUNK_MAX
from schemas.vda5050 import ActionState, ActionStatus, State

DROP = "drop"
_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]")


def key_safe(text: str, max_len: int = KEY_CHUNK_MAX) -> str:
    """`text` itself when it is a valid key chunk (the delivery id alphabet, at most `max_len`);
    else a deterministic stand-in: unsafe characters as `_`, cut to fit, and 10 hex of the
    SHA-256 of the original (so two ids that differ only in unsafe characters stay apart)."""
    if text and not _UNSAFE.search(text) and len(text) <= max_len:
        return text
    digest = hashlib.sha256(text.encode()).hexdigest()[:10]
    return f"{_UNSAFE.sub('_', text)[: max_len - 11]}-{digest}"


def delivery_id_for(vehicle: VehicleId, order_id: str, action_id: str) -> str:
    """`{manufacturer}-{serial}-{orderId}-{actionId}` (key-safe: see `key_safe`)."""
    return key_safe(f"{vehicle.manufacturer}-{vehicle.serial_number}-{order_id}-{action_id}")


class DropKind(StrEnum):
    DELIVER = "deliver"
    FAILED = "failed"
    ELSEWHERE = "elsewhere"
    UNKNOWN_LOAD_TYPE = "unknown_load_type"
    UNKNOWN_ORDER = "unknown_order"


@dataclass(frozen=True)
class DropOutcome:
    kind: DropKind
    vehicle: VehicleId
    order_id: str
    action_id: str
    delivery_id: str
    reason: str
    label: str | None = None  # the object to pick (DELIVER); None = any configured object
    load_type: str | None = None
    load_id: str | None = None


def at_station(placed: PlacedAction, station: str) -> bool:
    """A drop is at the station when its node's nodeId or its stationName parameter is `station`."""
    return placed.node_id == station or placed.action.parameter("stationName") == station


class DropWatcher:
    def __init__(self, book: OrderBook, station: str, load_types: Mapping[str, str], *,
                 remember: int = 10_000) -> None:
        self.book, self.station, self.load_types = book, station, dict(load_types)
        self._done: OrderedDict[tuple[VehicleId, str, str], None] = OrderedDict()  # drops given their outcome
        self._said_unknown: OrderedDict[tuple[VehicleId, str, str], None] = OrderedDict()
        self._remember = remember

    def _mark(self, store: OrderedDict, key: tuple[VehicleId, str, str]) -> None:
        store[key] = None
        while len(store) > self._remember:
            store.popitem(last=False)

    def observe(self, vehicle: VehicleId, state: State) -> list[DropOutcome]:
        """The drops whose outcome this state tells for the first time."""
        out = []
        for ast in state.action_states:
            if not ast.action_status.final:
                continue
            key = (vehicle, state.order_id, ast.action_id)
            if key in self._done:
                continue
            outcome = self._judge(vehicle, state.order_id, ast)
            if outcome is None:
                continue
            if outcome.kind is DropKind.UNKNOWN_ORDER:
                if key in self._said_unknown:
                    continue
                self._mark(self._said_unknown, key)
            else:
                self._mark(self._done, key)
            out.append(outcome)
        return out

    def _judge(self, vehicle: VehicleId, order_id: str, ast: ActionState) -> DropOutcome | None:
        did = delivery_id_for(vehicle, order_id, ast.action_id)
        placed = self.book.action(vehicle, order_id, ast.action_id)
        if placed is None:
            if ast.action_type != DROP:
                return None  # an instant action, or an action of another kind
            return DropOutcome(DropKind.UNKNOWN_ORDER, vehicle, order_id, ast.action_id, did,
                               f"{ast.action_status.value} drop {ast.action_id} of order {order_id!r}, which the "
                               "bridge never received (was it running when the order was sent?)")
        a = placed.action
        if a.action_type != DROP:
            return None
        load_type, load_id = _text(a.parameter("loadType")), _text(a.parameter("loadId"))
        common = {"load_type": load_type, "load_id": load_id}
        where = f"node {placed.node_id}" if placed.node_id is not None else f"edge {placed.edge_id}"
        station_name = a.parameter("stationName")
        if not at_station(placed, self.station):
            return DropOutcome(DropKind.ELSEWHERE, vehicle, order_id, ast.action_id, did,
                               f"drop at {where} (stationName {station_name!r}), not at station {self.station!r}",
                               **common)
        if ast.action_status is ActionStatus.FAILED:
            return DropOutcome(DropKind.FAILED, vehicle, order_id, ast.action_id, did,
                               f"the vehicle reports the drop FAILED: {ast.result_description or 'no description'}",
                               **common)
        if load_type is None:
            return DropOutcome(DropKind.DELIVER, vehicle, order_id, ast.action_id, did,
                               "drop without loadType: any configured object", label=None, **common)
        if load_type not in self.load_types:
            return DropOutcome(DropKind.UNKNOWN_LOAD_TYPE, vehicle, order_id, ast.action_id, did,
                               f"loadType {load_type!r} is not in [amr] load_types {sorted(self.load_types)}",
                               **common)
        return DropOutcome(DropKind.DELIVER, vehicle, order_id, ast.action_id, did,
                           f"loadType {load_type!r}", label=self.load_types[load_type], **common)


def _text(value: object) -> str | None:
    return None if value is None else str(value)
