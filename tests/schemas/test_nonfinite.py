"""NaN and ±Infinity are refused in every float field of every wire message and every config table.

The float fields are not listed by hand: they are enumerated from each model's JSON schema (every
`number`, through nested models, optionals, tuples and lists), and the message families are every
`Message` subclass in `schemas`. For each field the test writes the JSON `NaN` / `Infinity` /
`-Infinity` token (which pydantic's JSON parser reads unless told not to) into an otherwise valid
payload and asserts the refusal names that very field as "finite_number" — and that through a bus
subscription the payload is dropped and counted, the subscriber served.
"""

from __future__ import annotations

import copy
import json
import math
from typing import Any

import pytest
from pydantic import ValidationError

import schemas.cell
import schemas.operator
import schemas.robot
import schemas.vision  # noqa: F401 - registers the message families
from schemas.base import Message
from schemas.bus import InMemoryBus
from schemas.config import CellConfig, load_config
from tests.conftest import EXAMPLE_CONFIG, REPO

TOKENS = {"nan": float("nan"), "inf": float("inf"), "-inf": float("-inf")}


def all_subclasses(cls: type) -> list[type]:
    out = []
    for sub in cls.__subclasses__():
        out.append(sub)
        out.extend(all_subclasses(sub))
    return out


MESSAGE_FAMILIES = sorted({c for c in all_subclasses(Message) if c.__module__.startswith("schemas.")},
                          key=lambda c: c.__name__)


def _resolve(root: dict, node: dict) -> dict:
    while "$ref" in node:
        node = root["$defs"][node["$ref"].rsplit("/", 1)[1]]
    return node


def float_paths(root: dict, node: dict | None = None, path: tuple = ()) -> list[tuple]:
    """Every path (keys and indices) to a `number` in instances of this schema."""
    node = _resolve(root, root if node is None else node)
    out: list[tuple] = []
    for option in node.get("anyOf", []):
        if option.get("type") != "null":
            out += float_paths(root, option, path)
    t = node.get("type")
    if t == "number":
        out.append(path)
    elif t == "object" or "properties" in node:
        for name, sub in node.get("properties", {}).items():
            out += float_paths(root, sub, (*path, name))
    elif t == "array":
        if "prefixItems" in node:
            for i, sub in enumerate(node["prefixItems"]):
                out += float_paths(root, sub, (*path, i))
        elif "items" in node:
            out += float_paths(root, node["items"], (*path, 0))
    return out


def example(root: dict, node: dict | None = None) -> Any:
    """A schema-shaped value with every optional filled in (valid enough to carry a NaN to a leaf)."""
    node = _resolve(root, root if node is None else node)
    if "const" in node:
        return node["const"]
    if "enum" in node:
        return node["enum"][0]
    for option in node.get("anyOf", []):
        if option.get("type") != "null":
            return example(root, option)
    t = node.get("type")
    if t == "number":
        lo, hi = node.get("minimum", node.get("exclusiveMinimum", 0.0)), node.get("maximum", None)
        return float(lo) + (0.5 if hi is None else (float(hi) - float(lo)) / 2)
    if t == "integer":
        return int(node.get("minimum", 1))
    if t == "boolean":
        return True
    if t == "string":
        return "a" * max(1, node.get("minLength", 1))
    if t == "array":
        if "prefixItems" in node:
            return [example(root, s) for s in node["prefixItems"]]
        return [example(root, node["items"]) for _ in range(max(1, node.get("minItems", 1)))]
    if t == "object" or "properties" in node:
        return {name: example(root, sub) for name, sub in node.get("properties", {}).items()}
    return None


def set_path(root_schema: dict, data: Any, path: tuple, value: float) -> Any:
    """A copy of `data` with `value` at `path`; a missing or null container on the way is filled in
    from the schema (e.g. an optional table left out of the example config)."""
    data = copy.deepcopy(data)
    cur, node = data, _resolve(root_schema, root_schema)
    for i, key in enumerate(path):
        node = _sub_schema(root_schema, node, key)
        last = i == len(path) - 1
        if isinstance(cur, dict):
            if last:
                cur[key] = value
            else:
                if cur.get(key) is None or (isinstance(cur[key], list) and len(cur[key]) <= path[i + 1]):
                    cur[key] = example(root_schema, node)
                cur = cur[key]
        else:
            if last:
                cur[key] = value
            else:
                if cur[key] is None:
                    cur[key] = example(root_schema, node)
                cur = cur[key]
    return data


def _sub_schema(root: dict, node: dict, key: Any) -> dict:
    node = _resolve(root, node)
    for option in node.get("anyOf", []):
        if option.get("type") != "null":
            return _sub_schema(root, option, key)
    if isinstance(key, int):
        if "prefixItems" in node:
            return _resolve(root, node["prefixItems"][key])
        return _resolve(root, node["items"])
    return _resolve(root, node["properties"][key])


def finite_errors(err: ValidationError) -> set[tuple]:
    return {tuple(e["loc"]) for e in err.errors() if e["type"] == "finite_number"}


def _cases(model: type, base: dict) -> list:
    schema = model.model_json_schema()
    paths = float_paths(schema)
    return [pytest.param(model, base, path, tok, id=f"{model.__name__}.{'.'.join(map(str, path))}={tok}")
            for path in paths for tok in TOKENS]


def message_example(model: type) -> dict:
    data = example(model.model_json_schema())
    data.update(cell_id="cell-1", stamp_ns=1)
    return data


MESSAGE_CASES = [c for m in MESSAGE_FAMILIES for c in _cases(m, message_example(m))]


def test_families_and_fields_are_found():
    names = {m.__name__ for m in MESSAGE_FAMILIES}
    assert {"DetectionFrame", "DeliveryEvent", "JobStatus", "RobotState", "OperatorRequest", "OperatorReply"} <= names
    by_family = {m.__name__: len(float_paths(m.model_json_schema())) for m in MESSAGE_FAMILIES}
    # position (3) + yaw + confidence + pixel box (5) + width; six-pose grasp + cycle; two poses.
    assert by_family["DetectionFrame"] == 12 and by_family["JobStatus"] == 7 and by_family["RobotState"] == 12
    for m in MESSAGE_FAMILIES:  # the generated examples are valid as they stand
        m.model_validate_json(json.dumps(message_example(m)))


@pytest.mark.parametrize(("model", "base", "path", "token"), MESSAGE_CASES)
def test_message_refuses_nonfinite(model, base, path, token):
    text = json.dumps(set_path(model.model_json_schema(), base, path, TOKENS[token]), allow_nan=True)
    assert ("NaN" in text) or ("Infinity" in text)
    with pytest.raises(ValidationError) as e:
        model.model_validate_json(text)
    assert path in finite_errors(e.value), e.value
    # ... and at a subscriber: dropped, counted, and the next good message still served.
    bus, got = InMemoryBus(), []
    bus.subscribe("pickcell/cell-1/x", model, got.append)
    bus.inject("pickcell/cell-1/x", text.encode())
    bus.inject("pickcell/cell-1/x", json.dumps(base).encode())
    assert bus.rejected["pickcell/cell-1/x"] == 1 and len(got) == 1


def test_python_construction_refuses_nonfinite_too():
    from schemas.vision import PixelBox

    with pytest.raises(ValidationError):
        PixelBox(u=math.nan, v=0, w=1, h=1, angle_deg=0)
    with pytest.raises(ValidationError):
        PixelBox(u=0, v=0, w=math.inf, h=1, angle_deg=0)


# ----------------------------------------------------------------------------- config


def config_example() -> dict:
    """The example cell config with the workspace of the workspace example: every table present."""
    data = load_config(EXAMPLE_CONFIG).model_dump(mode="json")
    data["workspace"] = load_config(REPO / "config" / "workspace.example.toml").model_dump(mode="json")["workspace"]
    return data


CONFIG_CASES = _cases(CellConfig, config_example())


def test_config_fields_are_found():
    assert len(CONFIG_CASES) // len(TOKENS) > 100  # every float of every table, T_base_* matrices included
    CellConfig.model_validate(config_example())


@pytest.mark.parametrize(("model", "base", "path", "token"), CONFIG_CASES)
def test_config_refuses_nonfinite(model, base, path, token):
    data = set_path(model.model_json_schema(), base, path, TOKENS[token])
    with pytest.raises(ValidationError) as e:
        model.model_validate(data)
    assert path in finite_errors(e.value), e.value


def test_toml_nan_is_a_one_line_config_error(tmp_path):
    from schemas.errors import ConfigError

    text = EXAMPLE_CONFIG.read_text().replace("approach_height_m = 0.10", "approach_height_m = nan", 1)
    assert "approach_height_m = nan" in text
    p = tmp_path / "cell.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert "pick.approach_height_m" in str(e.value) and "finite" in str(e.value) and "\n" not in str(e.value)
