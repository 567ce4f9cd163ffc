"""`pickcell eval` tables and the dataset format `pickcell synth` writes."""

from __future__ import annotations

import json
import math

from agent.vision.evaluate import Scores, TruthItem, run_eval
from agent.vision.synth_cmd import run_synth
from tests.conftest import EXAMPLE_CONFIG


class D:
    def __init__(self, label, position_m, yaw_rad=0.0):
        self.label, self.position_m, self.yaw_rad = label, position_m, yaw_rad


def test_scores_match_count_and_orientation_error():
    s = Scores()
    truth = [TruthItem("bar", "box", (0.1, 0.1, 0.0), math.radians(179.5)),
             TruthItem("bar", "box", (0.3, 0.1, 0.0), 0.0)]
    s.add(truth, [D("bar", (0.101, 0.1, 0.0), math.radians(-0.3)), D("bar", (0.2, 0.2, 0.0))])
    t = s.table()
    assert (t["found"], t["missed"], t["false"]) == (1, 1, 1)
    assert math.isclose(t["position_err_m"]["mean"], 0.001, rel_tol=1e-6)
    assert math.isclose(math.degrees(t["orientation_err_rad"]["max"]), 0.2, rel_tol=1e-6)  # π-periodic


def test_dataset_round_trip(tmp_path, capsys):
    run_synth(EXAMPLE_CONFIG, tmp_path / "ds", count=3, seed=5)
    assert (tmp_path / "ds" / "truth.csv").read_text().startswith("image,label,shape,cam_x_m")
    assert run_eval(EXAMPLE_CONFIG, dataset=tmp_path / "ds", json_out=True) == 0
    t = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert t["objects"] == 9 and t["found"] == 9 and t["false"] == 0
    assert t["position_err_m"]["max"] < 0.0015
