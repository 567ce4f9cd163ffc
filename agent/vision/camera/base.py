"""The camera boundary: a `FrameSource` yields `Frame`s (BGR image, seq, stamp_ns).

Implementations: `agent.vision.camera.opencv.OpenCvCamera` (device index, video file or stream URL),
`agent.vision.camera.files.ImageFolder` (a folder or list of images) and
`agent.vision.camera.synthetic.SyntheticCamera` (renders a scene and knows its ground truth).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One captured image. `image_bgr` is HxWx3 uint8 as captured (distorted); `stamp_ns` is the
    capture time in ns since the Unix epoch; `truth` is the ground truth where the source knows it
    (synthetic camera), else None."""

    image_bgr: np.ndarray
    seq: int
    stamp_ns: int
    source: str
    truth: Any = field(default=None, compare=False)


class FrameSource(Protocol):
    """A camera. `read()` blocks for the next frame and raises `schemas.errors.CameraError` when the
    source fails (the caller retries with back-off) or `StopIteration` when a finite source is
    exhausted. `close()` may be called twice. Context manager."""

    def read(self) -> Frame: ...

    def close(self) -> None: ...

    def __enter__(self) -> FrameSource: ...

    def __exit__(self, *exc: object) -> None: ...
