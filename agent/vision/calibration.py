"""Calibration: per-axis linear (seed 000, eq. 2) and camera intrinsics from checkerboard images.

Both write their results into the cell config with tomlkit, so the user's comments and layout
survive, and validate the edited config before writing it (atomically) back.

Linear calibration, seed equation (2): a measurement y of a true value x is modelled as
y = k·x + d, fitted with `numpy.polyfit(true, measured, 1)`; the detector then reports
x = (y − d)/k. The CSV holds one pair per line with the header `true_m,measured_m` (metres; a
row may repeat a position, as the seed's 100 samples per position do).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from schemas.config_edit import edit_config, table
from schemas.errors import ConfigError, ImageError, PickcellError

log = logging.getLogger(__name__)

CSV_COLUMNS = ("true_m", "measured_m")
MIN_PAIRS = 3
MIN_BOARD_VIEWS = 3
RECOMMENDED_BOARD_VIEWS = 10


class CalibrationError(PickcellError):
    """The calibration data cannot give a usable result (too few or degenerate samples)."""


# ----------------------------------------------------------------------------- config editing


# ----------------------------------------------------------------------------- linear (eq. 2)


@dataclass(frozen=True)
class LinearFit:
    """measured = k·true + d (d in metres); `rms_residual_m` of the fit; `n` pairs."""

    k: float
    d: float
    rms_residual_m: float
    n: int

    def correct(self, measured_m: np.ndarray | float) -> np.ndarray | float:
        """Seed eq. (2): true = (measured − d) / k."""
        return (np.asarray(measured_m) - self.d) / self.k


def read_pairs_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read (true_m, measured_m) columns. Raises `CalibrationError` naming the file and line."""
    p = Path(path)
    try:
        f = p.open(newline="", encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"CSV not found: {p}") from None
    except OSError as e:
        raise CalibrationError(f"cannot read CSV {p}: {e.strerror}") from None
    true_m: list[float] = []
    measured_m: list[float] = []
    with f:
        reader = csv.reader(line for line in f if line.strip() and not line.lstrip().startswith("#"))
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise CalibrationError(f"CSV {p} is empty: expected the header {','.join(CSV_COLUMNS)}") from None
        except csv.Error as e:
            raise CalibrationError(f"CSV {p} is malformed: {e}") from None
        missing = [c for c in CSV_COLUMNS if c not in header]
        if missing:
            raise CalibrationError(f"CSV {p}: header must name the columns {','.join(CSV_COLUMNS)} "
                                   f"(got {','.join(header)!r})")
        i_true, i_meas = header.index("true_m"), header.index("measured_m")
        try:
            for row in reader:
                try:
                    t, m = float(row[i_true]), float(row[i_meas])
                except (ValueError, IndexError):
                    raise CalibrationError(f"CSV {p} line {reader.line_num}: expected two numbers "
                                           f"true_m,measured_m, got {','.join(row)!r}") from None
                if not (math.isfinite(t) and math.isfinite(m)):
                    raise CalibrationError(f"CSV {p} line {reader.line_num}: values must be finite, got {row!r}")
                true_m.append(t)
                measured_m.append(m)
        except csv.Error as e:
            raise CalibrationError(f"CSV {p} is malformed: {e}") from None
    return np.asarray(true_m), np.asarray(measured_m)


def fit_linear(true_m: np.ndarray, measured_m: np.ndarray) -> LinearFit:
    """Fit measured = k·true + d with numpy.polyfit. Raises `CalibrationError` with fewer than
    `MIN_PAIRS` pairs, fewer than 2 distinct true values, or a slope that is (nearly) zero."""
    t, m = np.asarray(true_m, dtype=float), np.asarray(measured_m, dtype=float)
    if t.shape != m.shape or t.ndim != 1:
        raise CalibrationError(f"true and measured must be equal-length 1-D arrays, got {t.shape} and {m.shape}")
    if len(t) < MIN_PAIRS:
        raise CalibrationError(f"need at least {MIN_PAIRS} (true, measured) pairs, got {len(t)}")
    spread_m = float(np.ptp(t))
    if spread_m <= 1e-9 * max(1.0, float(np.max(np.abs(t)))):
        raise CalibrationError(f"degenerate fit: every true value is {t[0]!r}; place the object at "
                               "several known positions along the axis")
    with warnings.catch_warnings():
        warnings.simplefilter("error", np.exceptions.RankWarning)
        try:
            k, d = np.polyfit(t, m, 1)
        except (np.exceptions.RankWarning, np.linalg.LinAlgError) as e:
            raise CalibrationError(f"degenerate fit: {e}") from None
    k, d = float(k), float(d)
    if not (math.isfinite(k) and math.isfinite(d)) or abs(k) < 1e-3:
        raise CalibrationError(f"degenerate fit: slope k = {k:.3g}; the measurements do not follow the "
                               "true values (wrong axis or column?)")
    residual = m - (k * t + d)
    return LinearFit(k=k, d=d, rms_residual_m=float(np.sqrt(np.mean(residual**2))), n=len(t))


def write_axis_calibration(config_path: Path | None, axis: str, k: float, d: float) -> Path:
    """Set `[calibration] <axis> = { k = ..., d = ... }` in the config, keeping everything else."""
    import tomlkit

    def edit(doc: Any) -> None:
        cal = table(doc, "calibration")
        if axis in cal and hasattr(cal[axis], "__setitem__"):
            cal[axis]["k"] = k  # update in place: an inline table stays inline, a [calibration.x] stays
            cal[axis]["d"] = d
        else:
            entry = tomlkit.inline_table()
            entry.update({"k": k, "d": d})
            cal[axis] = entry

    return edit_config(config_path, edit)


def plot_linear(true_m: np.ndarray, measured_m: np.ndarray, fit: LinearFit, axis: str, path: Path) -> Path:
    """Measured vs. true with the fitted line (red) and the ideal line (green), as seed Fig. 3."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_mm, m_mm = np.asarray(true_m) * 1e3, np.asarray(measured_m) * 1e3
    line_mm = np.array([t_mm.min(), t_mm.max()])
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=100)
    try:
        ax.plot(t_mm, m_mm, "o", color="0.3", markersize=4, label=f"measurements (n = {fit.n})")
        ax.plot(line_mm, fit.k * line_mm + fit.d * 1e3, "-", color="red",
                label=f"fit: measured = {fit.k:.5f}·true {fit.d * 1e3:+.3f} mm")
        ax.plot(line_mm, line_mm, "--", color="green", label="ideal: measured = true")
        ax.set_xlabel(f"true {axis} (mm)")
        ax.set_ylabel(f"measured {axis} (mm)")
        ax.set_title(f"Linear calibration of {axis}: x = (y − d)/k, RMS residual {fit.rms_residual_m * 1e3:.3f} mm")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left")
        fig.tight_layout()
        try:
            fig.savefig(path)
        except OSError as e:
            raise CalibrationError(f"cannot save the plot {path}: {e.strerror or e}") from None
    finally:
        plt.close(fig)
    return path


def run_calibrate_linear(csv_path: Path, axis: str, config_path: Path | None,
                         plot_path: Path | None = None) -> dict[str, Any]:
    """`pickcell calibrate linear CSV --axis x|y|z --config PATH [--plot PNG]`.

    Fits k, d (seed eq. 2), writes them into the config's `[calibration]`, saves the plot
    (default: `<csv stem>-<axis>.png` next to the CSV) and prints one JSON line on stdout."""
    if axis not in ("x", "y", "z"):
        raise CalibrationError(f"--axis must be x, y or z, got {axis!r}")
    if config_path is None:
        raise ConfigError("--config PATH is required: k and d are written into that file")
    true_m, measured_m = read_pairs_csv(Path(csv_path))
    fit = fit_linear(true_m, measured_m)
    if abs(fit.k - 1.0) > 0.2:
        log.warning("k = %.4f is far from 1: check that the CSV holds %s values in metres", fit.k, axis)
    plot = Path(plot_path) if plot_path is not None else Path(csv_path).with_name(f"{Path(csv_path).stem}-{axis}.png")
    k, d = round(fit.k, 7), round(fit.d, 7)
    written = write_axis_calibration(config_path, axis, k, d)
    plot_linear(true_m, measured_m, fit, axis, plot)
    result = {"axis": axis, "k": k, "d_m": d, "rms_residual_m": fit.rms_residual_m, "n": fit.n,
              "config": str(written), "plot": str(plot)}
    log.info("calibration %s: k = %.6f, d = %.6f m (RMS residual %.3f mm, %d pairs) -> %s", axis, k, d,
             fit.rms_residual_m * 1e3, fit.n, written)
    print(json.dumps(result))  # data on stdout
    return result


# ----------------------------------------------------------------------------- camera intrinsics


@dataclass(frozen=True)
class CameraCalibration:
    """Intrinsics in px of the image as captured; `dist` in OpenCV order k1 k2 p1 p2 k3."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...]
    width: int
    height: int
    rms_px: float
    views: int
    skipped: tuple[tuple[str, str], ...] = ()


def parse_board(board: str) -> tuple[int, int]:
    """'COLSxROWS' inner corners, e.g. '9x6' -> (9, 6). Raises `CalibrationError`."""
    cols, sep, rows = (board or "").lower().partition("x")
    try:
        c, r = int(cols), int(rows)
    except ValueError:
        c = r = 0
    if not sep or c < 2 or r < 2:
        raise CalibrationError(f"--board must be COLSxROWS inner corners, each >= 2 (e.g. 9x6), got {board!r}")
    return c, r


def _expand_images(images: Sequence[Path]) -> list[Path]:
    from agent.vision.camera.files import IMAGE_SUFFIXES

    out: list[Path] = []
    for p in map(Path, images):
        if p.is_dir():
            out.extend(sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES and q.is_file()))
        else:
            out.append(p)
    return out


def calibrate_from_images(images: Sequence[Path], board: tuple[int, int], square_m: float) -> CameraCalibration:
    """Find the checkerboard (inner corners `board` = (cols, rows), squares of `square_m`) in each
    image, refine the corners and run cv2.calibrateCamera. Unreadable images and images without
    the board are skipped (listed in `skipped`). Raises `CalibrationError` when fewer than
    `MIN_BOARD_VIEWS` images show the board or the images differ in size."""
    import cv2

    from agent.vision.camera.files import read_image

    if not square_m > 0:
        raise CalibrationError(f"--square-m must be > 0, got {square_m}")
    cols, rows = board
    obj = np.zeros((cols * rows, 3), np.float32)
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    object_points: list[np.ndarray] = []
    image_points: list[np.ndarray] = []
    skipped: list[tuple[str, str]] = []
    size: tuple[int, int] | None = None
    files = _expand_images(images)
    if not files:
        raise CalibrationError("no checkerboard images given")
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    for path in files:
        try:
            image = read_image(path)
        except ImageError as e:
            skipped.append((str(path), str(e)))
            log.warning("skipping %s", e)
            continue
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        h, w = gray.shape
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise CalibrationError(f"{path} is {w}x{h} but the first image is {size[0]}x{size[1]}: "
                                   "calibrate images of one camera mode only")
        found, corners = cv2.findChessboardCorners(gray, (cols, rows), flags=flags)
        if not found:
            skipped.append((str(path), f"no {cols}x{rows} checkerboard found"))
            log.warning("no %dx%d checkerboard found in %s", cols, rows, path)
            continue
        corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria)
        object_points.append(obj)
        image_points.append(corners)
    if len(image_points) < MIN_BOARD_VIEWS:
        raise CalibrationError(
            f"the {cols}x{rows} checkerboard (inner corners) was found in {len(image_points)} of {len(files)} "
            f"images; need at least {MIN_BOARD_VIEWS} (check --board: count inner corners, not squares)")
    if len(image_points) < RECOMMENDED_BOARD_VIEWS:
        log.warning("only %d views of the board; %d or more, tilted and spread over the image, give "
                    "steadier intrinsics", len(image_points), RECOMMENDED_BOARD_VIEWS)
    if size is None:  # unreachable: a view implies a size; keeps the type checker honest
        raise CalibrationError("no image was read")
    rms, K, dist, _, _ = cv2.calibrateCamera(object_points, image_points, size, None, None)
    d = tuple(float(x) for x in np.ravel(dist)[:5])
    if not np.all(np.isfinite(K)) or not math.isfinite(rms):
        raise CalibrationError("calibration diverged: use more views of the board, tilted in different directions")
    return CameraCalibration(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), dist=d,
                             width=size[0], height=size[1], rms_px=float(rms), views=len(image_points),
                             skipped=tuple(skipped))


def write_camera_calibration(config_path: Path | None, cal: CameraCalibration) -> Path:
    """Set fx, fy, cx, cy, dist, width, height in `[camera]`, keeping everything else."""
    import tomlkit

    def edit(doc: Any) -> None:
        camera = table(doc, "camera")
        for key, value in (("width", cal.width), ("height", cal.height), ("fx", round(cal.fx, 4)),
                           ("fy", round(cal.fy, 4)), ("cx", round(cal.cx, 4)), ("cy", round(cal.cy, 4))):
            camera[key] = value
        dist = tomlkit.array()
        dist.extend(round(x, 8) for x in cal.dist)
        camera["dist"] = dist

    return edit_config(config_path, edit)


def run_calibrate_camera(images: Sequence[Path], board: str, square_m: float,
                         config_path: Path | None) -> CameraCalibration:
    """`pickcell calibrate camera IMAGES… --board COLSxROWS --square-m S --config PATH`.

    Writes the intrinsics into `[camera]` and prints one JSON line on stdout holding the RMS
    reprojection error (`rms_reprojection_px`) and the values written. IMAGES may name folders."""
    if config_path is None:
        raise ConfigError("--config PATH is required: the intrinsics are written into that file")
    cal = calibrate_from_images(images, parse_board(board), square_m)
    written = write_camera_calibration(config_path, cal)
    result = {"rms_reprojection_px": cal.rms_px, "views": cal.views, "skipped": len(cal.skipped),
              "width": cal.width, "height": cal.height, "fx": cal.fx, "fy": cal.fy, "cx": cal.cx, "cy": cal.cy,
              "dist": list(cal.dist), "config": str(written)}
    log.info("camera calibration from %d views: RMS reprojection error %.3f px -> %s", cal.views, cal.rms_px, written)
    print(json.dumps(result))  # data on stdout
    return cal
