"""The bus boundary: a `Bus` Protocol, the real `ZenohBus` and the in-process `InMemoryBus`.

Only this module imports `zenoh`. Messages are pydantic models sent as JSON
(encoding application/json). A payload that does not decode into the key's model is logged once
per key at WARNING, counted in `rejected` (under the subscription's key expression), and dropped; the
subscriber keeps serving. With `max_bytes`, a payload's size is checked before it is parsed.

Every session built here also caps what zenoh itself reassembles: a message over
`MAX_MESSAGE_BYTES` is dropped by the transport (`transport.link.rx.max_message_size`), so a
hostile sender cannot make a receiver buffer a huge payload (zenoh's default allows 1 GiB) before
`max_bytes` even sees it; the session keeps serving.

Delivery semantics (see docs/notes/zenoh.md): `publish(..., reliable=True)` uses
congestion control BLOCK (job and delivery events must not be dropped under load); the default
DROP suits latest-wins streams such as detections.
"""

from __future__ import annotations

import collections
import fnmatch
import json
import logging
import threading
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

from pydantic import BaseModel, ValidationError

from schemas.config import MAX_MESSAGE_BYTES
from schemas.errors import BusError

log = logging.getLogger(__name__)

M = TypeVar("M", bound=BaseModel)
# The largest message any session of ours reassembles (zenoh's own default: 1 GiB). Well above every
# `[limits]` default (the largest, a JPEG preview, is 4 MiB); the per-key limits are checked beneath it.
# A handler replies with a model (JSON) or raw bytes (e.g. a JPEG), or not at all (None).
QueryHandler = Callable[[str, bytes | None], BaseModel | bytes | None]


class Handle(Protocol):
    def undeclare(self) -> None: ...


class Bus(Protocol):
    """Publish/subscribe/query of typed messages. Implementations are context managers."""

    rejected: collections.Counter[str]

    def publish(self, key: str, msg: BaseModel, *, reliable: bool = False) -> None: ...

    def publish_bytes(self, key: str, data: bytes, *, encoding: str) -> None: ...

    def subscribe(self, key: str, model: type[M], callback: Callable[[M], None], *,
                  max_bytes: int | None = None) -> Handle: ...

    def subscribe_bytes(self, key: str, callback: Callable[[bytes], None], *,
                        max_bytes: int | None = None) -> Handle: ...

    def queryable(self, key: str, handler: QueryHandler, *, max_bytes: int | None = None) -> Handle: ...

    def query(self, key: str, model: type[M], *, timeout_s: float = 1.0,
              payload: BaseModel | None = None, max_bytes: int | None = None) -> list[M]: ...

    def query_bytes(self, key: str, *, timeout_s: float = 1.0, payload: BaseModel | None = None,
                    max_bytes: int | None = None) -> list[bytes]: ...

    def liveliness_token(self, key: str) -> Handle: ...

    def subscribe_keyed(self, key: str, callback: Callable[[str, bytes], None], *,
                        max_bytes: int | None = None) -> Handle: ...

    def watch_liveliness(self, key: str, callback: Callable[[str, bool], None]) -> Handle: ...

    def close(self) -> None: ...


def _reject(key: str, model_name: str, why: str, rejected: collections.Counter[str], warned: set[str]) -> None:
    """Count and log one refused payload: WARNING the first time per key, DEBUG after."""
    rejected[key] += 1
    level = logging.WARNING if key not in warned else logging.DEBUG
    warned.add(key)
    log.log(level, "rejected %s on %s: %s (rejected so far: %d)", model_name, key, why, rejected[key])


def _decode(model: type[M], key: str, data: bytes, rejected: collections.Counter[str],
            warned: set[str], max_bytes: int | None = None) -> M | None:
    """The payload as `model`, or None (counted under `key`, the subscription's own key expression,
    so a sender inventing keys cannot grow the counter). The size is checked before parsing."""
    if max_bytes is not None and len(data) > max_bytes:
        _reject(key, model.__name__, f"payload of {len(data)} bytes is over the limit of {max_bytes}",
                rejected, warned)
        return None
    try:
        return model.model_validate_json(data)
    except ValidationError as e:
        first = e.errors()[0] if e.errors() else {"loc": (), "msg": str(e)}
        where = ".".join(str(p) for p in first["loc"]) or "payload"
        _reject(key, f"malformed {model.__name__}", f"{where}: {first['msg']}", rejected, warned)
    except Exception as e:  # anything else a hostile payload provokes is a rejection too, never a crash
        _reject(key, f"malformed {model.__name__}", f"{type(e).__name__}: {e}"[:200], rejected, warned)
    return None


# ----------------------------------------------------------------------------- zenoh


def zenoh_config_json(
    *,
    mode: str = "client",
    connect: tuple[str, ...] | list[str] = (),
    listen: tuple[str, ...] | list[str] = (),
    multicast_scouting: bool = False,
    tls: dict[str, Any] | None = None,
    open_timeout_ms: int = 10_000,
    max_message_bytes: int = MAX_MESSAGE_BYTES,
    extra: dict[str, Any] | None = None,
) -> str:
    """The JSON5 text of a zenoh session config (router, client or peer). A received message over
    `max_message_bytes` is dropped by zenoh before it is reassembled in full."""
    conf: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": multicast_scouting}},
        "connect": {
            "endpoints": list(connect),
            "timeout_ms": open_timeout_ms,
            # Fast reconnect after a router restart: 0.23 s instead of 4 s (docs/notes/zenoh.md, faults and reconnection).
            "retry": {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2},
        },
        "listen": {"endpoints": list(listen)},
        # No shared memory: a subscriber maps each publisher's 16 MiB pool and keeps it after that
        # publisher dies (seen in the chaos soak: +19 MiB and +2 fds in every subscriber per vision
        # agent restart), and SHM payloads bypass the TLS link. Our payloads are small (a 2 Hz JPEG
        # preview is the largest), so the network path costs nothing that matters.
        "transport": {"link": {"rx": {"max_message_size": max_message_bytes}},
                      "shared_memory": {"enabled": False}},
    }
    if mode == "router" or connect == ():
        conf["connect"].pop("timeout_ms")
    if tls:
        conf["transport"]["link"]["tls"] = tls
    for k, v in (extra or {}).items():
        conf[k] = v
    return json.dumps(conf)


def tls_dict(tls: Any) -> dict[str, Any] | None:
    """Map a `TlsConfig` onto zenoh's transport/link/tls keys (1.10 names)."""
    if tls is None:
        return None
    d = {"root_ca_certificate": tls.root_ca_certificate, "enable_mtls": tls.enable_mtls,
         "verify_name_on_connect": tls.verify_name_on_connect}
    if tls.connect_certificate:
        d["connect_certificate"] = tls.connect_certificate
    if tls.connect_private_key:
        d["connect_private_key"] = tls.connect_private_key
    return d


def open_session(config_json5: str) -> Any:
    import zenoh

    zenoh.init_log_from_env_or("error")
    try:
        return zenoh.open(zenoh.Config.from_json5(config_json5))
    except Exception as e:  # zenoh raises ZError (not exported as a stable type)
        first = str(e).split(" at /", 1)[0]
        endpoints = json.loads(config_json5).get("connect", {}).get("endpoints", [])
        raise BusError(f"cannot open zenoh session ({first}); is `pickcell router` running at {endpoints}?") from None


class _ZHandle:
    def __init__(self, obj: Any) -> None:
        self._obj = obj

    def undeclare(self) -> None:
        if self._obj is not None:
            try:
                self._obj.undeclare()
            except Exception as e:  # already closed with its session
                log.debug("undeclare: %s", e)
            self._obj = None


class ZenohBus:
    """A zenoh session (client of a router by default, multicast scouting off)."""

    def __init__(self, config_json5: str) -> None:
        import zenoh

        self._zenoh = zenoh
        self.session = open_session(config_json5)
        self._publishers: dict[tuple[str, bool], Any] = {}
        self._lock = threading.Lock()
        self.rejected: collections.Counter[str] = collections.Counter()
        self._warned: set[str] = set()

    @classmethod
    def from_config(cls, zcfg: Any, connect: list[str] | tuple[str, ...] | None = None,
                    open_timeout_ms: int = 10_000) -> ZenohBus:
        """Build from a `ZenohConfig`; `connect` (the CLI's --connect) overrides its endpoints."""
        endpoints = tuple(connect) if connect else zcfg.connect
        return cls(zenoh_config_json(mode=zcfg.mode, connect=endpoints, listen=zcfg.listen,
                                     multicast_scouting=zcfg.multicast_scouting,
                                     tls=tls_dict(zcfg.tls), open_timeout_ms=open_timeout_ms))

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _publisher(self, key: str, reliable: bool) -> Any:
        z = self._zenoh
        with self._lock:
            pub = self._publishers.get((key, reliable))
            if pub is None:
                pub = self.session.declare_publisher(
                    key,
                    encoding=z.Encoding.APPLICATION_JSON,
                    congestion_control=z.CongestionControl.BLOCK if reliable else z.CongestionControl.DROP,
                    priority=z.Priority.INTERACTIVE_HIGH if reliable else z.Priority.DATA,
                )
                self._publishers[(key, reliable)] = pub
            return pub

    def publish(self, key: str, msg: BaseModel, *, reliable: bool = False) -> None:
        self._publisher(key, reliable).put(msg.model_dump_json())

    def publish_bytes(self, key: str, data: bytes, *, encoding: str) -> None:
        self.session.put(key, data, encoding=encoding)

    def subscribe(self, key: str, model: type[M], callback: Callable[[M], None], *,
                  max_bytes: int | None = None) -> Handle:
        def on_sample(sample: Any) -> None:
            try:
                size = len(sample.payload)
            except Exception:
                size = 0
            if max_bytes is not None and size > max_bytes:  # refused before the bytes are even copied
                _reject(key, model.__name__, f"payload of {size} bytes is over the limit of {max_bytes}",
                        self.rejected, self._warned)
                return
            msg = _decode(model, key, sample.payload.to_bytes(), self.rejected, self._warned, max_bytes)
            if msg is not None:
                try:
                    callback(msg)
                except Exception:
                    log.exception("subscriber callback for %s failed", key)

        return _ZHandle(self.session.declare_subscriber(key, on_sample))

    def subscribe_bytes(self, key: str, callback: Callable[[bytes], None], *,
                        max_bytes: int | None = None) -> Handle:
        """Raw payloads (e.g. the JPEG preview), undecoded, to `callback`; oversize ones refused."""
        return self.subscribe_keyed(key, lambda _key, data: callback(data), max_bytes=max_bytes)

    def queryable(self, key: str, handler: QueryHandler, *, max_bytes: int | None = None) -> Handle:
        z = self._zenoh

        def on_query(query: Any) -> None:
            with query:
                try:
                    size = len(query.payload) if query.payload is not None else 0
                    if max_bytes is not None and size > max_bytes:  # refused before the bytes are copied
                        _reject(key, "query", f"payload of {size} bytes is over the limit of {max_bytes}",
                                self.rejected, self._warned)
                        query.reply_err(f"query payload over {max_bytes} bytes")
                        return
                    payload = query.payload.to_bytes() if query.payload is not None else None
                    reply = handler(str(query.parameters), payload)
                except Exception as e:
                    log.exception("queryable %s failed", key)
                    query.reply_err(f"error: {e}")
                    return
                if isinstance(reply, bytes):
                    query.reply(key, reply, encoding=z.Encoding.APPLICATION_OCTET_STREAM)
                elif reply is not None:
                    query.reply(key, reply.model_dump_json(), encoding=z.Encoding.APPLICATION_JSON)

        return _ZHandle(self.session.declare_queryable(key, on_query))

    def _ok_replies(self, key: str, timeout_s: float, payload: BaseModel | None):  # noqa: ANN202 (zenoh payloads)
        """The payloads of a query's good replies; an error reply is logged and skipped."""
        kwargs: dict[str, Any] = {"timeout": timeout_s}
        if payload is not None:
            kwargs["payload"] = payload.model_dump_json()
        for reply in self.session.get(key, **kwargs):
            if reply.ok is None:
                log.debug("query %s: error reply %s", key, reply.err.payload.to_string())
                continue
            yield reply.ok.payload

    def query(self, key: str, model: type[M], *, timeout_s: float = 1.0,
              payload: BaseModel | None = None, max_bytes: int | None = None) -> list[M]:
        out: list[M] = []
        for body in self._ok_replies(key, timeout_s, payload):
            msg = _decode(model, key, body.to_bytes(), self.rejected, self._warned, max_bytes)
            if msg is not None:
                out.append(msg)
        return out

    def query_bytes(self, key: str, *, timeout_s: float = 1.0, payload: BaseModel | None = None,
                    max_bytes: int | None = None) -> list[bytes]:
        """Raw replies (e.g. a JPEG); an error reply or one over `max_bytes` is dropped (logged)."""
        out: list[bytes] = []
        for body in self._ok_replies(key, timeout_s, payload):
            if max_bytes is not None and len(body) > max_bytes:
                _reject(key, "bytes reply", f"reply of {len(body)} bytes is over the limit of {max_bytes}",
                        self.rejected, self._warned)
                continue
            out.append(body.to_bytes())
        return out

    def liveliness_token(self, key: str) -> Handle:
        return _ZHandle(self.session.liveliness().declare_token(key))

    def subscribe_keyed(self, key: str, callback: Callable[[str, bytes], None], *,
                        max_bytes: int | None = None) -> Handle:
        """Raw payloads with the key each came on (a wildcard subscription: the recorder)."""
        def on_sample(sample: Any) -> None:
            try:
                size = len(sample.payload)
                if max_bytes is not None and size > max_bytes:
                    _reject(key, "bytes", f"payload of {size} bytes is over the limit of {max_bytes}",
                            self.rejected, self._warned)
                    return
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:
                log.exception("subscriber callback for %s failed", key)

        return _ZHandle(self.session.declare_subscriber(key, on_sample))

    def watch_liveliness(self, key: str, callback: Callable[[str, bool], None]) -> Handle:
        """`callback(token_key, alive)` for every token matching `key`: those alive now (history),
        then every appearance and disappearance."""
        z = self._zenoh

        def on_sample(sample: Any) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == z.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback for %s failed", key)

        return _ZHandle(self.session.liveliness().declare_subscriber(key, on_sample, history=True))

    def close(self) -> None:
        with self._lock:
            pubs, self._publishers = list(self._publishers.values()), {}
        for p in pubs:
            _ZHandle(p).undeclare()
        try:
            if not self.session.is_closed():
                self.session.close()
        except Exception as e:
            log.debug("close: %s", e)


# ----------------------------------------------------------------------------- in memory


def _key_matches(pattern: str, key: str) -> bool:
    """Key-expression match for the subset we use: `*` = one chunk, `**` = any chunks."""
    p, k = pattern.split("/"), key.split("/")

    def rec(i: int, j: int) -> bool:
        if i == len(p):
            return j == len(k)
        if p[i] == "**":
            return any(rec(i + 1, jj) for jj in range(j, len(k) + 1))
        return j < len(k) and (p[i] == k[j] or (p[i] != "**" and fnmatch.fnmatchcase(k[j], p[i]))) and rec(i + 1, j + 1)

    return rec(0, 0)


key_matches = _key_matches  # the public name (the recorder's and the replayer's --key filters)


class _MemHandle:
    def __init__(self, registry: list[Any], entry: Any) -> None:
        self._registry, self._entry = registry, entry

    def undeclare(self) -> None:
        if self._entry in self._registry:
            self._registry.remove(self._entry)


class _MemToken:
    """A liveliness token of the in-memory bus: its watchers see it go when it is undeclared."""

    def __init__(self, bus: InMemoryBus, key: str) -> None:
        self._bus, self._key = bus, key

    def undeclare(self) -> None:
        if self._key in self._bus.tokens:
            self._bus.tokens.remove(self._key)
            for pattern, cb in list(self._bus._watchers):
                if _key_matches(pattern, self._key):
                    cb(self._key, False)


class InMemoryBus:
    """A synchronous in-process bus for unit tests: scripted input, captured output.

    `published` records every (key, json bytes) in order. Callbacks run in the publisher's thread.
    """

    def __init__(self) -> None:
        self.published: list[tuple[str, bytes]] = []
        self.rejected: collections.Counter[str] = collections.Counter()
        self._warned: set[str] = set()
        self._subs: list[tuple[str, Callable[[str, bytes], None]]] = []
        self._queryables: list[tuple[str, QueryHandler]] = []
        self.tokens: list[str] = []
        self._watchers: list[tuple[str, Callable[[str, bool], None]]] = []

    def __enter__(self) -> InMemoryBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def inject(self, key: str, data: bytes) -> None:
        """Deliver raw bytes as if a remote publisher had sent them."""
        for pattern, cb in list(self._subs):
            if _key_matches(pattern, key):
                cb(key, data)

    def publish(self, key: str, msg: BaseModel, *, reliable: bool = False) -> None:
        data = msg.model_dump_json().encode()
        self.published.append((key, data))
        self.inject(key, data)

    def publish_bytes(self, key: str, data: bytes, *, encoding: str) -> None:
        self.published.append((key, data))
        self.inject(key, data)

    def subscribe(self, key: str, model: type[M], callback: Callable[[M], None], *,
                  max_bytes: int | None = None) -> Handle:
        def on_data(k: str, data: bytes) -> None:
            msg = _decode(model, key, data, self.rejected, self._warned, max_bytes)
            if msg is not None:
                callback(msg)

        entry = (key, on_data)
        self._subs.append(entry)
        return _MemHandle(self._subs, entry)

    def subscribe_bytes(self, key: str, callback: Callable[[bytes], None], *,
                        max_bytes: int | None = None) -> Handle:
        def on_data(k: str, data: bytes) -> None:
            if max_bytes is not None and len(data) > max_bytes:
                _reject(key, "bytes", f"payload of {len(data)} bytes is over the limit of {max_bytes}",
                        self.rejected, self._warned)
                return
            callback(data)

        entry = (key, on_data)
        self._subs.append(entry)
        return _MemHandle(self._subs, entry)

    def queryable(self, key: str, handler: QueryHandler, *, max_bytes: int | None = None) -> Handle:
        def guarded(params: str, body: bytes | None) -> BaseModel | None:
            if max_bytes is not None and body is not None and len(body) > max_bytes:
                _reject(key, "query", f"payload of {len(body)} bytes is over the limit of {max_bytes}",
                        self.rejected, self._warned)
                return None
            return handler(params, body)

        entry = (key, guarded)
        self._queryables.append(entry)
        return _MemHandle(self._queryables, entry)

    def query(self, key: str, model: type[M], *, timeout_s: float = 1.0,
              payload: BaseModel | None = None, max_bytes: int | None = None) -> list[M]:
        out = []
        body = payload.model_dump_json().encode() if payload is not None else None
        for pattern, handler in list(self._queryables):
            if _key_matches(pattern, key) or _key_matches(key, pattern):
                reply = handler("", body)
                if isinstance(reply, BaseModel):
                    msg = _decode(model, key, reply.model_dump_json().encode(), self.rejected, self._warned,
                                  max_bytes)
                    if msg is not None:
                        out.append(msg)
        return out

    def query_bytes(self, key: str, *, timeout_s: float = 1.0, payload: BaseModel | None = None,
                    max_bytes: int | None = None) -> list[bytes]:
        out = []
        body = payload.model_dump_json().encode() if payload is not None else None
        for pattern, handler in list(self._queryables):
            if _key_matches(pattern, key) or _key_matches(key, pattern):
                reply = handler("", body)
                if isinstance(reply, bytes) and (max_bytes is None or len(reply) <= max_bytes):
                    out.append(reply)
        return out

    def liveliness_token(self, key: str) -> Handle:
        self.tokens.append(key)
        for pattern, cb in list(self._watchers):
            if _key_matches(pattern, key):
                cb(key, True)
        return _MemToken(self, key)

    def watch_liveliness(self, key: str, callback: Callable[[str, bool], None]) -> Handle:
        entry = (key, callback)
        self._watchers.append(entry)
        for token in list(self.tokens):
            if _key_matches(key, token):
                callback(token, True)
        return _MemHandle(self._watchers, entry)

    def subscribe_keyed(self, key: str, callback: Callable[[str, bytes], None], *,
                        max_bytes: int | None = None) -> Handle:
        def on_data(k: str, data: bytes) -> None:
            if max_bytes is None or len(data) <= max_bytes:
                callback(k, data)

        entry = (key, on_data)
        self._subs.append(entry)
        return _MemHandle(self._subs, entry)

    def close(self) -> None:
        self._subs.clear()
        self._queryables.clear()
