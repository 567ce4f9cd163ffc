"""The MCAP file of a recording: schemas and channels registered as they first appear, chunked
and zstd-compressed (the `mcap` package's Writer), the cell config as an attachment and metadata.

A chunk is closed and flushed to the OS at least every `chunk_flush_s` (and when it reaches
`chunk_size` bytes), so a recorder killed outright leaves a file readable up to its last chunk;
`close()` writes the summary (statistics, chunk and message indexes) that a clean stop leaves.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import IO

from agent.record.channels import ChannelSpec, Entry, encode, spec_for
from schemas.errors import PickcellError

log = logging.getLogger(__name__)

PROFILE = ""  # no ROS profile: JSON messages with JSON Schemas
LIBRARY = "pickcell"


def pickcell_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pickcell")
    except PackageNotFoundError:
        return "unknown"


class McapSink:
    """One open MCAP file. Not thread-safe: one writer thread owns it."""

    def __init__(self, path: Path, *, chunk_size: int = 1024 * 1024, chunk_flush_s: float = 1.0,
                 frame_id: str = "camera") -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as e:
            raise PickcellError(f"cannot write {self.path}: {e.strerror}") from None
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library=f"{LIBRARY} {pickcell_version()}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.frame_id = frame_id
        self.chunk_flush_s = chunk_flush_s
        self._last_flush = time.monotonic()
        self.messages = 0
        self.closed = False

    def describe(self, *, cell_id: str, endpoints: list[str], keys: list[str], config_name: str | None,
                 config_bytes: bytes | None, extra: dict[str, str] | None = None) -> None:
        """Metadata `pickcell` (version, cell id, endpoints, keys) and the config as an attachment."""
        meta = {"version": pickcell_version(), "cell_id": cell_id, "endpoints": json.dumps(endpoints),
                "keys": json.dumps(keys), **(extra or {})}
        self._w.add_metadata("pickcell", meta)
        if config_bytes is not None:
            now = time.time_ns()
            self._w.add_attachment(create_time=now, log_time=now, name=config_name or "cell.toml",
                                   media_type="application/toml", data=config_bytes)

    def _channel(self, spec: ChannelSpec) -> int:
        cid = self._channels.get(spec.topic)
        if cid is None:
            sid = self._schemas.get(spec.schema_name)
            if sid is None:
                sid = self._w.register_schema(name=spec.schema_name, encoding="jsonschema", data=spec.schema_data)
                self._schemas[spec.schema_name] = sid
            cid = self._w.register_channel(topic=spec.topic, message_encoding="json", schema_id=sid,
                                           metadata={"pickcell.kind": spec.kind})
            self._channels[spec.topic] = cid
            self._seq[cid] = 0
        return cid

    def write(self, entry: Entry) -> None:
        spec = spec_for(entry)
        cid = self._channel(spec)
        publish_ns, data = encode(entry, spec, self.frame_id)
        self._seq[cid] += 1
        try:
            self._w.add_message(channel_id=cid, log_time=entry.log_ns, data=data, publish_time=publish_ns,
                                sequence=self._seq[cid])
        except OSError as e:  # disk full, the file's device gone: a clear end, not a traceback
            raise PickcellError(f"cannot write {self.path}: {e.strerror or e}") from None
        self.messages += 1

    def tick(self, now_s: float | None = None) -> None:
        """Close the chunk in progress when it is `chunk_flush_s` old (bounded loss on a kill)."""
        now_s = time.monotonic() if now_s is None else now_s
        if now_s - self._last_flush >= self.chunk_flush_s:
            self._last_flush = now_s
            try:
                self._w.flush()
            except OSError as e:
                raise PickcellError(f"cannot write {self.path}: {e.strerror or e}") from None

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._w.finish()
        except OSError as e:
            log.error("cannot finish %s: %s (it is readable up to its last chunk)", self.path, e.strerror or e)
        finally:
            try:
                self._f.close()
            except OSError as e:
                log.error("cannot close %s: %s", self.path, e.strerror or e)
        log.info("recording %s closed: %d messages on %d channels", self.path, self.messages, len(self._channels))
