"""VDA 5050 (2.x) messages the AMR bridge reads, and pickcell's own station-readiness message.

Written from the specification (VDA 5050 2.0.0/2.1.0, `VDA5050/VDA5050`: the text and its JSON
schemas), our own models. Field names are snake_case in Python and camelCase on the wire (the
spec's names, e.g. `serial_number` <-> `serialNumber`); parse with `model_validate_json`, write
with `to_json()`.

Only what the bridge (and the simulated vehicle) needs is modelled; every other field a vehicle or
master control sends is ignored (`extra="ignore"`, as the spec allows vendor extensions). Fields the
spec marks required are required here, so a message missing one is a counted rejection naming it.
NaN/Infinity are refused in every number.

The station message (`{interface}/{version}/pickcell/{cell_id}/station`) is NOT part of VDA 5050:
pickcell publishes it, retained, for fleet managers that want to send a vehicle only when the
cell can take a part.
"""

from __future__ import annotations

from datetime import UTC, datetime
from enum import StrEnum
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field
from pydantic.alias_generators import to_camel


class VdaModel(BaseModel):
    """Frozen; camelCase on the wire; unknown fields ignored; no NaN/Infinity."""

    model_config = ConfigDict(frozen=True, extra="ignore", allow_inf_nan=False, alias_generator=to_camel,
                              populate_by_name=True)

    def to_json(self) -> str:
        """The wire form: camelCase keys, optional fields that are unset left out."""
        return self.model_dump_json(by_alias=True, exclude_none=True)


def utc_timestamp(t: datetime | None = None) -> str:
    """ISO 8601 UTC with milliseconds and a `Z`, the spec's form (e.g. `2026-12-17T17:40:03.120Z`)."""
    t = t or datetime.now(UTC)
    return t.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"


class Header(VdaModel):
    """The header every VDA 5050 message starts with (it is not a JSON object of its own).

    `header_id` is per topic and increases by one with each message sent; `version` is the
    protocol's `[Major].[Minor].[Patch]`.
    """

    header_id: int = Field(ge=0)
    timestamp: datetime
    version: str = Field(pattern=r"^\d+\.\d+\.\d+$")
    manufacturer: str = Field(min_length=1)
    serial_number: str = Field(min_length=1)

    @property
    def major_version(self) -> int:
        return int(self.version.split(".", 1)[0])


# ----------------------------------------------------------------------------- order (master control -> vehicle)


class BlockingType(StrEnum):
    NONE = "NONE"  # in parallel with other actions, also while driving
    SOFT = "SOFT"  # in parallel with other actions, not while driving
    HARD = "HARD"  # alone


class ActionParameter(VdaModel):
    key: str
    value: Any  # array, boolean, number, string or object


class Action(VdaModel):
    """An action on a node or edge (`pick`, `drop`, `waitForTrigger`, ...)."""

    action_type: str = Field(min_length=1)
    action_id: str = Field(min_length=1)
    blocking_type: BlockingType
    action_description: str | None = None
    action_parameters: tuple[ActionParameter, ...] = ()

    def parameter(self, key: str) -> Any:
        """The value of the first parameter named `key`, or None."""
        for p in self.action_parameters:
            if p.key == key:
                return p.value
        return None


class NodePosition(VdaModel):
    x: float
    y: float
    theta: float | None = Field(default=None, ge=-3.15, le=3.15)  # rad
    map_id: str
    allowed_deviation_x_y: float | None = Field(default=None, ge=0, alias="allowedDeviationXY")  # m
    allowed_deviation_theta: float | None = None  # rad


class Node(VdaModel):
    """A node of an order. `released` nodes are the base (the vehicle may go there); the others the horizon."""

    node_id: str = Field(min_length=1)
    sequence_id: int = Field(ge=0)
    released: bool
    actions: tuple[Action, ...]
    node_description: str | None = None
    node_position: NodePosition | None = None


class Edge(VdaModel):
    edge_id: str = Field(min_length=1)
    sequence_id: int = Field(ge=0)
    released: bool
    start_node_id: str
    end_node_id: str
    actions: tuple[Action, ...]
    edge_description: str | None = None
    max_speed: float | None = None  # m/s


class Order(Header):
    """`.../order`: a new order (new `order_id`) or an update of the current one (higher `order_update_id`)."""

    order_id: str = Field(min_length=1)
    order_update_id: int = Field(ge=0)
    nodes: tuple[Node, ...] = Field(min_length=1)
    edges: tuple[Edge, ...]
    zone_set_id: str | None = None


# ----------------------------------------------------------------------------- state (vehicle -> master control)


class ActionStatus(StrEnum):
    WAITING = "WAITING"
    INITIALIZING = "INITIALIZING"
    RUNNING = "RUNNING"
    PAUSED = "PAUSED"
    FINISHED = "FINISHED"
    FAILED = "FAILED"

    @property
    def final(self) -> bool:
        return self in (ActionStatus.FINISHED, ActionStatus.FAILED)


class ActionState(VdaModel):
    action_id: str = Field(min_length=1)
    action_status: ActionStatus
    action_type: str | None = None  # informational only: the order knows the type
    action_description: str | None = None
    result_description: str | None = None


class NodeState(VdaModel):
    node_id: str
    sequence_id: int = Field(ge=0)
    released: bool
    node_description: str | None = None


class EdgeState(VdaModel):
    edge_id: str
    sequence_id: int = Field(ge=0)
    released: bool
    edge_description: str | None = None


class BatteryState(VdaModel):
    battery_charge: float  # %
    charging: bool
    battery_voltage: float | None = None  # V
    battery_health: float | None = None  # %
    reach: float | None = None  # m


class SafetyState(VdaModel):
    e_stop: Literal["AUTOACK", "MANUAL", "REMOTE", "NONE"]
    field_violation: bool


class VdaError(VdaModel):
    error_type: str
    error_level: Literal["WARNING", "FATAL"]
    error_description: str | None = None


class Load(VdaModel):
    load_id: str | None = None
    load_type: str | None = None
    load_position: str | None = None
    weight: float | None = None  # kg


class AgvPosition(VdaModel):
    x: float
    y: float
    theta: float
    map_id: str
    position_initialized: bool


class State(Header):
    """`.../state`: sent by the vehicle at least every 30 s and on every change.

    `order_id` is the current (or last finished) order, "" when there was none;
    `action_states` holds the actions of that order (and instant actions since), kept until a new
    order arrives — so a FINISHED drop is reported again in every state until then.
    """

    order_id: str
    order_update_id: int = Field(ge=0)
    last_node_id: str
    last_node_sequence_id: int = Field(ge=0)
    node_states: tuple[NodeState, ...]
    edge_states: tuple[EdgeState, ...]
    driving: bool
    action_states: tuple[ActionState, ...]
    battery_state: BatteryState
    operating_mode: str
    errors: tuple[VdaError, ...]
    safety_state: SafetyState
    paused: bool | None = None
    loads: tuple[Load, ...] | None = None
    agv_position: AgvPosition | None = None


# ----------------------------------------------------------------------------- connection


class ConnectionState(StrEnum):
    ONLINE = "ONLINE"
    OFFLINE = "OFFLINE"  # went offline in an orderly way
    CONNECTIONBROKEN = "CONNECTIONBROKEN"  # the vehicle's MQTT last will


class Connection(Header):
    """`.../connection`, retained (QoS 1): ONLINE after connecting; the last will says CONNECTIONBROKEN."""

    connection_state: ConnectionState


# ----------------------------------------------------------------------------- pickcell's station message


class StationStatus(BaseModel):
    """pickcell's own (not VDA 5050): can the cell's station take a part now?

    Retained on `{interface}/{version}/pickcell/{cell_id}/station`, published when the bridge
    starts and on every change; the bridge's MQTT last will is the same topic with `ready: false`.
    `zone_clear` is null while the cell has no sensor for its delivery zone. `reason` says why the
    station is not ready (null when it is).
    """

    model_config = ConfigDict(frozen=True, extra="ignore", allow_inf_nan=False)

    ready: bool
    paused: bool
    zone_clear: bool | None
    current_job: str | None
    last_delivery_id: str | None
    last_job_state: str | None
    stamp: str  # ISO 8601 UTC
    reason: str | None = None
    cell_id: str | None = None
