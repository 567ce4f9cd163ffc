"""Fault specs of the mock controller (`--faults` and the control API's `inject`).

Spec syntax: faults separated by `;`, each `name` or `name:key=value,key=value`, e.g.
`pstop_next_move;slow_moves:factor=3;drop_rtde:which=receive,in_s=2`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

# name -> allowed parameters and their defaults
FAULTS: dict[str, dict[str, Any]] = {
    "pstop_next_move": {"after_s": None, "fraction": 0.5},  # protective stop during the next move
    "pstop_at": {"in_s": 0.0},  # protective stop at a time (seconds from injection)
    "estop": {"in_s": 0.0},  # emergency stop (released by release_estop)
    "drop_rtde": {"which": "all", "in_s": 0.0},  # close RTDE connection(s): all|receive|control|io|<index>
    "stall": {"duration_s": 3.0, "which": "all", "in_s": 0.0},  # not answering: all|rtde|dashboard|receive|control|io
    "slow_moves": {"factor": 3.0},  # moves take `factor` times longer
    "gripper_empty": {"count": -1},  # the gripper closes on nothing (next `count` closes; -1 = until cleared)
    "door_stuck": {},  # the mill door stays shut
    "program_stop": {"in_s": 0.0},  # the control program dies (runtime_state STOPPED)
}


@dataclass
class Fault:
    name: str
    params: dict[str, Any] = field(default_factory=dict)


def _coerce(value: str) -> Any:
    for conv in (int, float):
        try:
            return conv(value)
        except ValueError:
            pass
    return value


def make_fault(name: str, params: dict[str, Any]) -> Fault:
    """A validated fault with defaults filled in; ValueError names what is wrong."""
    if name not in FAULTS:
        raise ValueError(f"unknown fault {name!r} (known: {', '.join(sorted(FAULTS))})")
    allowed = FAULTS[name]
    for k in params:
        if k not in allowed:
            raise ValueError(f"fault {name!r} has no parameter {k!r} (known: {', '.join(allowed) or 'none'})")
    full = {**allowed, **params}
    for k in ("in_s", "duration_s", "after_s"):
        if full.get(k) is not None and (not isinstance(full[k], int | float) or full[k] < 0):
            raise ValueError(f"fault {name!r}: {k} must be a number >= 0, got {full[k]!r}")
    if name == "slow_moves" and (not isinstance(full["factor"], int | float) or full["factor"] <= 0):
        raise ValueError(f"fault slow_moves: factor must be > 0, got {full['factor']!r}")
    if name == "pstop_next_move" and not 0 <= float(full["fraction"]) <= 1:
        raise ValueError(f"fault pstop_next_move: fraction must be in [0, 1], got {full['fraction']!r}")
    if "which" in full:
        w = full["which"]
        ok = {"all", "receive", "control", "io"} | ({"rtde", "dashboard"} if name == "stall" else set())
        if not (isinstance(w, int) and w >= 0) and w not in ok:
            raise ValueError(f"fault {name!r}: which must be one of {sorted(ok)} or a connection index, got {w!r}")
    return Fault(name, full)


def parse_faults(spec: str | None) -> list[Fault]:
    if not spec:
        return []
    out = []
    for item in spec.split(";"):
        item = item.strip()
        if not item:
            continue
        name, _, rest = item.partition(":")
        params: dict[str, Any] = {}
        for kv in filter(None, (p.strip() for p in rest.split(","))):
            k, eq, v = kv.partition("=")
            if not eq:
                raise ValueError(f"fault parameter {kv!r} is not key=value (in {item!r})")
            params[k.strip()] = _coerce(v.strip())
        out.append(make_fault(name.strip(), params))
    return out
