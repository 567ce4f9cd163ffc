"""schemas.tls: `--tls DIR --identity NAME` onto the `[zenoh]` section."""

from __future__ import annotations

from pathlib import Path

import pytest

from schemas.config import TlsConfig, ZenohConfig
from schemas.errors import ConfigError
from schemas.tls import bus_config, tls_from_dir


def fake_dir(tmp_path: Path, *names: str) -> Path:
    for n in names:
        (tmp_path / n).write_text("x")
    return tmp_path


def test_tls_dir_and_identity_expand_to_the_three_files(tmp_path):
    d = fake_dir(tmp_path, "ca.pem", "vision.pem", "vision.key")
    out = bus_config(ZenohConfig(), connect=["tls/localhost:7447"], tls_dir=d, identity="vision")
    assert out.connect == ("tls/localhost:7447",)
    assert out.tls == TlsConfig(root_ca_certificate=str(d / "ca.pem"), connect_certificate=str(d / "vision.pem"),
                                connect_private_key=str(d / "vision.key"), enable_mtls=True)


def test_without_tls_options_the_config_is_unchanged():
    z = ZenohConfig()
    assert bus_config(z) is z
    assert bus_config(z, connect=["tcp/127.0.0.1:9"]).connect == ("tcp/127.0.0.1:9",)


@pytest.mark.parametrize("kwargs,match", [
    ({"tls_dir": "DIR"}, "go together"),
    ({"identity": "vision"}, "go together"),
    ({"tls_dir": "DIR", "identity": "robot", "connect": ["tls/h:1"]}, "robot.pem"),
    ({"tls_dir": "DIR", "identity": "../x", "connect": ["tls/h:1"]}, "invalid --identity"),
    ({"tls_dir": "DIR", "identity": "vision"}, "not encrypted"),  # [zenoh].connect default is tcp/
])
def test_errors_name_the_problem(tmp_path, kwargs, match):
    d = fake_dir(tmp_path, "ca.pem", "vision.pem", "vision.key")
    kwargs = {k: (d if v == "DIR" else v) for k, v in kwargs.items()}
    with pytest.raises(ConfigError, match=match):
        bus_config(ZenohConfig(), **kwargs)


def test_tls_table_with_a_tcp_endpoint_is_refused():
    z = ZenohConfig(connect=("tcp/127.0.0.1:7447",), tls=TlsConfig(root_ca_certificate="/ca.pem"))
    with pytest.raises(ConfigError, match="not encrypted"):
        bus_config(z)


def test_missing_ca_is_named(tmp_path):
    with pytest.raises(ConfigError, match="ca.pem"):
        tls_from_dir(tmp_path, "vision")
