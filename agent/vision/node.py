"""The vision agent: FrameSource -> Pipeline -> Bus (`pickcell vision`).

What it serves, on the keys of `schemas.keys`:

- `detections_key(cell)`: one `DetectionFrame` per processed frame, latest-wins (congestion DROP:
  a consumer only wants the newest pose, and a slow link must not stall the camera).
- `latest_key(cell)` (queryable): the newest frame holding at least one *settled* detection. Until
  there is one the queryable sends **no reply**, so a querier gets an empty list (a timeout with
  no answer, never a fake frame).
- `preview_key(cell)`: the annotated image as JPEG (encoding `image/jpeg`) at <= `vision.preview_hz`;
  with `--preview-dir` the same previews are saved there (the newest `vision.preview_keep` kept).
- `alive_key(cell, "vision", camera_id)`: a liveliness token while the agent runs.

A camera that fails (it does not open, or `read()` raises `CameraError`) is closed and reopened
with exponential back-off from `vision.camera_retry_initial_s` up to `vision.camera_retry_max_s`;
every failure is logged and counted in `AgentStats.camera_failures`, nothing is published meanwhile,
and the agent keeps serving (token, queryable). The capture loop never waits on the bus: frames go
through a small outbox to a publisher thread, which also encodes the previews.
"""

from __future__ import annotations

import collections
import logging
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from pydantic import ValidationError

from agent.vision.camera.base import Frame, FrameSource
from schemas import keys
from schemas.bus import Bus, Handle
from schemas.config import CellConfig, load_config
from schemas.errors import CameraError, PickcellError
from schemas.procs import Backoff
from schemas.vision import DetectionFrame

log = logging.getLogger(__name__)

PREVIEW_ENCODING = "image/jpeg"


class FramePipeline(Protocol):
    """What the agent needs of `agent.vision.pipeline.Pipeline`."""

    def process(self, frame: Frame) -> DetectionFrame: ...

    def annotate(self, image_bgr: np.ndarray, msg: DetectionFrame) -> np.ndarray: ...


@dataclass
class AgentStats:
    """Counters of one run (each is written by one thread only)."""

    frames_processed: int = 0  # frames read and run through the pipeline
    frames_published: int = 0  # DetectionFrames handed to the bus
    frames_dropped: int = 0  # DetectionFrames dropped because the bus fell behind (outbox full)
    settled_frames: int = 0  # frames holding a settled detection (candidates for `latest`)
    camera_failures: int = 0  # failed opens + failed reads
    camera_opens: int = 0  # successful opens (1 + reopens after failures)
    process_errors: int = 0  # frames the pipeline rejected (PickcellError)
    publish_errors: int = 0
    previews_published: int = 0
    previews_saved: int = 0


def has_settled(msg: DetectionFrame) -> bool:
    return any(d.settled for d in msg.detections)


class _Outbox:
    """Bounded FIFO of frames for the publisher thread plus a one-slot preview (latest wins)."""

    def __init__(self, size: int) -> None:
        self._frames: collections.deque[DetectionFrame] = collections.deque()
        self._size = size
        self._preview: tuple[np.ndarray, DetectionFrame] | None = None
        self._cond = threading.Condition()
        self._closed = False

    def put_frame(self, msg: DetectionFrame) -> bool:
        """Queue a frame; returns False when the oldest queued frame had to be dropped."""
        with self._cond:
            dropped = len(self._frames) >= self._size
            if dropped:
                self._frames.popleft()
            self._frames.append(msg)
            self._cond.notify()
            return not dropped

    def put_preview(self, image_bgr: np.ndarray, msg: DetectionFrame) -> None:
        with self._cond:
            self._preview = (image_bgr, msg)
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()

    def get(self) -> tuple[DetectionFrame | None, tuple[np.ndarray, DetectionFrame] | None] | None:
        """Wait for work: (frame or None, preview or None); None once closed and drained."""
        with self._cond:
            while not self._frames and self._preview is None and not self._closed:
                self._cond.wait()
            if not self._frames and self._preview is None:
                return None
            frame = self._frames.popleft() if self._frames else None
            preview, self._preview = self._preview, None
            return frame, preview


class VisionAgent:
    """Runs a FrameSource through the pipeline and serves the results on a Bus.

    `source` is a FrameSource, or a callable that opens one (then a failed camera is closed and
    reopened; a plain FrameSource is only read again). `pipeline` defaults to
    `agent.vision.pipeline.Pipeline(cfg)`. `clock` (monotonic seconds) drives the rate limits.
    """

    def __init__(self, cfg: CellConfig, source: FrameSource | Callable[[], FrameSource], bus: Bus, *,
                 pipeline: FramePipeline | None = None, preview_dir: Path | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.bus = bus
        if hasattr(source, "read"):
            self._source: FrameSource | None = source  # type: ignore[assignment]
            self._opener: Callable[[], FrameSource] | None = None
        else:
            self._source, self._opener = None, source  # type: ignore[assignment]
        if pipeline is None:
            from agent.vision.pipeline import Pipeline

            pipeline = Pipeline(cfg)
        self.pipeline = pipeline
        self.preview_dir = preview_dir
        self._clock = clock
        self.stats = AgentStats()
        self._latest_settled: DetectionFrame | None = None
        self._cell = cfg.cell.id
        self.detections_key = keys.detections_key(self._cell)
        self.latest_key = keys.latest_key(self._cell)
        self.preview_key = keys.preview_key(self._cell)
        self.alive_key = keys.alive_key(self._cell, "vision", cfg.camera.id)
        self._saved_previews: collections.deque[Path] = collections.deque()
        self.camera_ok = False  # True while frames come in

    # ------------------------------------------------------------------ queries

    def latest(self) -> DetectionFrame | None:
        """The newest frame holding a settled detection, or None before there is one."""
        return self._latest_settled

    def _on_latest_query(self, parameters: str, payload: bytes | None) -> DetectionFrame | None:
        return self._latest_settled  # None: no reply (see the module docstring)

    # ------------------------------------------------------------------ main loop

    def run(self, stop: threading.Event | None = None, max_frames: int | None = None) -> AgentStats:
        """Capture, process and publish until `stop` is set, `max_frames` frames have been
        processed, or a finite source ends. Closes the source (not the bus) on the way out."""
        stop = stop or threading.Event()
        vcfg = self.cfg.vision
        handles: list[Handle] = [self.bus.liveliness_token(self.alive_key),
                                 self.bus.queryable(self.latest_key, self._on_latest_query,
                                                    max_bytes=self.cfg.limits.query_bytes)]
        outbox = _Outbox(vcfg.outbox_size)
        publisher = threading.Thread(target=self._publish_loop, args=(outbox,), name="vision-publisher", daemon=True)
        publisher.start()
        period_s = 1.0 / vcfg.max_rate_hz
        preview_period_s = 1.0 / vcfg.preview_hz if vcfg.preview_hz > 0 else None
        next_due_s = self._clock()
        next_preview_s = next_due_s
        backoff = Backoff(vcfg.camera_retry_initial_s, vcfg.camera_retry_max_s)
        failing = False
        log.info("vision agent %s/%s: publishing on %s, latest on %s, preview on %s",
                 self._cell, self.cfg.camera.id, self.detections_key, self.latest_key, self.preview_key)
        try:
            while not stop.is_set() and (max_frames is None or self.stats.frames_processed < max_frames):
                try:
                    frame = self._read()
                except CameraError as e:
                    self.stats.camera_failures += 1
                    self.camera_ok = False
                    if self._opener is not None:
                        self._close_source()
                    delay_s = backoff.next_s()
                    log.warning("camera %s failed: %s; retrying in %.2f s (camera failures so far: %d)",
                                self.cfg.camera.id, e, delay_s, self.stats.camera_failures)
                    failing = True
                    stop.wait(delay_s)
                    continue
                except StopIteration:
                    if vcfg.loop_source and self._opener is not None:
                        log.info("source ended; reopening it (vision.loop_source)")
                        self._close_source()
                        continue
                    log.info("source ended after %d frames", self.stats.frames_processed)
                    break
                if failing:
                    log.warning("camera %s is back after %d failures", self.cfg.camera.id, self.stats.camera_failures)
                    failing = False
                self.camera_ok = True
                backoff.reset()
                now_s = self._clock()
                preview_now = preview_period_s is not None and now_s >= next_preview_s
                if preview_now:
                    next_preview_s = max(next_preview_s + preview_period_s, now_s)
                self._handle(frame, outbox, preview_now=preview_now)
                # Fixed-rate schedule; after a slow frame start again from now (no catch-up burst).
                next_due_s = max(next_due_s + period_s, self._clock())
                wait_s = next_due_s - self._clock()
                if wait_s > 0:
                    stop.wait(wait_s)
        finally:
            self._close_source()
            outbox.close()
            publisher.join(timeout=5.0)
            for h in handles:
                h.undeclare()
            log.info("vision agent %s/%s stopped: %s", self._cell, self.cfg.camera.id, asdict(self.stats))
        return self.stats

    def _read(self) -> Frame:
        if self._source is None:
            if self._opener is None:
                raise CameraError("no frame source")
            self._source = self._opener()
            self.stats.camera_opens += 1
        return self._source.read()

    def _close_source(self) -> None:
        if self._source is not None:
            try:
                self._source.close()
            except CameraError as e:
                log.warning("closing the camera: %s", e)
            if self._opener is not None:
                self._source = None

    def _handle(self, frame: Frame, outbox: _Outbox, *, preview_now: bool) -> None:
        try:
            msg = self.pipeline.process(frame)
        except (PickcellError, ValidationError) as e:  # ValidationError: a non-finite or out-of-range result
            self.stats.process_errors += 1
            why = str(e).splitlines()[0] if not isinstance(e, ValidationError) else \
                f"invalid result: {e.errors()[0]['loc']}: {e.errors()[0]['msg']}"
            log.warning("frame %d from %s rejected: %s (rejected so far: %d)", frame.seq, frame.source, why,
                        self.stats.process_errors)
            return
        self.stats.frames_processed += 1
        if has_settled(msg):
            self.stats.settled_frames += 1
            self._latest_settled = msg
        if not outbox.put_frame(msg):
            self.stats.frames_dropped += 1
            log.debug("bus behind: dropped the oldest queued frame (dropped so far: %d)", self.stats.frames_dropped)
        if preview_now:
            outbox.put_preview(frame.image_bgr, msg)

    # ------------------------------------------------------------------ publisher thread

    def _publish_loop(self, outbox: _Outbox) -> None:
        while (work := outbox.get()) is not None:
            msg, preview = work
            if msg is not None:
                try:
                    self.bus.publish(self.detections_key, msg)
                    self.stats.frames_published += 1
                except Exception as e:  # zenoh raises its own ZError; keep the camera loop alive
                    self.stats.publish_errors += 1
                    log.warning("publishing frame %d failed: %s", msg.seq, e)
            if preview is not None:
                try:
                    self._publish_preview(*preview)
                except Exception:  # a bug in the overlay must not stop the detections stream
                    self.stats.publish_errors += 1
                    log.exception("the preview of frame %d failed", preview[1].seq)

    def _publish_preview(self, image_bgr: np.ndarray, msg: DetectionFrame) -> None:
        import cv2

        annotated = self.pipeline.annotate(image_bgr, msg)
        ok, jpeg = cv2.imencode(".jpg", annotated, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.vision.preview_jpeg_quality])
        if not ok:
            log.warning("cannot encode the preview of frame %d", msg.seq)
            return
        data = jpeg.tobytes()
        try:
            self.bus.publish_bytes(self.preview_key, data, encoding=PREVIEW_ENCODING)
            self.stats.previews_published += 1
        except Exception as e:  # zenoh raises its own ZError
            self.stats.publish_errors += 1
            log.warning("publishing the preview of frame %d failed: %s", msg.seq, e)
        if self.preview_dir is not None:
            self._save_preview(data, msg)

    def _save_preview(self, data: bytes, msg: DetectionFrame) -> None:
        path = self.preview_dir / f"{msg.camera_id}-{msg.seq:08d}.jpg"  # type: ignore[operator]
        try:
            path.write_bytes(data)
        except OSError as e:
            log.warning("cannot save preview %s: %s", path, e.strerror or e)
            return
        self.stats.previews_saved += 1
        self._saved_previews.append(path)
        while len(self._saved_previews) > self.cfg.vision.preview_keep:
            self._saved_previews.popleft().unlink(missing_ok=True)


# ----------------------------------------------------------------------------- pickcell vision

MMAP_THRESHOLD_BYTES = 128 * 1024


def pin_mmap_threshold(threshold_bytes: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Keep glibc's mmap threshold fixed, so every large image buffer is mapped and returned to the
    system when freed. By default glibc raises the threshold after the first large free, and from
    then on multi-megabyte frames come from the heap, which fragments: the vision agent's resident
    memory stepped from ~200 to ~310 MiB over its first deliveries in the chaos soak (flat with the
    threshold fixed). A no-op (False) where the C library has no `mallopt`."""
    import ctypes
    import ctypes.util

    M_MMAP_THRESHOLD = -3
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(M_MMAP_THRESHOLD, int(threshold_bytes)))
    except (OSError, AttributeError):
        return False


def run_vision(config_path: Path | None, *, source: str | None, connect: list[str],
               preview_dir: Path | None, max_frames: int | None,
               stop: threading.Event | None = None, tls_dir: Path | None = None,
               identity: str | None = None) -> AgentStats:
    """`pickcell vision`: run the agent as a client of a Zenoh router until SIGINT/SIGTERM
    (or `stop`, or `max_frames`). `--connect` overrides `[zenoh] connect`.

    Raises `ConfigError` for a bad config, `CameraError` for a bad source spec (a source that
    merely does not open is retried, not an error), `BusError` when no router answers."""
    from agent.vision.camera.factory import open_source, parse_spec
    from schemas.tls import open_bus

    cfg = load_config(config_path)
    if not pin_mmap_threshold():
        log.debug("mallopt not available: the image buffers use the C library's default threshold")
    spec = source or cfg.vision.source
    parse_spec(spec)  # a malformed spec is a user error: fail now, not retry forever
    if max_frames is not None and max_frames < 1:
        raise CameraError(f"--max-frames must be >= 1, got {max_frames}")
    if preview_dir is not None:
        try:
            preview_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise PickcellError(f"cannot create --preview-dir {preview_dir}: {e.strerror or e}") from None
    endpoints = list(connect) or list(cfg.zenoh.connect)
    log.info("vision agent: source %s, zenoh %s %s, config %s", spec, cfg.zenoh.mode, endpoints,
             cfg.model_dump_json())
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())

    from agent.vision.pipeline import Pipeline

    pipeline = Pipeline(cfg)  # a bad detector model is an error now, before the bus and the first frame
    with open_bus(cfg.zenoh, connect=connect, tls_dir=tls_dir, identity=identity) as bus:
        agent = VisionAgent(cfg, lambda: open_source(spec, cfg), bus, pipeline=pipeline, preview_dir=preview_dir)
        failure: list[BaseException] = []

        def target() -> None:
            try:
                agent.run(stop, max_frames)
            except BaseException as e:  # re-raised in the main thread below
                failure.append(e)

        # The capture loop runs in its own thread so that SIGINT/SIGTERM are handled at once even
        # while a camera read blocks inside OpenCV.
        worker = threading.Thread(target=target, name="vision-capture", daemon=True)
        worker.start()
        while worker.is_alive() and not stop.wait(0.2):
            pass
        stop.set()
        worker.join(timeout=10.0)
        if worker.is_alive():
            log.warning("the camera read did not return within 10 s; exiting without it")
        if failure:
            raise failure[0]
    return agent.stats
