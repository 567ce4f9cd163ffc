"""`pickcell detect` / `pickcell synth` as processes: JSON lines and clean errors."""

from __future__ import annotations

import subprocess

from schemas.vision import DetectionFrame
from tests.conftest import EXAMPLE_CONFIG, pickcell_cmd


def run(*args, timeout=60):
    return subprocess.run([*pickcell_cmd(), *args], capture_output=True, text=True, timeout=timeout)


def test_synth_then_detect_json_and_bad_images(tmp_path):
    scene = tmp_path / "scene.png"
    r = run("synth", "--config", str(EXAMPLE_CONFIG), "--out", str(scene))
    assert r.returncode == 0, r.stderr
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n" + b"not really" * 20)
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    missing = tmp_path / "missing.png"
    ann = tmp_path / "ann"
    r = run("detect", str(scene), str(corrupt), str(empty), str(missing), str(scene),
            "--config", str(EXAMPLE_CONFIG), "--json", "--annotate", str(ann))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 2  # the two good images, the bad ones reported and skipped
    for line in lines:
        msg = DetectionFrame.model_validate_json(line)
        assert msg.source == str(scene) and msg.frame_id == "camera"
        (d,) = msg.detections  # the example scene: one puck at table (0.40, -0.03)
        assert abs(d.position_m[0] - 0.05) < 0.001 and abs(d.position_m[1] - 0.03) < 0.001
    err = r.stderr
    assert "corrupt" in err and "empty" in err and "not found" in err
    assert (ann / "scene.annotated.png").is_file()


def test_bad_configs_give_one_clear_line(tmp_path):
    scene = tmp_path / "scene.png"
    assert run("synth", "--config", str(EXAMPLE_CONFIG), "--out", str(scene)).returncode == 0
    text = EXAMPLE_CONFIG.read_text()
    cases = {
        "typo": (text.replace("width_m = 0.040", "widht_m = 0.040"), "widht_m"),
        "inverted": (text.replace("[0, 120, 70, 10, 255, 255]", "[10, 120, 70, 0, 255, 255]"), "inverted"),
    }
    for name, (body, needle) in cases.items():
        cfg = tmp_path / f"{name}.toml"
        cfg.write_text(body)
        r = run("detect", str(scene), "--config", str(cfg), "--json")
        assert r.returncode == 2, name
        assert r.stdout == ""
        assert "Traceback" not in r.stderr
        errs = [ln for ln in r.stderr.splitlines() if ln.startswith("pickcell: error:")]
        assert len(errs) == 1 and needle in errs[0], r.stderr
