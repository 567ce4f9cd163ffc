"""Shared helpers of the vision tests: configs built from the example files, rendered scenes."""

from __future__ import annotations

import tomllib
from pathlib import Path

from schemas.config import CellConfig, parse_config

REPO = Path(__file__).resolve().parents[2]


def load_toml(name: str) -> dict:
    return tomllib.loads((REPO / "config" / name).read_text())


def camera_cfg(dist=(-0.05, 0.02, 0.0, 0.0, 0.0), objects: list[dict] | None = None, **syn) -> CellConfig:
    """The example cell (camera 0.69 m above the table, 1280x720, 40 mm red puck) with mild
    distortion; `objects` replaces the object list."""
    data = load_toml("cell.example.toml")
    data["camera"]["dist"] = list(dist)
    if objects is not None:
        data["objects"] = objects
        data["synthetic"]["scene"] = []
    data["synthetic"].update(syn)
    return parse_config(data, "<test>")


def workspace_cfg(**ws) -> CellConfig:
    data = load_toml("workspace.example.toml")
    data["workspace"].update(ws)
    return parse_config(data, "<test>")


def detect_camera(image_bgr, cfg, detector=None):
    """Every configured object found in the image, camera frame, best first (the detector alone,
    without the pipeline's calibration and filter)."""
    from agent.vision.detect import ColourDetector

    detector = detector or ColourDetector(cfg)
    found = [m for m in (detector.measure_camera(c) for c in detector.find(image_bgr)) if m is not None]
    return sorted(found, key=lambda m: -m.confidence)


def pipeline_error(path: Path) -> str:
    """The one-line `ConfigError` that building the vision pipeline from the config file gives."""
    import pytest

    from agent.vision.pipeline import Pipeline
    from schemas.config import load_config
    from schemas.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        Pipeline(load_config(path))
    return str(e.value)
