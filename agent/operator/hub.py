"""Event fan-out from the bus threads to the pages' server-sent event streams (and MJPEG streams).

`publish(kind, data)` may be called from any thread. Kinds are of two sorts:
- *latest-wins* streams (`robot` at 10 Hz, `detections` at up to 30 Hz, `preview` at 2 Hz): the
  bus thread only swaps a reference; a flusher task in the server's event loop sends the newest
  one to every page at most every `flush_s` (a page shows 5 updates a second, not 30, and the
  bus threads never wait on the loop);
- events (`job`, `alarm`, `cell`, `stats`, `jobs`): handed to the loop at once, sent at once,
  never coalesced or dropped while the page keeps up.

Each page gets a bounded queue; a page that stops reading (its queue full) is disconnected (its
EventSource reconnects and starts again from a snapshot), so one slow page never grows memory.
Data is serialised to JSON once per event, for all pages, and only while a page listens.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
from collections.abc import AsyncIterator
from typing import Any

from pydantic import BaseModel

log = logging.getLogger(__name__)

LATEST_KINDS = ("robot", "detections", "preview")
QUEUE_MAX = 512
CLOSE = ("", "")  # sentinel: the stream ends


def to_json(data: Any) -> str:
    if isinstance(data, BaseModel):
        return data.model_dump_json()
    return json.dumps(data, separators=(",", ":"))


class Subscriber:
    def __init__(self, kinds: frozenset[str] | None) -> None:
        self.kinds = kinds  # None: every kind
        self.queue: asyncio.Queue[tuple[str, str]] = asyncio.Queue(QUEUE_MAX)
        self.closed = False

    def wants(self, kind: str) -> bool:
        return self.kinds is None or kind in self.kinds

    def put(self, kind: str, text: str) -> None:
        if self.closed:
            return
        try:
            self.queue.put_nowait((kind, text))
        except asyncio.QueueFull:  # the page stopped reading: end its stream (it reconnects)
            self.close()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            while True:
                try:
                    self.queue.put_nowait(CLOSE)
                    return
                except asyncio.QueueFull:
                    self.queue.get_nowait()

    async def events(self) -> AsyncIterator[tuple[str, str]]:
        while True:
            item = await self.queue.get()
            if item == CLOSE:
                return
            yield item


class EventHub:
    def __init__(self, flush_s: float = 0.2) -> None:
        self.flush_s = flush_s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._subs: set[Subscriber] = set()
        self._latest: dict[str, Any] = {}
        self._sent: dict[str, int] = {}
        self._version: dict[str, int] = dict.fromkeys(LATEST_KINDS, 0)
        self._vlock = threading.Lock()
        self._task: asyncio.Task | None = None
        self.closed = False
        self.sent_events = 0

    # -- in the loop

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._task = loop.create_task(self._flusher())

    def subscribe(self, kinds: frozenset[str] | None = None) -> Subscriber:
        s = Subscriber(kinds)
        if self.closed:
            s.close()
        self._subs.add(s)
        return s

    def unsubscribe(self, s: Subscriber) -> None:
        self._subs.discard(s)

    @property
    def listeners(self) -> int:
        return len(self._subs)

    def _send(self, kind: str, data: Any) -> None:
        subs = [s for s in self._subs if s.wants(kind) and not s.closed]
        if not subs:
            return
        text = to_json(data)
        for s in subs:
            s.put(kind, text)
        self.sent_events += 1

    async def _flusher(self) -> None:
        while not self.closed:
            await asyncio.sleep(self.flush_s)
            for kind in LATEST_KINDS:
                with self._vlock:
                    v = self._version[kind]
                    data = self._latest.get(kind)
                if v != self._sent.get(kind) and data is not None:
                    self._sent[kind] = v
                    self._send(kind, data)

    def close_all(self) -> None:
        """End every stream (server shutdown): in the loop."""
        self.closed = True
        for s in list(self._subs):
            s.close()
        if self._task is not None:
            self._task.cancel()

    # -- from any thread

    def publish(self, kind: str, data: Any) -> None:
        if kind in self._version:
            with self._vlock:
                self._latest[kind] = data
                self._version[kind] += 1
            return
        loop = self._loop
        if loop is None or self.closed or not self._subs:
            return
        with contextlib.suppress(RuntimeError):  # the loop has closed (shutdown)
            loop.call_soon_threadsafe(self._send, kind, data)

    def close_threadsafe(self) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self.close_all)
