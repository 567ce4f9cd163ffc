"""Programs arriving on the mock's script ports: the runtime state and what the mock reads from a
program's text (docs/notes/rtde-protocol.md, the control script). Pure logic.

A program is the `rtde_control` script (its register offset and an injected move path are read),
a custom function (`sendCustomScriptFunction`), or any other text, of which only the
`set_*digital_out(n, b)` lines are modelled.
"""

from __future__ import annotations

import re
from enum import IntEnum

import numpy as np

from robot.mock_ur.io_state import DIGITAL_BITS


class RuntimeState(IntEnum):
    """RTDE `runtime_state`."""

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


PathLeg = tuple[str, np.ndarray, float, float]  # (kind 'L'|'J', target pose or q, v, a)

# a/v: any number token, `nan`/`inf` included (they must reach the non-finite check, not a default)
_MOVEL_RE = re.compile(r"movel\(\s*p\[([^\]]*)\]\s*(?:,\s*a\s*=\s*([-+.\w]+))?\s*(?:,\s*v\s*=\s*([-+.\w]+))?")
_MOVEJ_RE = re.compile(r"movej\(\s*\[([^\]]*)\]\s*(?:,\s*a\s*=\s*([-+.\w]+))?\s*(?:,\s*v\s*=\s*([-+.\w]+))?")
_SETDO_RE = re.compile(r"^\s*set_(standard_|configurable_|tool_)?digital_out\(\s*(\d+)\s*,\s*(True|False|true|false|1|0)\s*\)")
_DEF_RE = re.compile(r"def\s+(\w+)\s*\(\s*\)\s*:")
_OFFSET_MARKERS = ("# float register offset", "# int register offset")
_PATH_MARKER = "# inject move path"
_DO_BIT_BASE = {"standard_": 0, "configurable_": 8, "tool_": 16}


def first_line(text: str) -> str:
    return text.lstrip().split("\n", 1)[0].strip()


def is_control_script(text: str) -> bool:
    return first_line(text).startswith("def rtde_control():")


def function_name(text: str) -> str | None:
    """The name of a program that is one `def name():` function, else None."""
    m = _DEF_RE.match(first_line(text))
    return m.group(1) if m is not None else None


def register_offset(text: str) -> int:
    """The register offset the client wrote after the marker comments: 0, or 24 for the upper
    range (anything else reads as 0)."""
    lines = text.splitlines()
    off = 0
    for i, line in enumerate(lines[:-1]):
        if line.strip() in _OFFSET_MARKERS:
            m = re.search(r"(\d+)", lines[i + 1])
            if m is not None:
                off = int(m.group(1))
    return off if off in (0, 24) else 0


def move_path(text: str) -> list[PathLeg]:
    """The movel/movej waypoints injected after `# inject move path`, in order."""
    path: list[PathLeg] = []
    if _PATH_MARKER not in text:
        return path
    seg = text.split(_PATH_MARKER, 1)[1]
    for line in seg.splitlines():
        for kind, mm in (("L", _MOVEL_RE.search(line)), ("J", _MOVEJ_RE.search(line))):
            if mm is None:
                continue
            try:
                vals = _floats(mm.group(1))
            except ValueError:
                continue
            if len(vals) == 6:
                path.append((kind, np.asarray(vals), _number(mm.group(3), 0.25), _number(mm.group(2), 1.2)))
    return path


def digital_out_writes(text: str) -> list[tuple[int, bool]]:
    """(bit, value) of each `set_*digital_out(n, b)` line on one of the 18 digital outputs."""
    writes = []
    for line in text.splitlines():
        mm = _SETDO_RE.match(line)
        if mm is not None:
            bit = int(mm.group(2)) + _DO_BIT_BASE[mm.group(1) or "standard_"]
            if bit < DIGITAL_BITS:
                writes.append((bit, mm.group(3) in ("True", "true", "1")))
    return writes


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def _number(token: str | None, default: float) -> float:
    """A path line's a=/v= value: `nan`/`inf` parse (and are refused at run time); no or an
    unreadable token gives the default."""
    if not token:
        return default
    try:
        return float(token)
    except ValueError:
        return default
