"""`open_source(spec, cfg)`: build a FrameSource from a source spec string.

Specs: `synthetic` (the configured synthetic scene), `device:N` (camera index N),
`file:PATH` (a video file), `stream:URL` (an RTSP/HTTP stream; `file:` with a `://` URL works
too), `folder:PATH` (the images of a folder, in name order), and kinds registered from outside with
`register_source` (the cell tooling's `mock:HOST[:PORT]`: the synthetic camera rendering the world
of `pickcell mock-ur`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from agent.vision.camera.base import FrameSource
from schemas.config import CellConfig
from schemas.errors import CameraError

SPEC_HELP = "synthetic | device:N | file:PATH | stream:URL | folder:PATH"


def _synthetic(arg: str, cfg: CellConfig) -> FrameSource:
    from agent.vision.camera.synthetic import SyntheticCamera

    return SyntheticCamera(cfg, pace=True)  # frames at synthetic.rate_hz, like a real camera


def _device(arg: str, cfg: CellConfig) -> FrameSource:
    from agent.vision.camera.opencv import OpenCvCamera

    try:
        index = int(arg)
    except ValueError:
        raise CameraError(f"bad source 'device:{arg}': N must be a camera index (0, 1, ...)") from None
    if index < 0:
        raise CameraError(f"bad source 'device:{arg}': N must be >= 0")
    return OpenCvCamera(index, width=cfg.camera.width, height=cfg.camera.height)


def _file(arg: str, cfg: CellConfig) -> FrameSource:
    from agent.vision.camera.opencv import OpenCvCamera

    return OpenCvCamera(arg)


def _stream(arg: str, cfg: CellConfig) -> FrameSource:
    from agent.vision.camera.opencv import OpenCvCamera

    if "://" not in arg:
        raise CameraError(f"bad source 'stream:{arg}': give a URL such as rtsp://host:554/stream")
    return OpenCvCamera(arg)


def _folder(arg: str, cfg: CellConfig) -> FrameSource:
    from agent.vision.camera.files import ImageFolder

    return ImageFolder(Path(arg), loop=cfg.vision.loop_source)


Opener = Callable[[str, CellConfig], FrameSource]

_KINDS: dict[str, Opener] = {"device": _device, "file": _file, "stream": _stream, "folder": _folder}
_HELP: dict[str, str] = {}


def register_source(kind: str, opener: Opener, help_text: str) -> None:
    """Add a source kind from outside the vision agent (the cell tooling adds `mock:`, the camera that
    renders the mock controller's world), so the vision agent never imports what that needs."""
    _KINDS[kind] = opener
    _HELP[kind] = help_text


def spec_help() -> str:
    return " | ".join([SPEC_HELP, *_HELP.values()])


def parse_spec(spec: str) -> tuple[str, str]:
    """Split and check a spec: ('synthetic', '') or (kind, argument). Raises `CameraError`."""
    spec = (spec or "").strip()
    if spec == "synthetic":
        return "synthetic", ""
    kind, sep, arg = spec.partition(":")
    if not sep or kind not in _KINDS:
        raise CameraError(f"bad source {spec!r}: use {spec_help()}")
    if not arg:
        raise CameraError(f"bad source {spec!r}: {kind}: needs a value ({spec_help()})")
    return kind, arg


def open_source(spec: str, cfg: CellConfig) -> FrameSource:
    """Open the frame source `spec` names. Raises `CameraError` for a bad spec or a source that
    does not open (a missing file or folder, a camera index with no camera)."""
    kind, arg = parse_spec(spec)
    if kind == "synthetic":
        return _synthetic(arg, cfg)
    return _KINDS[kind](arg, cfg)
