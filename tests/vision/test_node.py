"""VisionAgent unit tests: InMemoryBus, scripted fake frame sources and a stub pipeline.

The stub pipeline stands in for `agent.vision.pipeline.Pipeline` (tested on its own): it turns each fake
frame into a DetectionFrame whose one detection is settled when the frame's `truth` says so, so
these tests check the agent's plumbing (what it publishes, when, and how it survives failures).
"""

from __future__ import annotations

import logging
import queue
import re
import threading
import time

import cv2
import numpy as np
import pytest

from agent.vision.camera.base import Frame
from agent.vision.node import VisionAgent
from schemas import keys
from schemas.bus import InMemoryBus
from schemas.config import load_config
from schemas.errors import CameraError, ImageError
from schemas.vision import Detection, DetectionFrame, PixelBox
from tests.conftest import EXAMPLE_CONFIG, wait_for

CELL = "cell-1"


def make_cfg(**vision):
    base = load_config(EXAMPLE_CONFIG)
    return base.model_copy(update={"vision": base.vision.model_copy(update=vision)})


class StubPipeline:
    def __init__(self, cfg):
        self.cfg = cfg
        self.annotated = 0

    def process(self, frame: Frame) -> DetectionFrame:
        if frame.truth == "bad":
            raise ImageError(f"frame {frame.seq} is empty")
        det = Detection(label="red-puck", position_m=(0.01 * frame.seq, 0.0, 0.69), yaw_rad=0.0, confidence=0.9,
                        settled=frame.truth == "settled", pixel_box=PixelBox(u=10, v=10, w=5, h=5, angle_deg=0))
        return DetectionFrame(cell_id=self.cfg.cell.id, stamp_ns=frame.stamp_ns, camera_id=self.cfg.camera.id,
                              seq=frame.seq, frame_id="camera", source=frame.source, detections=(det,))

    def annotate(self, image_bgr, msg):
        self.annotated += 1
        out = image_bgr.copy()
        cv2.rectangle(out, (2, 2), (10, 10), (0, 255, 0), 1)
        return out


def frame(seq, truth=None):
    return Frame(image_bgr=np.full((48, 64, 3), 100, np.uint8), seq=seq, stamp_ns=1_000 + seq, source="fake",
                 truth=truth)


class ScriptedSource:
    """Plays a script of Frames and exceptions (an exception instance is raised by that read)."""

    def __init__(self, script):
        self.script = list(script)
        self.closed = 0

    def read(self):
        if not self.script:
            raise StopIteration
        item = self.script.pop(0)
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self):
        self.closed += 1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class QueueSource(ScriptedSource):
    """A live camera the test feeds frame by frame (read blocks until the test puts one)."""

    def __init__(self):
        super().__init__([])
        self.q: queue.Queue = queue.Queue()

    def read(self):
        item = self.q.get(timeout=10)
        if isinstance(item, BaseException):
            raise item
        return item


class RecordingBus(InMemoryBus):
    def __init__(self):
        super().__init__()
        self.encodings: list[tuple[str, str]] = []
        self.lock = threading.Lock()

    def publish_bytes(self, key, data, *, encoding):
        self.encodings.append((key, encoding))
        super().publish_bytes(key, data, encoding=encoding)

    def frames(self) -> list[DetectionFrame]:
        return [DetectionFrame.model_validate_json(d) for k, d in list(self.published) if k == keys.detections_key(CELL)]


def start(agent, **kw):
    stop = threading.Event()
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("stats", agent.run(stop, **kw)), daemon=True)
    t.start()
    return stop, t, result


def test_publishes_every_frame_and_serves_latest_settled():
    cfg = make_cfg(max_rate_hz=1000.0, preview_hz=0.0)
    bus, source = RecordingBus(), QueueSource()
    agent = VisionAgent(cfg, source, bus, pipeline=StubPipeline(cfg))
    stop, thread, result = start(agent)
    latest_key = keys.latest_key(CELL)
    try:
        wait_for(lambda: keys.alive_key(CELL, "vision", "cam-1") in bus.tokens, 5, what="liveliness token")
        source.q.put(frame(0))
        wait_for(lambda: len(bus.frames()) == 1, 5, what="frame 0")
        assert bus.query(latest_key, DetectionFrame) == []  # nothing settled yet: no reply
        source.q.put(frame(1, "settled"))
        source.q.put(frame(2))  # newer, but not settled: `latest` keeps frame 1
        wait_for(lambda: len(bus.frames()) == 3, 5, what="frames 1, 2")
        replies = bus.query(latest_key, DetectionFrame)
        assert [r.seq for r in replies] == [1] and replies[0].detections[0].settled
        source.q.put(frame(3, "settled"))
        wait_for(lambda: [r.seq for r in bus.query(latest_key, DetectionFrame)] == [3], 5, what="latest = 3")
    finally:
        stop.set()
        source.q.put(StopIteration())
        thread.join(5)
    assert not thread.is_alive()
    assert [f.seq for f in bus.frames()] == [0, 1, 2, 3]
    assert all(f.cell_id == CELL and f.camera_id == "cam-1" for f in bus.frames())
    stats = result["stats"]
    assert (stats.frames_processed, stats.frames_published, stats.settled_frames) == (4, 4, 2)
    assert bus.tokens == [] and bus.query(latest_key, DetectionFrame) == []  # undeclared on the way out
    assert source.closed >= 1


def test_camera_failures_back_off_and_recover(caplog):
    cfg = make_cfg(max_rate_hz=1000.0, preview_hz=0.0, camera_retry_initial_s=0.01, camera_retry_max_s=0.04)
    bus = RecordingBus()
    opened: list[ScriptedSource] = []
    scripts = [
        [frame(0), frame(1), CameraError("USB unplugged")],  # then the agent reopens (which fails twice)
        [frame(2), CameraError("no frame")],
        [frame(3)],
    ]
    open_failures = [CameraError("cannot open camera source device:0")] * 2

    def opener():
        if len(opened) == 1 and open_failures:  # the reopen fails twice before it works
            raise open_failures.pop()
        opened.append(ScriptedSource(scripts[len(opened)]))
        return opened[-1]

    agent = VisionAgent(cfg, opener, bus, pipeline=StubPipeline(cfg))
    with caplog.at_level(logging.WARNING, logger="agent.vision.node"):
        stats = agent.run(max_frames=4)
    assert [f.seq for f in bus.frames()] == [0, 1, 2, 3]  # nothing fake published while it failed
    assert stats.camera_failures == 4 and stats.camera_opens == 3
    assert all(s.closed >= 1 for s in opened)
    delays = [float(m) for m in re.findall(r"retrying in ([0-9.]+) s", caplog.text)]
    assert delays == [0.01, 0.02, 0.04, 0.01]  # doubling up to the max; reset after a good frame
    assert "camera failures so far: 4" in caplog.text and "is back after" in caplog.text


def test_a_plain_source_is_read_again_not_reopened():
    cfg = make_cfg(max_rate_hz=1000.0, preview_hz=0.0, camera_retry_initial_s=0.001, camera_retry_max_s=0.002)
    source = ScriptedSource([CameraError("timeout"), frame(0), CameraError("timeout"), frame(1)])
    bus = RecordingBus()
    stats = VisionAgent(cfg, source, bus, pipeline=StubPipeline(cfg)).run()
    assert [f.seq for f in bus.frames()] == [0, 1]
    assert stats.camera_failures == 2 and source.closed == 1  # closed once, at the end


def test_rejected_frames_are_counted_and_skipped():
    cfg = make_cfg(max_rate_hz=1000.0, preview_hz=0.0)
    bus = RecordingBus()
    stats = VisionAgent(cfg, ScriptedSource([frame(0), frame(1, "bad"), frame(2)]), bus,
                        pipeline=StubPipeline(cfg)).run()
    assert [f.seq for f in bus.frames()] == [0, 2] and stats.process_errors == 1


def test_a_source_that_never_opens_keeps_the_agent_serving():
    cfg = make_cfg(camera_retry_initial_s=0.001, camera_retry_max_s=0.005)
    bus = RecordingBus()
    attempts = []

    def opener():
        attempts.append(1)
        raise CameraError("video file not found: /nonexistent.mp4")

    agent = VisionAgent(cfg, opener, bus, pipeline=StubPipeline(cfg))
    stop, thread, result = start(agent)
    try:
        wait_for(lambda: len(attempts) >= 5, 10, what="retries")
        assert thread.is_alive() and keys.alive_key(CELL, "vision", "cam-1") in bus.tokens
        assert bus.query(keys.latest_key(CELL), DetectionFrame) == []
    finally:
        stop.set()
        thread.join(5)
    assert not thread.is_alive() and bus.published == []
    assert result["stats"].camera_failures == len(attempts) and result["stats"].camera_opens == 0


def test_rate_limit():
    cfg = make_cfg(max_rate_hz=40.0, preview_hz=0.0)
    bus = RecordingBus()
    t0 = time.monotonic()
    VisionAgent(cfg, ScriptedSource([frame(i) for i in range(9)]), bus, pipeline=StubPipeline(cfg)).run()
    elapsed_s = time.monotonic() - t0
    assert len(bus.frames()) == 9
    assert elapsed_s >= 8 / 40.0 * 0.95  # 9 frames at <= 40 Hz take at least 8 periods


def test_preview_rate_encoding_and_preview_dir(tmp_path):
    cfg = make_cfg(max_rate_hz=50.0, preview_hz=2.0, preview_keep=2)
    bus = RecordingBus()
    pipeline = StubPipeline(cfg)
    t0 = time.monotonic()
    stats = VisionAgent(cfg, ScriptedSource([frame(i) for i in range(60)]), bus, pipeline=pipeline,
                        preview_dir=tmp_path).run()
    elapsed_s = time.monotonic() - t0
    previews = [d for k, d in bus.published if k == keys.preview_key(CELL)]
    assert 2 <= len(previews) <= 1 + elapsed_s * 2.0 + 1e-9  # <= 2 Hz (the first frame gets one)
    assert set(bus.encodings) == {(keys.preview_key(CELL), "image/jpeg")}
    image = cv2.imdecode(np.frombuffer(previews[0], np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (48, 64, 3) and tuple(image[2, 5]) != tuple(image[30, 30])  # the overlay is in it
    assert stats.previews_published == len(previews) == pipeline.annotated
    saved = sorted(tmp_path.glob("cam-1-*.jpg"))
    assert stats.previews_saved == len(previews) and len(saved) == 2  # the newest preview_keep kept


def test_capture_does_not_wait_for_a_stalled_bus():
    cfg = make_cfg(max_rate_hz=1000.0, preview_hz=0.0, outbox_size=3)
    release, entered = threading.Event(), threading.Event()

    class StalledBus(RecordingBus):
        def publish(self, key, msg, *, reliable=False):
            entered.set()
            release.wait(10)
            super().publish(key, msg, reliable=reliable)

    bus = StalledBus()
    source = QueueSource()
    agent = VisionAgent(cfg, source, bus, pipeline=StubPipeline(cfg))
    stop, thread, result = start(agent)
    try:
        source.q.put(frame(0))
        wait_for(entered.is_set, 5, what="frame 0 in the publisher's hands")
        for i in range(1, 20):
            source.q.put(frame(i))
        wait_for(lambda: agent.stats.frames_processed == 20, 10, what="all frames captured while the bus is stalled")
        assert bus.frames() == []
    finally:
        source.q.put(StopIteration())
        release.set()
        thread.join(10)
    stats = result["stats"]
    # latest-wins: frame 0 was in flight, the newest 3 waited, the others were dropped
    assert stats.frames_dropped == 20 - 1 - 3 and stats.frames_published == 4
    assert [f.seq for f in bus.frames()] == [0, 17, 18, 19]


def test_bus_errors_do_not_stop_the_camera(caplog):
    cfg = make_cfg(max_rate_hz=1000.0, preview_hz=0.0)

    class FlakyBus(RecordingBus):
        def publish(self, key, msg, *, reliable=False):
            if msg.seq == 1:
                raise RuntimeError("session closed")
            super().publish(key, msg, reliable=reliable)

    bus = FlakyBus()
    stats = VisionAgent(cfg, ScriptedSource([frame(i) for i in range(3)]), bus, pipeline=StubPipeline(cfg)).run()
    assert [f.seq for f in bus.frames()] == [0, 2] and stats.publish_errors == 1


@pytest.mark.parametrize("n", [1, 3])
def test_max_frames(n):
    cfg = make_cfg(max_rate_hz=1000.0, preview_hz=0.0)
    bus = RecordingBus()
    stats = VisionAgent(cfg, ScriptedSource([frame(i) for i in range(10)]), bus, pipeline=StubPipeline(cfg)).run(
        max_frames=n)
    assert stats.frames_processed == n and len(bus.frames()) == n


def test_image_folder_with_a_corrupt_file_is_skipped_and_counted(tmp_path):
    from agent.vision.camera.files import ImageFolder

    for name, value in (("01.png", 10), ("03.png", 30)):
        cv2.imwrite(str(tmp_path / name), np.full((48, 64, 3), value, np.uint8))
    (tmp_path / "02.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    cfg = make_cfg(max_rate_hz=1000.0, preview_hz=0.0)
    bus = RecordingBus()
    source = ImageFolder(tmp_path)
    stats = VisionAgent(cfg, source, bus, pipeline=StubPipeline(cfg)).run()
    assert [f.source for f in bus.frames()] == [str(tmp_path / "01.png"), str(tmp_path / "03.png")]
    assert [p.name for p, _ in source.skipped] == ["02.png"] and stats.camera_failures == 0


def test_real_pipeline_on_the_synthetic_camera_settles():
    from agent.vision.camera.synthetic import SyntheticCamera

    cfg = make_cfg(max_rate_hz=1000.0, preview_hz=0.0)
    bus = RecordingBus()
    agent = VisionAgent(cfg, SyntheticCamera(cfg, max_frames=cfg.filter.window + 5), bus)
    stats = agent.run()
    frames = bus.frames()
    assert len(frames) == stats.frames_processed == cfg.filter.window + 5
    assert all(len(f.detections) == 1 and f.detections[0].label == "red-puck" for f in frames)
    latest = agent.latest()
    assert latest is not None and latest.detections[0].settled and stats.settled_frames >= 1
    # the example scene's puck: table (0.40, -0.03), top face 0.02 m up, camera 0.69 m above (0.35, 0)
    np.testing.assert_allclose(latest.detections[0].position_m, (0.05, 0.03, 0.67), atol=0.003)
