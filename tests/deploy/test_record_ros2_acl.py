"""The `record` and `ros2` identities on the deployed cell router (mutual TLS + access control): the bridge's
/tf_static and liveliness tokens reach a ROS 2 client of the same identity (a late joiner, through
the publisher's cache: the `@adv` keys), and nothing the ros2 identity puts under pickcell/** reaches
the robot agent."""

from __future__ import annotations

import threading

import pytest

from agent.ros2 import messages as M
from agent.ros2.bridge import Ros2Bridge
from schemas import keys
from schemas.config import load_config
from schemas.vision import DetectionFrame
from tests.conftest import EXAMPLE_CONFIG, wait_for
from tests.deploy.conftest import CELL
from tests.deploy.test_security import Inbox, client, frame

pytestmark = pytest.mark.integration


def test_bridge_through_the_acl_reaches_a_late_ros2_client(cell_router, certs):
    import zenoh.ext as zext

    cfg = load_config(EXAMPLE_CONFIG)
    with client(cell_router, certs["cell1"], "ros2") as bus:
        bridge = Ros2Bridge(cfg, bus)
        bridge.start()
        try:
            got: list[bytes] = []
            with client(cell_router, certs["cell1"], "ros2") as ros:
                sub = zext.declare_advanced_subscriber(
                    ros.session, bridge.tf_static.key, lambda s: got.append(s.payload.to_bytes()),
                    history=zext.HistoryConfig(detect_late_publishers=True))
                try:
                    wait_for(lambda: got, 15, what="/tf_static through the ACL")
                finally:
                    sub.undeclare()
                tokens = [str(r.ok.key_expr) for r in ros.session.liveliness().get("@ros2_lv/0/**", timeout=3.0)
                          if r.ok is not None]
        finally:
            bridge.close()
    children = {t.child_frame_id for t in M.deserialize(got[0], M.TF_MESSAGE).transforms}
    assert children == {cfg.camera.id, "workspace"}
    assert bridge.node.token_key in tokens and bridge.tf_static.token_key in tokens


def test_the_ros2_identity_cannot_write_into_the_cell(cell_router, certs):
    d = certs["cell1"]
    inbox = Inbox()
    with client(cell_router, d, "robot") as robot, client(cell_router, d, "vision") as vision, \
            client(cell_router, d, "ros2") as ros2:
        h = robot.subscribe(keys.detections_key(CELL), DetectionFrame, inbox)
        n = iter(range(1_000_000))

        def anchor() -> bool:  # the allowed publisher's frames arrive: the route is up
            ros2.publish(keys.detections_key(CELL), frame(900_000 + next(n)), reliable=True)
            vision.publish(keys.detections_key(CELL), frame(next(n)), reliable=True)
            return len(inbox.items) >= 3

        wait_for(anchor, 15, interval_s=0.05, what="vision's frames at the robot")
        done = threading.Event()
        h2 = robot.subscribe(keys.detections_key(CELL), DetectionFrame, lambda m: m.seq == 424242 and done.set())
        ros2.publish(keys.detections_key(CELL), frame(900_000), reliable=True)
        vision.publish(keys.detections_key(CELL), frame(424242), reliable=True)
        wait_for(done.is_set, 10, what="the last anchor")
        h.undeclare()
        h2.undeclare()
    assert all(seq < 900_000 for seq in inbox.ids("seq")), inbox.ids("seq")


def test_the_record_identity_records_the_cell_and_its_tokens(cell_router, certs):
    from agent.record.recorder import Tap

    d = certs["cell1"]
    with client(cell_router, d, "record") as rec, client(cell_router, d, "vision") as vision:
        tap = Tap(rec, [f"pickcell/{CELL}/**"], 1 << 20)
        tap.start()
        token = vision.liveliness_token(keys.alive_key(CELL, "vision", "cam-1"))
        got: list = []

        def seen() -> bool:
            vision.publish(keys.detections_key(CELL), frame(len(got)), reliable=True)
            while not tap.queue.empty():
                got.append(tap.queue.get())
            return any(e.kind == "alive" for e in got) and any(e.key.endswith("/detections") for e in got)

        try:
            wait_for(seen, 15, interval_s=0.05, what="frames and the vision token at the recorder")
            last = [900_000 + i for i in range(10)]  # and every frame after the first, not only the first
            for seq in last:
                vision.publish(keys.detections_key(CELL), frame(seq), reliable=True)

            def all_seen() -> bool:
                while not tap.queue.empty():
                    got.append(tap.queue.get())
                seqs = {DetectionFrame.model_validate_json(e.data).seq for e in got if e.key.endswith("/detections")}
                return seqs.issuperset(last)

            wait_for(all_seen, 15, what="every later frame at the recorder")
        finally:
            token.undeclare()
            tap.close()


@pytest.mark.parametrize("reader", ["record", "monitor", "operator", "ros2"])
@pytest.mark.parametrize("first", ["reader", "publisher"])
def test_a_cell_wide_reader_gets_every_frame_no_one_else_reads(cell_router, certs, reader, first):
    """The readers of `pickcell/<cell>/**` alone on vision's frames (no robot agent): every frame
    reaches them, whichever of the two declared first. A declared publisher drops what no subscriber
    it has been told of would get, and the router tells it of a subscriber only where the ACL lets
    that subscriber's key expression through (agent.cell.router.tell_publishers)."""
    d = certs["cell1"]
    key = keys.detections_key(CELL)
    with client(cell_router, d, reader) as rd, client(cell_router, d, "vision") as vision:
        if first == "publisher":
            vision.publish(key, frame(0), reliable=True)  # declares vision's publisher before the reader
        seqs: set[int] = set()
        h = rd.subscribe_keyed(f"pickcell/{CELL}/**",
                               lambda k, b: k == key and seqs.add(DetectionFrame.model_validate_json(b).seq))
        n = iter(range(1, 1_000_000))
        wait_for(lambda: vision.publish(key, frame(next(n)), reliable=True) or seqs, 15, interval_s=0.05,
                 what=f"the first frame at {reader}")
        later = [900_000 + i for i in range(20)]
        for seq in later:
            vision.publish(key, frame(seq), reliable=True)
        try:
            wait_for(lambda: seqs.issuperset(later), 15, what=f"every later frame at {reader}")
        finally:
            h.undeclare()
