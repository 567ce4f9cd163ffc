"""The mock controller's event log: a bounded, ordered record of what happened, read by the
control API's `events(since, after_seq, types)`.

Each event is `{"seq", "t_s", "type", **fields}`; `seq` counts up from 1 for the life of the
process (a `clear()` keeps counting) and `t_s` is this machine's `time.monotonic()`.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

Emit = Callable[..., None]  # EventLog.emit: (type_, **fields)


class EventLog:
    """The last `max_events` events, oldest first."""

    def __init__(self, max_events: int) -> None:
        self._events: deque[dict[str, Any]] = deque(maxlen=max_events)
        self.seq = 0

    def emit(self, type_: str, **fields: Any) -> None:
        self.seq += 1
        ev = {"seq": self.seq, "t_s": time.monotonic(), "type": type_, **fields}
        self._events.append(ev)
        log.debug("event %s", ev)

    def since(self, since_s: float | None = None, after_seq: int | None = None,
              types: list[str] | None = None) -> list[dict[str, Any]]:
        """Events after the monotonic time `since_s` and the sequence number `after_seq`, of any
        of `types` (all types when empty or None)."""
        out = []
        for ev in self._events:
            if since_s is not None and ev["t_s"] <= since_s:
                continue
            if after_seq is not None and ev["seq"] <= after_seq:
                continue
            if types and ev["type"] not in types:
                continue
            out.append(ev)
        return out

    def clear(self) -> None:
        self._events.clear()
