"""Seed eq. (2) linear calibration: the fit, the CSV checks, the config round trip, the CLI."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from agent.vision.calibration import (
    CalibrationError,
    fit_linear,
    read_pairs_csv,
    run_calibrate_linear,
)
from schemas.config import load_config
from schemas.errors import ConfigError
from tests.conftest import EXAMPLE_CONFIG, REPO, pickcell_cmd


def _pairs(rng: np.random.Generator, k: float, d: float, noise_m: float = 0.0003, repeats: int = 20):
    # The seed's protocol: the object at ten positions 4 cm apart, many samples at each.
    true_m = np.repeat(np.linspace(-0.18, 0.18, 10), repeats)
    measured_m = k * true_m + d + rng.normal(0.0, noise_m, true_m.size)
    return true_m, measured_m


def _write_csv(path, true_m, measured_m, header="true_m,measured_m"):
    lines = [header] + [f"{t:.6f},{m:.6f}" for t, m in zip(true_m, measured_m, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_fit_recovers_k_and_d():
    rng = np.random.default_rng(7)
    k_true, d_true = rng.uniform(0.9, 1.1), rng.uniform(-0.01, 0.01)
    true_m, measured_m = _pairs(rng, k_true, d_true)
    fit = fit_linear(true_m, measured_m)
    assert fit.k == pytest.approx(k_true, abs=2e-3)
    assert fit.d == pytest.approx(d_true, abs=1e-4)
    assert fit.rms_residual_m == pytest.approx(0.0003, rel=0.2)
    # eq. (2) undoes the error: corrected measurements land on the truth within the noise
    assert np.max(np.abs(fit.correct(measured_m) - true_m)) < 0.0015


def test_round_trip_writes_config_and_keeps_comments(tmp_path, capsys):
    rng = np.random.default_rng(11)
    k_true, d_true = 1.046, -0.0131  # about the seed's Z error: 67.587 cm seen for 69 cm
    true_m, measured_m = _pairs(rng, k_true, d_true)
    csv = _write_csv(tmp_path / "z.csv", true_m, measured_m)
    config = tmp_path / "cell.toml"
    original = EXAMPLE_CONFIG.read_text()
    config.write_text(original)

    result = run_calibrate_linear(csv, "z", config, None)

    cfg = load_config(config)
    assert cfg.calibration.z.k == pytest.approx(k_true, abs=2e-3)
    assert cfg.calibration.z.d == pytest.approx(d_true, abs=1e-4)
    assert (cfg.calibration.x.k, cfg.calibration.x.d) == (1.0, 0.0)
    edited = config.read_text()
    # every comment and every other line survive; only the z line changed
    comments = [line for line in original.splitlines() if "#" in line]
    assert all(c in edited.splitlines() for c in comments)
    changed = [(a, b) for a, b in zip(original.splitlines(), edited.splitlines(), strict=True) if a != b]
    assert len(changed) == 1 and changed[0][1].startswith("z = {")
    assert cfg.model_dump(exclude={"calibration"}) == load_config(EXAMPLE_CONFIG).model_dump(exclude={"calibration"})
    plot = tmp_path / "z-z.png"
    assert result["plot"] == str(plot) and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert '"k": ' in capsys.readouterr().out


def test_adds_a_missing_calibration_table(tmp_path, capsys):
    true_m, measured_m = _pairs(np.random.default_rng(3), 0.98, 0.002)
    csv = _write_csv(tmp_path / "x.csv", true_m, measured_m)
    config = tmp_path / "cell.toml"
    config.write_text('# my cell\n[cell]\nid = "c9"  # the id\n')
    run_calibrate_linear(csv, "x", config, tmp_path / "plot.png")
    text = config.read_text()
    assert text.startswith('# my cell\n[cell]\nid = "c9"  # the id\n')
    cfg = load_config(config)
    assert cfg.calibration.x.k == pytest.approx(0.98, abs=2e-3) and cfg.cell.id == "c9"
    assert (tmp_path / "plot.png").is_file()


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("", "empty"),
        ("true,measured\n0.1,0.1\n0.2,0.2\n0.3,0.3\n", "header must name the columns true_m,measured_m"),
        ("true_m,measured_m\n0.1,0.1\n0.2,0.2\n", "at least 3"),
        ("true_m,measured_m\n0.1,0.1\n0.1,0.11\n0.1,0.12\n", "degenerate fit: every true value"),
        ("true_m,measured_m\n0.1,0.5\n0.2,0.5\n0.3,0.5\n", "degenerate fit: slope"),
        ("true_m,measured_m\n0.1,0.1\n0.2,abc\n0.3,0.3\n", "line 3"),
        ("true_m,measured_m\n0.1,0.1\n0.2,nan\n0.3,0.3\n", "finite"),
    ],
)
def test_bad_csv_is_a_clear_error(tmp_path, content, match):
    csv = tmp_path / "bad.csv"
    csv.write_text(content)
    config = tmp_path / "cell.toml"
    config.write_text(EXAMPLE_CONFIG.read_text())
    with pytest.raises(CalibrationError, match=match):
        run_calibrate_linear(csv, "x", config, tmp_path / "p.png")
    assert config.read_text() == EXAMPLE_CONFIG.read_text()  # nothing written


def test_columns_may_come_in_any_order_with_comments(tmp_path):
    csv = tmp_path / "c.csv"
    csv.write_text("# positions along x\nmeasured_m,true_m\n0.11,0.1\n\n0.22,0.2\n0.33,0.3\n")
    true_m, measured_m = read_pairs_csv(csv)
    np.testing.assert_allclose(true_m, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(measured_m, [0.11, 0.22, 0.33])


def test_bad_axis_and_missing_config(tmp_path):
    true_m, measured_m = _pairs(np.random.default_rng(1), 1.0, 0.0)
    csv = _write_csv(tmp_path / "x.csv", true_m, measured_m)
    with pytest.raises(CalibrationError, match="--axis must be x, y or z"):
        run_calibrate_linear(csv, "w", tmp_path / "cell.toml", None)
    with pytest.raises(ConfigError, match="--config PATH is required"):
        run_calibrate_linear(csv, "x", None, None)
    with pytest.raises(ConfigError, match="config file not found"):
        run_calibrate_linear(csv, "x", tmp_path / "missing.toml", None)


def test_cli_prints_one_line_error_and_exit_2(tmp_path):
    csv = tmp_path / "bad.csv"
    csv.write_text("true_m,measured_m\n0.1,0.1\n")
    config = tmp_path / "cell.toml"
    config.write_text(EXAMPLE_CONFIG.read_text())
    proc = subprocess.run([*pickcell_cmd(), "calibrate", "linear", str(csv), "--axis", "x", "--config", str(config)],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == ["pickcell: error: need at least 3 (true, measured) pairs, got 1"]
