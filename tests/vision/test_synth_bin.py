"""`pickcell synth` on the bin cell: images of the scene family and truth.csv with class, length_m, width_m."""

from __future__ import annotations

import csv
import subprocess

import cv2

from tests.conftest import pickcell_cmd
from tests.vision._vision_helpers import REPO

BIN = REPO / "config" / "bin.example.toml"


def run(*args, timeout=120):
    return subprocess.run([*pickcell_cmd(), *args], capture_output=True, text=True, timeout=timeout)


def test_synth_writes_family_images_and_truth(tmp_path):
    out = tmp_path / "ds"
    r = run("synth", "--config", str(BIN), "--out", str(out), "--count", "3", "--seed", "4")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((out / "truth.csv").open()))
    assert {"class", "length_m", "width_m", "ws_x_m", "ws_yaw_rad"} <= set(rows[0])
    images = sorted(p.name for p in out.glob("scene_*.png"))
    assert images == ["scene_0000.png", "scene_0001.png", "scene_0002.png"]
    assert {r["image"] for r in rows} <= set(images)
    for row in rows:
        assert row["class"] in {"marker", "bar", "puck"} and row["class"] == row["label"]
        length, width = float(row["length_m"]), float(row["width_m"])
        assert length >= width > 0
        nominal = {"marker": (0.125, 0.017), "bar": (0.060, 0.020), "puck": (0.040, 0.040)}[row["class"]]
        assert abs(length / nominal[0] - 1) <= 0.05 + 1e-6 and abs(width / nominal[1] - 1) <= 0.05 + 1e-6
        assert 0 < float(row["ws_x_m"]) < 0.40 and 0 < float(row["ws_y_m"]) < 0.30
    img = cv2.imread(str(out / images[0]))
    assert img.shape == (720, 1280, 3)
    # the same seed renders the same scenes
    again = tmp_path / "again"
    assert run("synth", "--config", str(BIN), "--out", str(again), "--count", "1", "--seed", "4").returncode == 0
    assert (cv2.imread(str(again / "scene_0000.png")) == img).all()


def test_synth_bad_part_count_is_one_line(tmp_path):
    r = run("synth", "--config", str(BIN), "--out", str(tmp_path / "x"), "--count", "2", "--objects", "9")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "--objects" in r.stderr
