"""`ImageFolder`: a folder of images (in name order) or a list of image files, as a FrameSource."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from agent.vision.camera.base import Frame
from schemas.base import now_ns
from schemas.errors import CameraError, ImageError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm"})


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as HxWx3 uint8 BGR. Raises `ImageError` naming the file when it is
    missing, empty or cannot be decoded."""
    import cv2

    p = Path(path)
    try:
        data = np.fromfile(p, dtype=np.uint8)  # np.fromfile + imdecode: non-ASCII paths work too
    except FileNotFoundError:
        raise ImageError(f"image not found: {p}") from None
    except OSError as e:
        raise ImageError(f"cannot read image {p}: {e.strerror or e}") from None
    if data.size == 0:
        raise ImageError(f"image file is empty: {p}")
    image = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if image is None or image.size == 0:
        raise ImageError(f"cannot decode image {p} (corrupt or not an image)")
    return image


def _natural_key(p: Path) -> tuple[str, str]:
    return (p.name.lower(), p.name)


class ImageFolder:
    """A `FrameSource` over image files: every image of a folder in name order, or a given list.

    A file that cannot be read or decoded is logged at WARNING, recorded in `skipped`
    ((path, reason) pairs) and skipped; it is not fatal. `read()` raises `StopIteration` once
    every file has been tried (or starts over when `loop`). Opening raises `CameraError` when the
    folder does not exist or holds no image files. `Frame.source` is the image's path.
    """

    def __init__(self, paths: str | Path | Sequence[str | Path], *, loop: bool = False) -> None:
        if isinstance(paths, str | Path):
            folder = Path(paths)
            if not folder.is_dir():
                raise CameraError(f"image folder not found: {folder}")
            files = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
                           key=_natural_key)
            self.name = f"folder:{folder}"
            if not files:
                raise CameraError(f"no image files ({', '.join(sorted(IMAGE_SUFFIXES))}) in {folder}")
        else:
            files = [Path(p) for p in paths]
            self.name = f"files:{len(files)}"
            if not files:
                raise CameraError("no image files given")
        self.files: tuple[Path, ...] = tuple(files)
        self.loop = loop
        self.skipped: list[tuple[Path, str]] = []
        self._next = 0
        self._seq = 0
        self._closed = False

    def __enter__(self) -> ImageFolder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read(self) -> Frame:
        if self._closed:
            raise CameraError(f"{self.name} is closed")
        tried = 0
        while True:
            if self._next >= len(self.files):
                if not self.loop:
                    raise StopIteration
                self._next = 0
            if tried >= len(self.files):  # looping over files that are all unreadable
                raise CameraError(f"none of the {len(self.files)} images of {self.name} can be read")
            path = self.files[self._next]
            self._next += 1
            tried += 1
            try:
                image = read_image(path)
            except ImageError as e:
                self.skipped.append((path, str(e)))
                log.warning("skipping %s (skipped so far: %d)", e, len(self.skipped))
                continue
            frame = Frame(image_bgr=image, seq=self._seq, stamp_ns=now_ns(), source=str(path))
            self._seq += 1
            return frame

    def close(self) -> None:
        self._closed = True
