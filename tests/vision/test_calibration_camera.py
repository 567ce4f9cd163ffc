"""Camera intrinsics from checkerboard images rendered through a known camera (with distortion)."""

from __future__ import annotations

import json
import subprocess

import cv2
import numpy as np
import pytest

from agent.vision.calibration import (
    CalibrationError,
    calibrate_from_images,
    parse_board,
    run_calibrate_camera,
)
from schemas.config import load_config
from tests.conftest import EXAMPLE_CONFIG, REPO, pickcell_cmd

W_PX, H_PX = 800, 600
K_TRUE = np.array([[620.0, 0.0, 408.0], [0.0, 615.0, 297.0], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.12, 0.05, 0.0008, -0.0005, 0.0])
BOARD = (9, 6)  # inner corners
SQUARE_M = 0.025
SUPER = 4  # supersampling of the renderer
EDGE_STEPS = 8  # each square edge is projected as a polyline, so distortion bends it correctly


def render_board(rvec: np.ndarray, tvec: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A checkerboard of BOARD inner corners on a white sheet, seen by (K_TRUE, DIST_TRUE) at
    pose (rvec, tvec) of the board in the camera frame: drawn at SUPER x the resolution and
    area-averaged down (anti-aliasing that keeps edges unbiased), with a little noise."""
    cols, rows = BOARD
    shift = 4  # fillPoly sub-pixel bits
    # pixel centres: a point at image coordinate p (px) lies at SUPER * p + (SUPER - 1) / 2 supersampled
    K_super = K_TRUE.copy()
    K_super[:2] *= SUPER
    K_super[:2, 2] += (SUPER - 1) / 2

    def poly(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
        t = np.linspace(0.0, 1.0, EDGE_STEPS, endpoint=False)
        edges = [np.c_[x0 + (x1 - x0) * t, np.full_like(t, y0)], np.c_[np.full_like(t, x1), y0 + (y1 - y0) * t],
                 np.c_[x1 - (x1 - x0) * t, np.full_like(t, y1)], np.c_[np.full_like(t, x0), y1 - (y1 - y0) * t]]
        pts = np.vstack(edges)
        obj = np.c_[pts, np.zeros(len(pts))] * SQUARE_M
        img, _ = cv2.projectPoints(obj, rvec, tvec, K_super, DIST_TRUE)
        return np.round(img.reshape(-1, 2) * (1 << shift)).astype(np.int32)

    big = np.full((H_PX * SUPER, W_PX * SUPER), 90, np.uint8)  # a dark table
    # the sheet: one square of margin around the (cols + 1) x (rows + 1) squares
    cv2.fillPoly(big, [poly(-2, -2, cols + 1, rows + 1)], 235, cv2.LINE_8, shift)
    for i in range(-1, cols):
        for j in range(-1, rows):
            if (i + j) % 2 == 0:
                cv2.fillPoly(big, [poly(i, j, i + 1, j + 1)], 20, cv2.LINE_8, shift)
    image = cv2.resize(big, (W_PX, H_PX), interpolation=cv2.INTER_AREA).astype(float)
    image += rng.normal(0.0, 1.5, image.shape)
    return cv2.cvtColor(np.clip(image, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def board_views(n: int, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    cols, rows = BOARD
    centre = np.array([(cols - 1) / 2, (rows - 1) / 2, 0.0]) * SQUARE_M
    views = []
    for _ in range(n):
        R, _ = cv2.Rodrigues(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)]))
        t_centre = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.04, 0.04), rng.uniform(0.38, 0.5)])
        tvec = t_centre - R @ centre  # board centre lands at t_centre
        views.append((cv2.Rodrigues(R)[0], tvec))
    return views


@pytest.fixture(scope="module")
def board_images(tmp_path_factory):
    rng = np.random.default_rng(2024)
    folder = tmp_path_factory.mktemp("boards")
    paths = []
    for i, (rvec, tvec) in enumerate(board_views(12, rng)):
        path = folder / f"board-{i:02d}.png"
        cv2.imwrite(str(path), render_board(rvec, tvec, rng))
        paths.append(path)
    return paths


def test_recovers_the_intrinsics(board_images, tmp_path, capsys):
    config = tmp_path / "cell.toml"
    original = EXAMPLE_CONFIG.read_text()
    config.write_text(original)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((H_PX, W_PX, 3), 200, np.uint8))

    cal = run_calibrate_camera([*board_images, junk, blank], f"{BOARD[0]}x{BOARD[1]}", SQUARE_M, config)

    assert cal.views == len(board_images) and len(cal.skipped) == 2
    assert cal.rms_px < 0.2
    assert cal.fx == pytest.approx(K_TRUE[0, 0], rel=0.005)
    assert cal.fy == pytest.approx(K_TRUE[1, 1], rel=0.005)
    assert cal.cx == pytest.approx(K_TRUE[0, 2], abs=2.0)
    assert cal.cy == pytest.approx(K_TRUE[1, 2], abs=2.0)
    assert cal.dist[0] == pytest.approx(DIST_TRUE[0], abs=0.02)
    # the distortion model, not just k1, is right: undistorting the true projection of an edge point
    # with the recovered model lands where the true model does
    p = np.array([[[200.0, 150.0]], [[600.0, 450.0]]])  # inside the area the boards cover
    np.testing.assert_allclose(
        cv2.undistortPoints(p, np.array([[cal.fx, 0, cal.cx], [0, cal.fy, cal.cy], [0, 0, 1]]), np.array(cal.dist)),
        cv2.undistortPoints(p, K_TRUE, DIST_TRUE), atol=0.004)

    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["rms_reprojection_px"] == pytest.approx(cal.rms_px)
    cfg = load_config(config)
    assert (cfg.camera.width, cfg.camera.height) == (W_PX, H_PX)
    assert cfg.camera.fx == pytest.approx(cal.fx, abs=1e-3) and cfg.camera.cy == pytest.approx(cal.cy, abs=1e-3)
    assert len(cfg.camera.dist) == 5 and cfg.camera.dist[0] == pytest.approx(cal.dist[0], abs=1e-7)
    edited = config.read_text()
    assert "dist = [" in edited and "# OpenCV order k1 k2 p1 p2 k3" in edited
    assert all(line in edited.splitlines() for line in original.splitlines() if line.startswith("#"))


def test_too_few_boards_is_a_clear_error(board_images, tmp_path):
    with pytest.raises(CalibrationError, match=r"found in 0 of 2 images.*count inner corners"):
        calibrate_from_images(board_images[:2], (10, 7), SQUARE_M)  # wrong board size
    with pytest.raises(CalibrationError, match="found in 2 of 2 images; need at least 3"):
        calibrate_from_images(board_images[:2], BOARD, SQUARE_M)


@pytest.mark.parametrize("board", ["9", "9x", "x6", "1x6", "axb", ""])
def test_bad_board_spec(board):
    with pytest.raises(CalibrationError, match="COLSxROWS"):
        parse_board(board)


def test_cli_error_is_one_line(tmp_path):
    config = tmp_path / "cell.toml"
    config.write_text(EXAMPLE_CONFIG.read_text())
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((60, 80, 3), 200, np.uint8))
    proc = subprocess.run([*pickcell_cmd(), "calibrate", "camera", str(blank), "--board", "9x6", "--square-m", "0.025",
                           "--config", str(config)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("pickcell: error: the 9x6 checkerboard (inner corners) was found in 0 of 1")
    assert config.read_text() == EXAMPLE_CONFIG.read_text()
