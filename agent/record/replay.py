"""`pickcell replay FILE.mcap`: re-publish a recording with its recorded spacing.

    pickcell replay cell-1.mcap --connect tcp/127.0.0.1:7447 --rate 2 --cell-id cell-9 --key 'pickcell/*/vision/**'

Messages go out in log-time order, each at `t0 + (log_time - first log_time) / rate`. With
`--cell-id` the keys' cell chunk and the payloads' `cell_id` are rewritten; every JSON message's
`stamp_ns` is re-stamped to the moment it is re-published, so agents take the frames as fresh (the
order and the relative spacing are kept). Previews go out as the JPEG bytes they were; liveliness
tokens are declared and withdrawn again at their recorded moments. It ends when the file does
(`--loop`: starts over).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from agent.record.channels import cell_of, decode, kind_of_schema, restamp, rewrite_cell
from schemas.bus import Bus, Handle, key_matches
from schemas.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Recorded:
    """One message of a recording: its channel's topic and kind, its times and bytes."""

    topic: str
    kind: str
    schema: str
    log_ns: int
    publish_ns: int
    data: bytes


@dataclass
class Recording:
    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)

    def messages(self) -> Iterator[Recorded]:
        """Every message in log-time order (a file cut short is read up to its last complete chunk)."""
        from mcap.exceptions import McapError
        from mcap.reader import NonSeekingReader, make_reader

        with open(self.path, "rb") as f:
            try:
                make_reader(f).get_summary()  # a file closed cleanly: its indexes give log-time order
                f.seek(0)
                it = make_reader(f).iter_messages(log_time_order=True)
            except (McapError, EOFError, ValueError):  # cut short (killed recorder): stream it, in arrival order
                f.seek(0)
                it = NonSeekingReader(f).iter_messages(log_time_order=False)
            try:
                for schema, channel, msg in it:
                    name = schema.name if schema is not None else ""
                    yield Recorded(channel.topic, channel.metadata.get("pickcell.kind") or kind_of_schema(name),
                                   name, msg.log_time, msg.publish_time, msg.data)
            except (McapError, EOFError, ValueError) as e:
                log.warning("%s ends early (%s): read up to its last complete chunk", self.path, e or "end of file")


def open_recording(path: Path) -> Recording:
    """The file's metadata and attachments; its messages are read lazily (`Recording.messages`)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"recording not found: {path}")
    rec = Recording(path)
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for m in reader.iter_metadata():
                rec.metadata[m.name] = dict(m.metadata)
            for a in reader.iter_attachments():
                rec.attachments[a.name] = bytes(a.data)
    except (McapError, EOFError, ValueError, OSError) as e:
        if not rec.metadata and not rec.attachments:
            log.debug("%s: no summary (%s): reading it as a stream", path, e)
            rec.metadata, rec.attachments = _stream_meta(path)
    except Exception as e:  # not an MCAP file at all
        raise ConfigError(f"{path} is not a readable MCAP file: {e}") from None
    return rec


def _stream_meta(path: Path) -> tuple[dict[str, dict[str, str]], dict[str, bytes]]:
    """Metadata and attachments of a file without a summary (cut short), read as a stream."""
    from mcap.reader import NonSeekingReader

    meta: dict[str, dict[str, str]] = {}
    att: dict[str, bytes] = {}
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for m in reader.iter_metadata():
                meta[m.name] = dict(m.metadata)
        except Exception as e:
            log.debug("%s: %s", path, e)
    with open(path, "rb") as f:
        try:
            for a in NonSeekingReader(f).iter_attachments():
                att[a.name] = bytes(a.data)
        except Exception as e:
            log.debug("%s: %s", path, e)
    return meta, att


class Replayer:
    def __init__(self, bus: Bus, recording: Recording, *, rate: float = 1.0, cell_id: str | None = None,
                 key_exprs: Sequence[str] = (), loop: bool = False) -> None:
        if not rate > 0:
            raise ConfigError(f"--rate must be > 0, got {rate}")
        self.bus, self.rec, self.rate, self.cell_id = bus, recording, rate, cell_id
        self.key_exprs, self.loop = list(key_exprs), loop
        self.sent: collections.Counter[str] = collections.Counter()
        self._tokens: dict[str, Handle] = {}

    def _selected(self, topic: str) -> bool:
        if not self.key_exprs:
            return True
        out = rewrite_cell(topic, self.cell_id) if self.cell_id else topic
        return any(key_matches(k, topic) or key_matches(k, out) for k in self.key_exprs)

    def run(self, stop: threading.Event | None = None) -> int:
        """Publish until the file ends (or `stop`); returns the number of messages sent."""
        stop = stop or threading.Event()
        try:
            while True:
                self._once(stop)
                if not self.loop or stop.is_set():
                    break
        finally:
            for h in self._tokens.values():
                h.undeclare()
            self._tokens.clear()
        return sum(self.sent.values())

    def _once(self, stop: threading.Event) -> None:
        t0 = time.monotonic()
        first: int | None = None
        for m in self.rec.messages():
            if stop.is_set():
                return
            entry = decode(m.kind, m.topic, m.data)
            if entry is None:
                continue
            topic = entry.key if m.kind == "alive" else m.topic
            if not self._selected(topic):
                continue
            first = m.log_ns if first is None else first
            due = t0 + (m.log_ns - first) / 1e9 / self.rate
            wait_s = due - time.monotonic()
            if wait_s > 0 and stop.wait(wait_s):  # the recorded spacing (the pacing itself, not a sync)
                return
            key = rewrite_cell(topic, self.cell_id) if self.cell_id else topic
            self._send(m.kind, key, entry.data, entry.kind)

    def _send(self, kind: str, key: str, data: bytes, entry_kind: str) -> None:
        if kind == "alive":
            if entry_kind == "alive" and key not in self._tokens:
                self._tokens[key] = self.bus.liveliness_token(key)
            elif entry_kind == "gone" and key in self._tokens:
                self._tokens.pop(key).undeclare()
            self.sent[key] += 1
            return
        if kind == "image":
            self.bus.publish_bytes(key, data, encoding="image/jpeg")
        elif kind == "raw":
            self.bus.publish_bytes(key, data, encoding="application/octet-stream")
        else:
            self.bus.publish_bytes(key, restamp(data, self.cell_id, time.time_ns()), encoding="application/json")
        self.sent[key] += 1


def recorded_cell(rec: Recording) -> str | None:
    meta = rec.metadata.get("pickcell", {})
    if meta.get("cell_id"):
        return meta["cell_id"]
    for m in rec.messages():
        c = cell_of(m.topic)
        if c is not None:
            return c
    return None


def run_replay(path: Path, *, connect: list[str], rate: float, cell_id: str | None, key_exprs: list[str],
               loop: bool, explain: bool, config_path: Path | None = None, tls_dir: Path | None = None,
               identity: str | None = None) -> int:
    """`pickcell replay` (and `--explain`, offline)."""
    import signal

    from schemas import keys as keys_mod

    if not rate > 0:
        raise ConfigError(f"--rate must be > 0, got {rate}")
    rec = open_recording(path)
    if explain:
        from agent.record.explain import explain_recording

        print(explain_recording(rec), flush=True)
        return 0
    if cell_id is not None:
        keys_mod.detections_key(cell_id)  # refuses an unsafe cell id with a clear error
    from schemas.config import load_config
    from schemas.tls import open_bus

    cfg = load_config(config_path)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    with open_bus(cfg.zenoh, connect=connect, tls_dir=tls_dir, identity=identity) as bus:
        n = Replayer(bus, rec, rate=rate, cell_id=cell_id, key_exprs=key_exprs, loop=loop).run(stop)
    log.warning("replayed %d messages from %s%s", n, path, f" as cell {cell_id}" if cell_id else "")
    return 0
