"""The ROS 2 bridge on a real router: a Zenoh subscriber that joins late (as a transient-local ROS
subscription does, by querying the publishers' history) decodes /tf_static back into the configured
T_base_camera within 1e-9; the node and publisher liveliness tokens are on the router in rmw_zenoh's
format; /tf, /joint_states and the detections carry the attachment of their publisher."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from agent.ros2 import messages as M
from agent.ros2 import rmw
from agent.ros2.bridge import Ros2Bridge, node_name
from schemas import frames, keys
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.config import load_config, parse_config
from schemas.robot import RobotState
from schemas.vision import Detection, DetectionFrame, PixelBox
from tests.conftest import EXAMPLE_CONFIG, wait_for

pytestmark = pytest.mark.integration

# A camera pose that is not the example's: a rotation about a tilted axis by 3.1 rad, an odd translation.
T_BASE_CAMERA = frames.make_T(frames.rotvec_to_R([0.31, -1.23, 2.87]), [0.351, -0.0123456789, 0.690123456789]).tolist()


@pytest.fixture
def cfg():
    base = load_config(EXAMPLE_CONFIG)
    return parse_config({**base.model_dump(mode="json", exclude_none=True),
                         "handeye": {**base.handeye.model_dump(mode="json", exclude_none=True),
                                     "T_base_camera": T_BASE_CAMERA}})


@pytest.fixture
def bridge(router_endpoint, cfg):
    bus = ZenohBus(zenoh_config_json(connect=[router_endpoint]))
    b = Ros2Bridge(cfg, bus, domain_id=0)
    b.start()
    yield b
    b.close()
    bus.close()


def test_tf_static_reaches_a_late_subscriber_and_decodes_to_T_base_camera(router_endpoint, cfg, bridge):
    import zenoh.ext as zext

    got: list = []
    cond = threading.Condition()
    with ZenohBus(zenoh_config_json(connect=[router_endpoint])) as late:
        key = f"0/tf_static/tf2_msgs::msg::dds_::TFMessage_/{M.type_hash(M.TF_MESSAGE)}"
        assert key == bridge.tf_static.key

        def on_sample(s):
            with cond:
                got.append((bytes(s.payload.to_bytes()), bytes(s.attachment.to_bytes()) if s.attachment else b""))
                cond.notify_all()

        sub = zext.declare_advanced_subscriber(late.session, key, on_sample,
                                               history=zext.HistoryConfig(detect_late_publishers=True))
        try:
            wait_for(lambda: got, 10, what="/tf_static from the publisher's cache")
        finally:
            sub.undeclare()
    cdr, att = got[0]
    msg = M.deserialize(cdr, M.TF_MESSAGE)
    by_child = {t.child_frame_id: t for t in msg.transforms}
    assert by_child[cfg.camera.id].header.frame_id == "base"
    err = np.abs(M.T_of_transform(by_child[cfg.camera.id]) - np.asarray(T_BASE_CAMERA)).max()
    assert err < 1e-9, err
    np.testing.assert_allclose(M.T_of_transform(by_child["workspace"]), np.asarray(cfg.handeye.T_base_workspace),
                               atol=1e-9)
    seq, _, gid = rmw.parse_attachment(att)
    assert seq == 1 and gid == bridge.tf_static.gid == rmw.gid(bridge.tf_static.token_key)


def test_liveliness_tokens_of_the_node_and_its_publishers(router_endpoint, bridge):
    with ZenohBus(zenoh_config_json(connect=[router_endpoint])) as other:
        def tokens():
            return sorted(str(r.ok.key_expr) for r in other.session.liveliness().get("@ros2_lv/0/**", timeout=2.0)
                          if r.ok is not None)

        found = wait_for(lambda: (t := tokens()) and len(t) >= 6 and t, 10, what="6 tokens")
    zid = bridge.node.zid
    name = node_name("cell-1")
    assert f"@ros2_lv/0/{zid}/0/0/NN/%/%/{name}" in found
    h = M.type_hash(M.TF_MESSAGE)
    assert f"@ros2_lv/0/{zid}/0/1/MP/%/%/{name}/%tf_static/tf2_msgs::msg::dds_::TFMessage_/{h}/:1:,1:,:,:,," in found
    assert f"@ros2_lv/0/{zid}/0/2/MP/%/%/{name}/%tf/tf2_msgs::msg::dds_::TFMessage_/{h}/::,100:,:,:,," in found
    assert any("/MP/%/%/" + name + "/%pickcell%cell_1%detections/geometry_msgs::msg::dds_::PoseArray_/" in t
               for t in found)


def test_detections_and_state_become_tf_joint_states_and_pose_array(router_endpoint, cfg, bridge):
    got: dict[str, list] = {"tf": [], "js": [], "pa": []}
    with ZenohBus(zenoh_config_json(connect=[router_endpoint])) as ros, \
            ZenohBus(zenoh_config_json(connect=[router_endpoint])) as cell:
        subs = [ros.session.declare_subscriber(
            p.key, lambda s, n=n: got[n].append((s.payload.to_bytes(), s.attachment.to_bytes())))
            for n, p in (("tf", bridge.tf), ("js", bridge.joints), ("pa", bridge.detections))]
        det = Detection(label="red-puck", position_m=(0.0, 0.0, 0.6), yaw_rad=0.0, confidence=0.9, settled=True,
                        pixel_box=PixelBox(u=1, v=1, w=1, h=1, angle_deg=0), track_id=3)
        q = (0.1, -1.5, 1.5, -1.5, -1.5, 0.2)

        def send() -> bool:
            cell.publish(keys.detections_key("cell-1"), DetectionFrame(
                cell_id="cell-1", stamp_ns=1_000_000_007, camera_id="cam-1", seq=1, frame_id="camera", source="t",
                detections=(det,)))
            cell.publish(keys.robot_state_key("cell-1"), RobotState(
                cell_id="cell-1", stamp_ns=2_000_000_000, connected=True, joints_rad=q,
                tcp_pose_rotvec=(0.4, 0.0, 0.3, 3.14159, 0.0, 0.0)))
            return all(got.values())

        wait_for(send, 10, interval_s=0.2, what="/tf, /joint_states and detections")
        for s in subs:
            s.undeclare()
    children = {t.child_frame_id: t for cdr, _ in got["tf"] for t in M.deserialize(cdr, M.TF_MESSAGE).transforms}
    assert {"red-puck_3", "tool0"} <= set(children)
    assert children["red-puck_3"].header.stamp.sec == 1 and children["red-puck_3"].header.stamp.nanosec == 7
    p = children["red-puck_3"].transform.translation
    expect = np.asarray(T_BASE_CAMERA) @ np.array([0.0, 0.0, 0.6, 1.0])
    np.testing.assert_allclose([p.x, p.y, p.z], expect[:3], atol=1e-12)
    js = M.deserialize(got["js"][0][0], M.JOINT_STATE)
    assert list(js.name) == list(M.UR_JOINTS) and tuple(js.position) == q
    seqs = [rmw.parse_attachment(a)[0] for _, a in got["js"]]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # one publisher: consecutive sequence numbers
    assert rmw.parse_attachment(got["pa"][0][1])[2] == bridge.detections.gid
