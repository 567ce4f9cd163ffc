"""The multi-cell topology on loopback: a plant router and cell-1's router joined to it over
mutual TLS, each with its rendered ACL. Deliveries come down, job states go up, vision stays."""

from __future__ import annotations

import pytest

from schemas import keys
from schemas.cell import DeliveryEvent
from schemas.config import ZenohConfig
from schemas.tls import open_bus
from schemas.vision import DetectionFrame
from tests.conftest import free_port, wait_for
from tests.deploy.conftest import CELL, make_certs, render
from tests.deploy.test_security import Inbox, delivery, frame, job, publish_until_received

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def topology(certs, routers):
    root = certs["root"]
    plant_certs = make_certs(root / "plant", "plant", "--ca", str(certs["cell1"]), "--identities", "monitor")
    plant_port, cell_port = free_port(), free_port()
    plant_ep, cell_ep = f"tls/127.0.0.1:{plant_port}", f"tls/127.0.0.1:{cell_port}"
    plant_conf = render(["plant-config", "--cell", CELL, "--cell", "cell-2", "--certs", str(plant_certs),
                         "--listen", plant_ep], root / "plant.json5")
    cell_conf = render(["router-config", "--cell", CELL, "--certs", str(certs["cell1"]), "--listen", cell_ep,
                        "--connect", plant_ep], root / "cell-joined.json5")
    routers.start(plant_conf, plant_port)
    routers.start(cell_conf, cell_port)
    return {"plant": plant_ep, "cell": cell_ep, "plant_certs": plant_certs}


def bus(endpoint, certs_dir, identity):
    return open_bus(ZenohConfig(connect=(endpoint,)), tls_dir=certs_dir, identity=identity, open_timeout_ms=5000)


def test_delivery_from_the_plant_reaches_the_cell_robot_and_jobs_go_up(topology, certs):
    d = certs["cell1"]
    with bus(topology["cell"], d, "robot") as robot, bus(topology["plant"], d, "amr") as amr, \
            bus(topology["plant"], topology["plant_certs"], "monitor") as monitor:
        deliveries, jobs_at_amr, jobs_at_plant = Inbox(), Inbox(), Inbox()
        robot.subscribe(keys.delivery_key(CELL), DeliveryEvent, deliveries)
        amr.subscribe(keys.jobs_wildcard(CELL), type(job("x")), jobs_at_amr)
        monitor.subscribe(keys.jobs_wildcard(CELL), type(job("x")), jobs_at_plant)
        publish_until_received(amr, keys.delivery_key(CELL), lambda n: delivery(f"d{n}"), deliveries,
                               "delivery_id", "delivery plant -> cell robot")
        publish_until_received(robot, keys.job_key(CELL, "j1"), lambda n: job("j1"), jobs_at_amr, "job_id",
                               "job cell -> plant amr")
        wait_for(lambda: jobs_at_plant.items, 10, what="job at the plant monitor")


def test_vision_stays_in_the_cell(topology, certs):
    """The plant monitor may not subscribe to vision/**: the frame published after the sync frame
    reaches the cell's robot, never the plant. The plant monitor's job subscription is the
    positive control that the link works."""
    d = certs["cell1"]
    with bus(topology["cell"], d, "robot") as robot, bus(topology["cell"], d, "vision") as vision, \
            bus(topology["plant"], topology["plant_certs"], "monitor") as monitor:
        at_robot, at_plant, jobs_at_plant = Inbox(), Inbox(), Inbox()
        monitor.subscribe(keys.detections_key(CELL), DetectionFrame, at_plant)
        monitor.subscribe(keys.jobs_wildcard(CELL), type(job("x")), jobs_at_plant)
        robot.subscribe(keys.detections_key(CELL), DetectionFrame, at_robot)
        publish_until_received(robot, keys.job_key(CELL, "j2"), lambda n: job("j2"), jobs_at_plant, "job_id",
                               "job at the plant monitor")
        publish_until_received(vision, keys.detections_key(CELL), frame, at_robot, "seq", "frame at the robot")
        # the job after the frames travels the same cell -> plant link; once it arrived, any frame
        # routed to the plant would have arrived too (same priority, reliable)
        robot.publish(keys.job_key(CELL, "after"), job("after"), reliable=True)
        wait_for(lambda: "after" in jobs_at_plant.ids("job_id"), 10, what="job after the frames at the plant")
        assert at_plant.items == []
