import pytest

from schemas.config import load_config, parse_config
from schemas.errors import ConfigError
from tests.conftest import EXAMPLE_CONFIG


def test_example_config_loads():
    cfg = load_config(EXAMPLE_CONFIG)
    assert cfg.cell.id == "cell-1"
    assert cfg.objects[0].name == "red-puck"
    assert cfg.objects[0].resolved_shape == "cylinder"


def test_unknown_key_is_named():
    with pytest.raises(ConfigError, match=r"objects\[0\]\.widht_m: unknown key"):
        parse_config({"objects": [{"name": "a", "widht_m": 0.04, "width_m": 0.04, "height_m": 0.04,
                                   "hsv": [[0, 0, 0, 10, 255, 255]]}]})


def test_inverted_hsv_range_names_key_and_value():
    with pytest.raises(ConfigError, match=r"objects\[0\]\.hsv: .*inverted.*got \[\[20, 0, 0, 10, 255, 255\]\]"):
        parse_config({"objects": [{"name": "a", "width_m": 0.04, "height_m": 0.04,
                                   "hsv": [[20, 0, 0, 10, 255, 255]]}]})


def test_hsv_out_of_scale():
    with pytest.raises(ConfigError, match="outside the OpenCV scale"):
        parse_config({"objects": [{"name": "a", "width_m": 0.04, "height_m": 0.04,
                                   "hsv": [[0, 0, 0, 200, 255, 255]]}]})


def test_zone_inverted():
    with pytest.raises(ConfigError, match="pick: .*zone_min_m must be below zone_max_m"):
        parse_config({"pick": {"zone_min_m": [0, 0, 0], "zone_max_m": [1, -1, 1]}})


def test_bad_transform():
    with pytest.raises(ConfigError, match="handeye.T_base_camera: .*proper rotation"):
        parse_config({"handeye": {"T_base_camera": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}})


def test_bad_toml_and_missing_file(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[cell\nid=1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")


def test_wrong_type_names_value():
    with pytest.raises(ConfigError, match=r"camera\.fx: .*got 'abc'"):
        parse_config({"camera": {"fx": "abc"}})
