"""The VDA 5050 models read the specification's JSON (camelCase) and refuse what it does not allow."""

from __future__ import annotations

import json
import re

import pytest
from pydantic import ValidationError

from agent.vda5050.vehicle import make_state
from schemas.vda5050 import (
    ActionStatus,
    Connection,
    ConnectionState,
    Order,
    State,
    StationStatus,
    utc_timestamp,
)

# An order as the specification writes one (camelCase keys, a vendor field we do not model).
ORDER_JSON = {
    "headerId": 7, "timestamp": "2026-12-17T11:40:03.12Z", "version": "2.1.0", "manufacturer": "Acme",
    "serialNumber": "0001", "orderId": "order-1", "orderUpdateId": 0, "vendorExtension": {"x": 1},
    "nodes": [
        {"nodeId": "dock", "sequenceId": 0, "released": True, "actions": []},
        {"nodeId": "mill-1-drop", "sequenceId": 2, "released": True,
         "nodePosition": {"x": 1.5, "y": 2.0, "theta": 0.5, "mapId": "hall", "allowedDeviationXY": 0.1},
         "actions": [{"actionType": "drop", "actionId": "a-1", "blockingType": "HARD",
                      "actionParameters": [{"key": "loadType", "value": "EPAL"}, {"key": "height", "value": 0.2},
                                           {"key": "stationName", "value": "mill-1"}]}]},
    ],
    "edges": [{"edgeId": "e1", "sequenceId": 1, "released": True, "startNodeId": "dock", "endNodeId": "mill-1-drop",
               "actions": [], "maxSpeed": 1.0}],
}


def test_an_order_as_the_spec_writes_it():
    o = Order.model_validate_json(json.dumps(ORDER_JSON))
    assert (o.header_id, o.serial_number, o.order_id, o.order_update_id) == (7, "0001", "order-1", 0)
    a = o.nodes[1].actions[0]
    assert (a.action_type, a.action_id, a.blocking_type.value) == ("drop", "a-1", "HARD")
    assert a.parameter("loadType") == "EPAL" and a.parameter("height") == 0.2 and a.parameter("nope") is None
    assert o.nodes[1].node_position.allowed_deviation_x_y == 0.1
    back = json.loads(o.to_json())  # camelCase again, optional unset fields left out
    assert back["serialNumber"] == "0001" and back["nodes"][1]["nodePosition"]["allowedDeviationXY"] == 0.1
    assert "vendorExtension" not in back and "zoneSetId" not in back
    assert Order.model_validate_json(o.to_json()) == o


@pytest.mark.parametrize("change, field", [
    (lambda d: d.pop("orderUpdateId"), "orderUpdateId"),
    (lambda d: d["nodes"][1]["actions"][0].update(blockingType="SOMETIMES"), "blockingType"),
    (lambda d: d.update(version="2.1"), "version"),
    (lambda d: d.update(nodes=[]), "nodes"),
    (lambda d: d["nodes"][0].pop("actions"), "actions"),
])
def test_what_the_spec_requires_is_required(change, field):
    d = json.loads(json.dumps(ORDER_JSON))
    change(d)
    with pytest.raises(ValidationError, match=field):
        Order.model_validate(d)


def test_non_finite_numbers_are_refused():
    text = json.dumps(ORDER_JSON).replace('"maxSpeed": 1.0', '"maxSpeed": NaN')
    with pytest.raises(ValidationError, match="maxSpeed"):
        Order.model_validate_json(text)


def test_state_round_trip_and_action_statuses():
    st = make_state(3, "Acme", "0001", order_id="order-1")
    again = State.model_validate_json(st.to_json())
    assert again == st and again.safety_state.e_stop == "NONE"
    assert {s.value for s in ActionStatus} == {"WAITING", "INITIALIZING", "RUNNING", "PAUSED", "FINISHED", "FAILED"}
    assert [s for s in ActionStatus if s.final] == [ActionStatus.FINISHED, ActionStatus.FAILED]
    d = json.loads(st.to_json())
    d.pop("batteryState")
    with pytest.raises(ValidationError, match="batteryState"):
        State.model_validate(d)


def test_connection_states_include_the_last_will():
    c = Connection.model_validate({"headerId": 0, "timestamp": utc_timestamp(), "version": "2.0.0",
                                   "manufacturer": "Acme", "serialNumber": "0001",
                                   "connectionState": "CONNECTIONBROKEN"})
    assert c.connection_state is ConnectionState.CONNECTIONBROKEN and c.major_version == 2


def test_timestamps_are_iso8601_utc():
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z", utc_timestamp())


def test_station_message_fields():
    st = StationStatus(ready=True, paused=False, zone_clear=None, current_job=None, last_delivery_id=None,
                       last_job_state=None, stamp=utc_timestamp())
    assert {"ready", "paused", "zone_clear", "current_job", "last_delivery_id", "last_job_state",
            "stamp"} <= set(json.loads(st.model_dump_json()))


def test_the_station_message_schema_is_exported(tmp_path):
    from schemas.export import export_schemas

    files = {p.name for p in export_schemas(tmp_path)}
    assert "StationStatus.schema.json" in files
    schema = json.loads((tmp_path / "StationStatus.schema.json").read_text())
    assert {"ready", "paused", "zone_clear", "current_job", "last_delivery_id", "last_job_state",
            "stamp"} <= set(schema["required"])
