"""`pickcell detect IMAGE… --config PATH --json [--annotate DIR]`.

One DetectionFrame JSON line per image on stdout (`source` = the image path, `seq` = its index,
`stamp_ns` = the file's modification time). Images are independent shots: the temporal filter
starts afresh for each, so `settled` is true only with `filter.window = 1`.

Bad input: an invalid config stops before any image (one line on stderr, exit 2). A missing,
empty, unreadable or corrupt image, or one whose size is not the configured camera's, gets one
line on stderr; the other images are still processed, and the exit status is 2 at the end.
"""

from __future__ import annotations

import logging
import math
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from schemas.errors import ImageError

log = logging.getLogger(__name__)


def read_image(path: Path, width: int | None = None, height: int | None = None) -> tuple[np.ndarray, int]:
    """BGR image and modification stamp (ns) of `path`; `ImageError` naming the problem."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ImageError(f"image not found: {path}") from None
    except OSError as e:
        raise ImageError(f"cannot read image {path}: {e.strerror}") from None
    if not os.path.isfile(path):
        raise ImageError(f"not a file: {path}")
    if st.st_size == 0:
        raise ImageError(f"image {path} is empty (0 bytes)")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        if not os.access(path, os.R_OK):
            raise ImageError(f"cannot read image {path}: permission denied")
        raise ImageError(f"cannot decode image {path}: not an image or corrupt")
    if width is not None and (img.shape[1], img.shape[0]) != (width, height):
        raise ImageError(f"image {path} is {img.shape[1]}x{img.shape[0]} but [camera] is {width}x{height}")
    return img, st.st_mtime_ns


def run_detect(images: list[Path], config: Path | None, *, json_out: bool = False,
               annotate_dir: Path | None = None) -> int:
    from agent.vision.camera.base import Frame
    from agent.vision.pipeline import Pipeline
    from schemas.config import load_config

    cfg = load_config(config)
    if not cfg.objects:
        log.warning("no [[objects]] configured: nothing to detect")
    pipeline = Pipeline(cfg)
    if annotate_dir is not None:
        annotate_dir.mkdir(parents=True, exist_ok=True)
    failed = 0
    out = sys.stdout
    for i, path in enumerate(images):
        try:
            img, stamp_ns = read_image(path, cfg.camera.width, cfg.camera.height)
        except ImageError as e:
            print(f"pickcell: error: {e}", file=sys.stderr)
            failed += 1
            continue
        pipeline.reset()
        msg = pipeline.process(Frame(image_bgr=img, seq=i, stamp_ns=stamp_ns, source=str(path)))
        if json_out:
            out.write(msg.model_dump_json() + "\n")
        else:
            if not msg.detections:
                out.write(f"{path}: nothing found\n")
            for d in msg.detections:
                x, y, z = d.position_m
                out.write(f"{path}: {d.label} at ({x:.4f}, {y:.4f}, {z:.4f}) m [{msg.frame_id}], "
                          f"yaw {math.degrees(d.yaw_rad):.2f} deg, confidence {d.confidence:.2f}\n")
        if annotate_dir is not None:
            target = annotate_dir / (path.stem + ".annotated.png")
            if not cv2.imwrite(str(target), pipeline.annotate(img, msg)):
                print(f"pickcell: error: cannot write {target}", file=sys.stderr)
                failed += 1
    out.flush()
    if failed:
        log.info("%d of %d images failed", failed, len(images))
        return 2
    return 0
