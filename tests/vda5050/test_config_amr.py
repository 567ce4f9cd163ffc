"""The [amr] table: its keys as the issue names them, and clear errors."""

from __future__ import annotations

import pytest

from schemas.config import parse_config
from schemas.errors import ConfigError

OBJ = [{"name": "red-puck", "width_m": 0.04, "height_m": 0.04, "hsv": [[0, 1, 1, 10, 255, 255]]}]


def test_defaults_and_a_full_table(tmp_path):
    cfg = parse_config({"amr": {"station": "mill-1"}})
    a = cfg.amr
    assert (a.protocol, a.interface_name, a.major_version, a.vehicles, a.load_types) == ("vda5050", "uagv", "v2", "*", {})
    full = parse_config({"objects": OBJ, "amr": {
        "protocol": "vda5050", "mqtt_url": "mqtts://broker.plant:8883", "ca_file": "ca.pem", "cert_file": "amr.pem",
        "key_file": "amr.key", "username": "cell-1", "password_file": "pw", "interface_name": "uagv",
        "major_version": "v2", "vehicles": [{"manufacturer": "Acme", "serial_number": "0001"}],
        "station": "mill-1-drop", "load_types": {"EPAL": "red-puck"}}}).amr
    assert full.vehicles[0].serial_number == "0001" and full.load_types == {"EPAL": "red-puck"}
    assert parse_config({}).amr is None


@pytest.mark.parametrize("amr, match", [
    ({}, r"amr.station: required key is missing"),
    ({"station": "s", "protocol": "mir"}, r"amr.protocol"),
    ({"station": "s", "mqtt_url": "tcp://h:1"}, r"mqtt_url must be mqtt://HOST:PORT"),
    ({"station": "s", "mqtt_url": "mqtt://h:99999"}, r"invalid port"),
    ({"station": "s", "ca_file": "ca.pem"}, r"ca_file needs an mqtts:// mqtt_url"),
    ({"station": "s", "mqtt_url": "mqtts://h:1", "cert_file": "c"}, r"cert_file and key_file go together"),
    ({"station": "s", "password_file": "pw"}, r"password_file needs username"),
    ({"station": "s", "vehicles": "all"}, r'vehicles must be "\*"'),
    ({"station": "s", "vehicles": [{"manufacturer": "a/b", "serial_number": "1"}]}, r"manufacturer"),
    ({"station": "s", "interface_name": "u#"}, r"interface_name"),
    ({"station": "s", "major_version": "v3"}, r"major_version"),
    ({"station": "s", "load_types": {"EPAL": "blue-cube"}}, r"object 'blue-cube' is not among objects"),
    ({"station": "s", "stations": "typo"}, r"amr.stations: unknown key"),
])
def test_bad_tables_are_one_clear_error(amr, match):
    with pytest.raises(ConfigError, match=match):
        parse_config({"objects": OBJ, "amr": amr})
