"""Frame sources: image folders (corrupt files skipped), OpenCV video files, the spec factory."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agent.vision.camera.factory import open_source, parse_spec
from agent.vision.camera.files import ImageFolder, read_image
from agent.vision.camera.opencv import OpenCvCamera
from schemas.config import load_config
from schemas.errors import CameraError, ImageError
from tests.conftest import EXAMPLE_CONFIG


@pytest.fixture
def cfg():
    return load_config(EXAMPLE_CONFIG)


def _png(path, value):
    cv2.imwrite(str(path), np.full((24, 32, 3), value, np.uint8))
    return path


def test_folder_reads_in_name_order_and_skips_corrupt_files(tmp_path):
    _png(tmp_path / "b.png", 20)
    _png(tmp_path / "a.png", 10)
    (tmp_path / "c.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")  # corrupt
    (tmp_path / "d.jpg").write_bytes(b"")  # empty
    _png(tmp_path / "e.png", 30)
    (tmp_path / "notes.txt").write_text("not an image, not even tried")
    with ImageFolder(tmp_path) as source:
        frames = []
        with pytest.raises(StopIteration):
            while True:
                frames.append(source.read())
    assert [f.image_bgr[0, 0, 0] for f in frames] == [10, 20, 30]
    assert [f.seq for f in frames] == [0, 1, 2]
    assert [f.source for f in frames] == [str(tmp_path / n) for n in ("a.png", "b.png", "e.png")]
    assert [p.name for p, _ in source.skipped] == ["c.png", "d.jpg"]
    assert "cannot decode" in source.skipped[0][1] and "empty" in source.skipped[1][1]


def test_folder_loops_and_list_of_files(tmp_path):
    a, b = _png(tmp_path / "a.png", 1), _png(tmp_path / "b.png", 2)
    source = ImageFolder([b, a], loop=True)
    assert [source.read().image_bgr[0, 0, 0] for _ in range(5)] == [2, 1, 2, 1, 2]
    source.close()
    source.close()  # twice is fine
    with pytest.raises(CameraError, match="closed"):
        source.read()


def test_folder_of_only_corrupt_files_never_spins(tmp_path):
    (tmp_path / "x.png").write_bytes(b"junk")
    with pytest.raises(StopIteration):
        ImageFolder(tmp_path).read()
    with pytest.raises(CameraError, match="none of the 1 images"):
        ImageFolder(tmp_path, loop=True).read()


def test_folder_errors(tmp_path):
    with pytest.raises(CameraError, match="image folder not found"):
        ImageFolder(tmp_path / "missing")
    with pytest.raises(CameraError, match="no image files"):
        ImageFolder(tmp_path)
    with pytest.raises(ImageError, match="image not found"):
        read_image(tmp_path / "nope.png")


def test_video_file_frames_then_end(tmp_path, cfg):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    assert writer.isOpened()
    for i in range(4):
        writer.write(np.full((48, 64, 3), 40 * (i + 1), np.uint8))
    writer.release()
    with open_source(f"file:{path}", cfg) as cam:
        assert isinstance(cam, OpenCvCamera)
        frames = [cam.read() for _ in range(4)]
        with pytest.raises(StopIteration):
            cam.read()
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert frames[0].image_bgr.shape == (48, 64, 3) and frames[0].source == f"file:{path}"
    levels = [int(f.image_bgr.mean()) for f in frames]
    assert levels == sorted(levels) and abs(levels[0] - 40) < 5
    cam.close()
    with pytest.raises(CameraError, match="closed"):
        cam.read()


def test_sources_that_do_not_open(cfg, tmp_path):
    with pytest.raises(CameraError, match="video file not found: /nonexistent.mp4"):
        open_source("file:/nonexistent.mp4", cfg)
    with pytest.raises(CameraError, match="cannot open camera source device:99"):
        open_source("device:99", cfg)
    not_a_video = tmp_path / "x.mp4"
    not_a_video.write_bytes(b"garbage" * 100)
    with pytest.raises(CameraError, match="cannot open camera source file:"):
        open_source(f"file:{not_a_video}", cfg)
    with pytest.raises(CameraError, match="image folder not found"):
        open_source(f"folder:{tmp_path / 'none'}", cfg)


@pytest.mark.parametrize(
    ("spec", "match"),
    [("", "bad source ''"), ("camera", "use synthetic"), ("device:", "needs a value"), ("device:a", "camera index"),
     ("device:-1", ">= 0"), ("usb:0", "use synthetic"), ("stream:host", "give a URL")],
)
def test_bad_specs(cfg, spec, match):
    with pytest.raises(CameraError, match=match):
        open_source(spec, cfg)


def test_parse_spec():
    assert parse_spec("synthetic") == ("synthetic", "")
    assert parse_spec("device:2") == ("device", "2")
    assert parse_spec("file:C:/x.mp4") == ("file", "C:/x.mp4")
    assert parse_spec("stream:rtsp://10.0.0.5:554/s") == ("stream", "rtsp://10.0.0.5:554/s")
