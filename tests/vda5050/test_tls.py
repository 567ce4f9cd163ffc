"""The bridge over a TLS listener (mutual TLS): certificates made here with `cryptography`."""

from __future__ import annotations

import pytest

from agent.vda5050.bridge import AmrBridge, mqtt_settings
from agent.vda5050.broker import BrokerTls, Mosquitto
from agent.vda5050.mqtt import MqttLink, MqttSettings
from schemas.config import parse_config
from schemas.errors import ConfigError
from tests.conftest import wait_for
from tests.vda5050.helpers import (
    STATION,
    ScriptedVehicle,
    StationWatcher,
    action_state,
    drop,
    drop_order,
    make_tls_files,
    needs_mosquitto,
)

pytestmark = [pytest.mark.integration, needs_mosquitto]
OBJ = [{"name": "red-puck", "width_m": 0.04, "height_m": 0.04, "hsv": [[0, 1, 1, 10, 255, 255]]}]


@pytest.fixture(scope="module")
def tls_broker(tmp_path_factory):
    files = make_tls_files(tmp_path_factory.mktemp("tls"))
    b = Mosquitto(tmp_path_factory.mktemp("mosquitto-tls"),
                  tls=BrokerTls(files["ca"], files["server_cert"], files["server_key"]))
    b.start()
    yield b, files
    b.stop()


def test_bridge_over_mutual_tls(tls_broker, zenoh_router, tmp_path):
    from schemas.bus import ZenohBus, zenoh_config_json
    from tests.vda5050.helpers import StandInRobot

    broker, files = tls_broker
    # the config names the files relative to itself, as a deployed config would
    for k in ("ca", "client_cert", "client_key"):
        (tmp_path / files[k].name).write_bytes(files[k].read_bytes())
    cfg = parse_config({"objects": OBJ, "amr": {
        "mqtt_url": broker.tls_url, "ca_file": "ca.pem", "cert_file": "amr.pem", "key_file": "amr.key",
        "station": STATION, "load_types": {"EPAL": "red-puck"}}})
    settings = mqtt_settings(cfg.amr, tmp_path)
    assert settings.tls and settings.ca_file == str(tmp_path / "ca.pem")
    fleet = MqttSettings(broker.host, broker.tls_port, tls=True, ca_file=str(files["ca"]),
                         cert_file=str(files["client_cert"]), key_file=str(files["client_key"]))
    with ZenohBus(zenoh_config_json(connect=[zenoh_router])) as bus, \
            ZenohBus(zenoh_config_json(connect=[zenoh_router])) as robot_bus:
        robot = StandInRobot(robot_bus, cfg.cell.id)
        bridge = AmrBridge(cfg, bus, settings=settings)
        bridge.start()
        watcher = StationWatcher(fleet, bridge.station_topic, "tls-fleet")
        v = None
        try:
            assert bridge.link.wait_connected(10), broker.log_tail()
            wait_for(lambda: watcher.last is not None and watcher.last.ready, 10, what="station ready over TLS")
            v = ScriptedVehicle(fleet, serial="0042")
            v.send_order(drop_order("o1", drop("d1"), serial="0042"))
            v.send_state("o1", action_state("d1", "FINISHED"))
            wait_for(lambda: robot.delivery_ids() == {"Acme-0042-o1-d1"}, 15, what="the delivery over TLS")
            wait_for(lambda: watcher.last.last_delivery_id == "Acme-0042-o1-d1" and watcher.last.last_job_state == "loaded"
                     and watcher.last.ready, 10, what="station update")
        finally:
            if v is not None:
                v.stop()
            watcher.stop()
            bridge.stop()
            robot.close()


@pytest.mark.parametrize("who", ["plain", "no-client-cert", "rogue-ca"])
def test_the_tls_listener_refuses_strangers(tls_broker, who):
    broker, files = tls_broker
    if who == "plain":  # no TLS at all on the TLS port
        s = MqttSettings(broker.host, broker.tls_port, reconnect_min_s=5)
    elif who == "no-client-cert":
        s = MqttSettings(broker.host, broker.tls_port, tls=True, ca_file=str(files["ca"]), reconnect_min_s=5)
    else:
        s = MqttSettings(broker.host, broker.tls_port, tls=True, ca_file=str(files["ca"]),
                         cert_file=str(files["rogue_cert"]), key_file=str(files["rogue_key"]), reconnect_min_s=5)
    link = MqttLink(s, f"stranger-{who}")
    link.start()
    try:
        # the control: a trusted client connects to the same listener within this time
        trusted = MqttLink(MqttSettings(broker.host, broker.tls_port, tls=True, ca_file=str(files["ca"]),
                                        cert_file=str(files["client_cert"]), key_file=str(files["client_key"])),
                           f"trusted-{who}")
        trusted.start()
        try:
            assert trusted.wait_connected(10)
        finally:
            trusted.stop()
        assert not link.wait_connected(1.0)
    finally:
        link.stop()


def test_missing_tls_files_are_a_clear_error(tmp_path):
    cfg = parse_config({"amr": {"mqtt_url": "mqtts://127.0.0.1:8883", "ca_file": "nope.pem", "station": "s"}})
    with pytest.raises(ConfigError, match=r"\[amr\] ca_file not found: .*nope.pem"):
        mqtt_settings(cfg.amr, tmp_path)
