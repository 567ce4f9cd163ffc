"""`pickcell grab`: save frames from a source to image files (one shot: a failure is an error).

Handy for collecting checkerboard images for `pickcell calibrate camera` from the real camera.
Unlike the vision agent, which retries a failing camera forever, this fails at once with one
clear line when the source does not open or a read fails.
"""

from __future__ import annotations

import logging
from pathlib import Path

from schemas.config import load_config
from schemas.errors import CameraError, ImageError

log = logging.getLogger(__name__)


def run_grab(config_path: Path | None, source: str | None, out_dir: Path, count: int = 1) -> list[Path]:
    """Read `count` frames from `source` (default `[vision] source`) and write them as PNG files
    `<out_dir>/<camera id>-<seq>.png`; print each path on stdout. Raises `CameraError`."""
    import cv2

    from agent.vision.camera.factory import open_source

    if count < 1:
        raise CameraError(f"--count must be >= 1, got {count}")
    cfg = load_config(config_path)
    spec = source or cfg.vision.source
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ImageError(f"cannot create {out_dir}: {e.strerror or e}") from None
    written: list[Path] = []
    with open_source(spec, cfg) as cam:
        for _ in range(count):
            try:
                frame = cam.read()
            except StopIteration:
                raise CameraError(f"{spec} ended after {len(written)} of {count} frames") from None
            path = out_dir / f"{cfg.camera.id}-{frame.seq:05d}.png"
            if not cv2.imwrite(str(path), frame.image_bgr):
                raise ImageError(f"cannot write {path}")
            written.append(path)
            print(path)  # data on stdout
    return written
