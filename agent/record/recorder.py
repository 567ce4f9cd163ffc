"""`pickcell record`: the cell's traffic into MCAP, and the failed-job snapshot service.

    pickcell record --config cell.toml --out cell-1.mcap [--duration-s 60] [--key 'pickcell/cell-1/**']
    pickcell record --config cell.toml --snapshot-s 20      # beside the robot agent: job-<id>.mcap per failed job

The bus callbacks only stamp the receive time and queue (`Tap`); one thread owns the files: it
writes each entry to the recording (`McapSink`) and to the snapshot ring buffer (`Snapshotter`),
closes a chunk every `[record] chunk_flush_s` and writes the snapshots that are due. SIGINT or
SIGTERM ends it with the file's summary written; so does `--duration-s`.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from agent.record.channels import Entry
from agent.record.snapshot import Snapshotter
from agent.record.writer import McapSink
from schemas.bus import Bus, Handle
from schemas.config import CellConfig
from schemas.errors import BusError, ConfigError

log = logging.getLogger(__name__)

POLL_S = 0.05


def default_keys(cell_id: str) -> list[str]:
    return [f"pickcell/{cell_id}/**"]


def token_keys(key_exprs: Sequence[str]) -> list[str]:
    """Where to watch liveliness tokens for each recorded key: a whole cell (`pickcell/<cell>/**`)
    has its tokens under `pickcell/<cell>/alive/**` (the one place the deploy ACL lets a recorder watch)."""
    out = []
    for k in key_exprs:
        parts = k.split("/")
        out.append(f"{parts[0]}/{parts[1]}/alive/**" if len(parts) == 3 and parts[0] == "pickcell" and parts[2] == "**"
                   else k)
    return out


class Tap:
    """Subscribes the keys (samples and liveliness tokens) and queues what arrives, stamped."""

    def __init__(self, bus: Bus, key_exprs: Sequence[str], max_bytes: int) -> None:
        self.bus, self.key_exprs, self.max_bytes = bus, list(key_exprs), max_bytes
        self.queue: queue.SimpleQueue[Entry] = queue.SimpleQueue()
        self._handles: list[Handle] = []

    def _sample(self, key: str, data: bytes) -> None:
        self.queue.put(Entry(time.time_ns(), key, data))

    def _token(self, key: str, alive: bool) -> None:
        self.queue.put(Entry(time.time_ns(), key, b"", "alive" if alive else "gone"))

    def start(self) -> None:
        for k, tk in zip(self.key_exprs, token_keys(self.key_exprs), strict=True):
            try:
                self._handles.append(self.bus.subscribe_keyed(k, self._sample, max_bytes=self.max_bytes))
                self._handles.append(self.bus.watch_liveliness(tk, self._token))
            except BusError:
                raise
            except Exception as e:  # zenoh refuses a malformed key expression
                self.close()
                raise ConfigError(f"--key {k!r} is not a valid key expression: {str(e).split(' at /', 1)[0]}") from None

    def close(self) -> None:
        for h in self._handles:
            h.undeclare()
        self._handles.clear()


class RecorderService:
    """The writer thread's loop over a `Tap`: a recording file, snapshots, or both."""

    def __init__(self, tap: Tap, *, sink: McapSink | None = None, snapshots: Snapshotter | None = None) -> None:
        if sink is None and snapshots is None:
            raise ConfigError("nothing to record: give --out FILE.mcap and/or --snapshot-s S")
        self.tap, self.sink, self.snapshots = tap, sink, snapshots
        self.entries = 0

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        deadline = None if duration_s is None else time.monotonic() + duration_s
        q = self.tap.queue
        try:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                try:
                    entry = q.get(timeout=POLL_S)
                except queue.Empty:
                    entry = None
                while entry is not None:
                    self._one(entry)
                    try:
                        entry = q.get_nowait()
                    except queue.Empty:
                        entry = None
                if self.sink is not None:
                    self.sink.tick()
                if self.snapshots is not None:
                    self.snapshots.tick(time.time_ns())
        finally:
            self.tap.close()
            while True:  # what arrived before the subscriptions closed is kept
                try:
                    self._one(q.get_nowait())
                except queue.Empty:
                    break
            if self.snapshots is not None:
                self.snapshots.flush()
            if self.sink is not None:
                self.sink.close()

    def _one(self, entry: Entry) -> None:
        self.entries += 1
        if self.sink is not None:
            self.sink.write(entry)
        if self.snapshots is not None:
            self.snapshots.offer(entry)


def snapshot_dir(cfg: CellConfig) -> Path:
    """`<journal dir>/jobs`: beside the robot agent's journal (`[pick] journal_path`)."""
    return Path(cfg.pick.journal_path).expanduser().parent / "jobs"


def describer(cfg: CellConfig, config_path: Path | None, endpoints: list[str], key_exprs: list[str]):
    config_bytes = config_path.read_bytes() if config_path is not None else None

    def describe(sink: McapSink) -> None:
        sink.describe(cell_id=cfg.cell.id, endpoints=endpoints, keys=key_exprs,
                      config_name=config_path.name if config_path is not None else None, config_bytes=config_bytes)

    return describe


def _announce(bus: Bus, cell_id: str) -> Handle | None:
    """The recorder's liveliness token, declared once it is subscribed (`pickcell sim` waits for it)."""
    from schemas import keys

    try:
        return bus.liveliness_token(keys.alive_key(cell_id, "record", "mcap"))
    except Exception as e:  # an ACL without token rights: recording goes on without it
        log.info("no liveliness token for the recorder: %s", e)
        return None


def run_record(config_path: Path | None, *, connect: list[str], out: Path | None, duration_s: float | None,
               key_exprs: list[str], snapshot_s: float | None, tls_dir: Path | None = None,
               identity: str | None = None, stop: threading.Event | None = None) -> int:
    """`pickcell record` until SIGINT/SIGTERM or `--duration-s`."""
    import signal

    from schemas.config import load_config
    from schemas.tls import open_bus

    cfg = load_config(config_path)
    if out is None and snapshot_s is None:
        raise ConfigError("nothing to record: give --out FILE.mcap and/or --snapshot-s S")
    if duration_s is not None and duration_s <= 0:
        raise ConfigError(f"--duration-s must be > 0, got {duration_s}")
    if snapshot_s is not None and not 0 < snapshot_s <= 600:
        raise ConfigError(f"--snapshot-s must be in (0, 600], got {snapshot_s}")
    if out is not None and out.is_dir():
        raise ConfigError(f"--out {out} is a directory: give a file name, e.g. {out / (cfg.cell.id + '.mcap')}")
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    key_exprs = key_exprs or default_keys(cfg.cell.id)
    endpoints = list(connect or cfg.zenoh.connect)
    describe = describer(cfg, Path(config_path) if config_path else None, endpoints, key_exprs)
    rc = cfg.record
    max_bytes = max(cfg.limits.preview_bytes, cfg.limits.detection_frame_bytes)
    with open_bus(cfg.zenoh, connect=connect, tls_dir=tls_dir, identity=identity) as bus:
        tap = Tap(bus, key_exprs, max_bytes)
        sink = None
        if out is not None:
            sink = McapSink(out, chunk_flush_s=rc.chunk_flush_s, frame_id=cfg.camera.id)
            describe(sink)
        snaps = None
        if snapshot_s is not None:
            snaps = Snapshotter(snapshot_dir(cfg), snapshot_s=snapshot_s, after_s=rc.after_s, describe=describe,
                                frame_id=cfg.camera.id)
        service = RecorderService(tap, sink=sink, snapshots=snaps)
        try:
            tap.start()
        except Exception:
            if sink is not None:  # nothing was recorded: leave no empty file behind
                sink.close()
                sink.path.unlink(missing_ok=True)
            raise
        token = _announce(bus, cfg.cell.id)
        log.warning("recording %s%s%s", ", ".join(key_exprs), f" into {out}" if out else "",
                    f"; failed-job snapshots of {snapshot_s:.0f} s into {snapshot_dir(cfg)}" if snapshot_s else "")
        try:
            service.run(stop, duration_s)
        finally:
            if token is not None:
                token.undeclare()
    log.warning("recorded %d messages%s", service.entries, f" into {out}" if out else "")
    return 0
