"""A part's look in the mock's world (what the simulated camera renders): checked, stored, reported."""

from __future__ import annotations

import pytest

from robot.mock_ur.world import World, check_look
from schemas.config import GripperConfig, MillConfig, MockConfig

ROD = {"shape": "rod", "body_bgr": [20, 20, 20], "cap_bgr": [200, 40, 40], "cap_fraction": 0.3, "specular": 0.1}


def test_a_good_look_is_kept_and_reported():
    w = World(GripperConfig(), MillConfig(), MockConfig(), emit=lambda *a, **k: None)
    w.place_part("m1", "marker", [0.3, 0.0, 0.017, 0.0, 0.0, 0.4], (0.125, 0.017, 0.017), look=ROD)
    (info,) = w.state()["parts"]
    assert info["look"] == {"shape": "rod", "body_bgr": [20.0, 20.0, 20.0], "cap_bgr": [200.0, 40.0, 40.0],
                            "cap_fraction": 0.3, "specular": 0.1}
    w.place_part("b1", "bar", [0.35, 0.0, 0.01, 0.0, 0.0, 0.0], (0.06, 0.02, 0.01))
    assert "look" not in [p for p in w.state()["parts"] if p["part_id"] == "b1"][0]


@pytest.mark.parametrize("look, words", [
    ({"shape": "sphere", "body_bgr": [1, 2, 3]}, "look.shape"),
    ({"shape": "box", "body_bgr": [1, 2]}, "look.body_bgr"),
    ({"shape": "box", "body_bgr": [1, 2, 300]}, "look.body_bgr"),
    ({"shape": "box", "body_bgr": [1, 2, 3], "glow": 1}, "unknown keys"),
    ({"shape": "rod", "body_bgr": [1, 2, 3], "cap_bgr": [4, 5, 6], "cap_fraction": 0.9}, "cap_fraction"),
    ({"shape": "box", "body_bgr": [1, 2, 3], "specular": float("nan")}, "specular"),
    ("red", "must be an object"),
])
def test_a_bad_look_is_refused_with_its_key(look, words):
    with pytest.raises(ValueError, match=words):
        check_look(look)
