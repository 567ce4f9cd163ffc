"""`pickcell amr-bridge --tls DIR --identity amr` on the deploy router (mutual TLS + default-deny ACL):
the `amr` identity's grants cover all the bridge does — publish deliveries, hear JobStatus and
RobotState, its liveliness token — with a real Mosquitto on the MQTT side."""

from __future__ import annotations

import json
import subprocess

import pytest

from agent.vda5050.broker import Mosquitto
from agent.vda5050.mqtt import MqttSettings
from tests.conftest import EXAMPLE_CONFIG, REPO, pickcell_cmd, stop_process, wait_for
from tests.deploy.conftest import CELL
from tests.deploy.test_security import client
from tests.vda5050.helpers import (
    STATION,
    ScriptedVehicle,
    StandInRobot,
    StationWatcher,
    action_state,
    drop,
    drop_order,
    needs_mosquitto,
)

pytestmark = [pytest.mark.integration, needs_mosquitto]


def test_amr_bridge_through_the_tls_router_with_the_amr_identity(cell_router, certs, tmp_path):
    d = certs["cell1"]
    with Mosquitto(tmp_path / "mosquitto") as broker:
        cfg = tmp_path / "cell.toml"
        cfg.write_text(EXAMPLE_CONFIG.read_text() + f'\n[amr]\nmqtt_url = "{broker.url}"\nstation = "{STATION}"\n'
                       '[amr.load_types]\nEPAL = "red-puck"\n', encoding="utf-8")
        settings = MqttSettings.from_url(broker.url)
        station = StationWatcher(settings, f"uagv/v2/pickcell/{CELL}/station")
        proc = subprocess.Popen([*pickcell_cmd(), "amr-bridge", "--config", str(cfg), "--connect", cell_router,
                                 "--tls", str(d), "--identity", "amr"], cwd=REPO, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)
        vehicle = None
        try:
            with client(cell_router, d, "robot") as robot_bus:
                robot = StandInRobot(robot_bus, CELL)
                try:
                    # ready: the bridge hears RobotState (robot/**) through the ACL
                    wait_for(lambda: (station.last is not None and station.last.ready) or proc.poll() is not None, 30,
                             what="station ready through the ACL")
                    assert proc.poll() is None, proc.stderr.read().decode()[-1500:]
                    vehicle = ScriptedVehicle(settings)
                    vehicle.send_order(drop_order("o1", drop("d1")))
                    vehicle.send_state("o1", action_state("d1", "FINISHED"))
                    # the delivery (amr/**) reaches the robot; its JobStatus (jobs/**) reaches the bridge
                    wait_for(lambda: robot.delivery_ids() == {"Acme-0001-o1-d1"}, 30, what="delivery through the ACL")
                    wait_for(lambda: station.last.last_job_state == "loaded", 30, what="JobStatus through the ACL")
                finally:
                    robot.close()
        finally:
            if vehicle is not None:
                vehicle.stop()
            station.stop()
            stop_process(proc)
        out = proc.stdout.read().decode().strip().splitlines() if proc.stdout else []
        counts = json.loads(out[-1])["counts"]
        assert counts["deliveries.acknowledged"] == 1 and counts["drops.deliver"] == 1, counts
