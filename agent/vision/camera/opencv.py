"""`OpenCvCamera`: a camera device, video file or stream URL read through cv2.VideoCapture."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from agent.vision.camera.base import Frame
from schemas.base import now_ns
from schemas.errors import CameraError

log = logging.getLogger(__name__)


class OpenCvCamera:
    """A `FrameSource` over `cv2.VideoCapture`.

    `target` is a device index (int), a video file path or a stream URL (anything with `://`).
    `width`/`height` (px) are requested from a device; a file or stream keeps its own size.
    Opening raises `CameraError` when the source does not open; `read()` raises `CameraError`
    when a frame cannot be read from a device or stream, and `StopIteration` at the end of a
    video file. `close()` may be called twice.
    """

    def __init__(self, target: int | str | Path, *, width: int | None = None,
                 height: int | None = None, name: str | None = None) -> None:
        import cv2

        self._cv2 = cv2
        self._seq = 0
        self._is_file = False
        if isinstance(target, int):
            self.name = name or f"device:{target}"
        else:
            target = str(target)
            if "://" not in target:
                if not Path(target).is_file():
                    raise CameraError(f"video file not found: {target}")
                self._is_file = True
            self.name = name or (f"file:{target}" if self._is_file else f"stream:{target}")
        # OpenCV prints its own WARN lines for every failed open; we raise a clear error instead,
        # and a retried camera would repeat them every back-off period.
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        try:
            self._cap = cv2.VideoCapture(target)
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not self._cap.isOpened():
            self._cap.release()
            self._cap = None
            hint = " (is the camera connected, and not in use by another program?)" if isinstance(target, int) else ""
            raise CameraError(f"cannot open camera source {self.name}{hint}")
        if isinstance(target, int):
            if width:
                self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            if height:
                self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
            # A rate-limited reader must get the newest frame, not one queued in the driver.
            self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        log.info("opened %s (%dx%d)", self.name, int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                 int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))

    def __enter__(self) -> OpenCvCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read(self) -> Frame:
        if self._cap is None:
            raise CameraError(f"{self.name} is closed")
        ok, image = self._cap.read()
        stamp_ns = now_ns()
        if not ok or image is None or image.size == 0:
            if self._is_file:
                # A video file that cannot give the next frame has ended (or its tail is corrupt):
                # either way, there is nothing more to read.
                raise StopIteration
            raise CameraError(f"cannot read a frame from {self.name}")
        if image.ndim == 2:
            image = self._cv2.cvtColor(image, self._cv2.COLOR_GRAY2BGR)
        frame = Frame(image_bgr=np.ascontiguousarray(image), seq=self._seq, stamp_ns=stamp_ns, source=self.name)
        self._seq += 1
        return frame

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
