"""Golden strings and bytes of the rmw_zenoh format (agent.ros2.rmw), written out by hand from the
format of the public ros2/rmw_zenoh project (docs/design.md; liveliness_utils, attachment_helpers,
qos): the key layout `<domain>/<topic>/<dds type>/<hash>`, the token fields
admin space / domain / zid / node id / entity id / entity / enclave / namespace / node [/ topic /
type / hash / qos] with `/` -> `%`, the qos fields left empty at rmw_zenoh's defaults, the GID as
XXH3-128 of the token and the attachment as zenoh-ext serializes (int64, int64, bytes)."""

from __future__ import annotations

import pytest

from agent.ros2 import rmw

TF_HASH = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"  # rosbags' Jazzy store
ZID = "d2e628beb94e098dea64781f2cb1d36b"


def test_data_key_of_tf_static():
    assert rmw.data_key(0, "/tf_static", "tf2_msgs/msg/TFMessage", TF_HASH) == (
        "0/tf_static/tf2_msgs::msg::dds_::TFMessage_/"
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087")


def test_data_key_of_a_namespaced_topic_and_another_domain():
    key = rmw.data_key(42, "/pickcell/cell_1/detections", "geometry_msgs/msg/PoseArray", "RIHS01_ab")
    assert key == "42/pickcell/cell_1/detections/geometry_msgs::msg::dds_::PoseArray_/RIHS01_ab"


def test_the_type_hashes_come_from_the_jazzy_typestore():
    from agent.ros2.messages import type_hash

    assert type_hash("tf2_msgs/msg/TFMessage") == TF_HASH
    assert type_hash("sensor_msgs/msg/JointState").startswith("RIHS01_") and len(type_hash("sensor_msgs/msg/JointState")) == 71


def test_node_token():
    assert rmw.node_token(0, ZID, 0, "/", "pickcell_cell_1") == \
        "@ros2_lv/0/d2e628beb94e098dea64781f2cb1d36b/0/0/NN/%/%/pickcell_cell_1"


def test_publisher_token_of_tf_static_transient_local_depth_1():
    token = rmw.topic_token(rmw.PUBLISHER, 0, ZID, 0, 1, "/", "pickcell_cell_1", "/tf_static",
                            "tf2_msgs/msg/TFMessage", TF_HASH, rmw.TF_STATIC_QOS)
    assert token == ("@ros2_lv/0/d2e628beb94e098dea64781f2cb1d36b/0/1/MP/%/%/pickcell_cell_1/%tf_static/"
                     "tf2_msgs::msg::dds_::TFMessage_/"
                     "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087/:1:,1:,:,:,,")


def test_publisher_token_fields_parse_back_as_rmw_zenoh_reads_them():
    token = rmw.topic_token(rmw.PUBLISHER, 3, ZID, 7, 9, "/ns", "node", "/pickcell/cell_1/preview/compressed",
                            "sensor_msgs/msg/CompressedImage", "RIHS01_00", rmw.Qos(depth=10))
    parts = token.split("/")
    assert len(parts) == 13  # admin, domain, zid, nid, id, entity, enclave, ns, node, topic, type, hash, qos
    assert parts[:9] == ["@ros2_lv", "3", ZID, "7", "9", "MP", "%", "%ns", "node"]
    assert rmw.demangle(parts[9]) == "/pickcell/cell_1/preview/compressed"
    assert parts[10] == "sensor_msgs::msg::dds_::CompressedImage_" and parts[11] == "RIHS01_00"
    assert parts[12] == "::,10:,:,:,,"


@pytest.mark.parametrize(("qos", "text"), [
    (rmw.DEFAULT_QOS, "::,:,:,:,,"),
    (rmw.TF_QOS, "::,100:,:,:,,"),
    (rmw.Qos(reliability=rmw.BEST_EFFORT, depth=5), "2::,5:,:,:,,"),
    (rmw.Qos(history=rmw.KEEP_ALL), "::2,:,:,:,,"),
    (rmw.Qos(deadline=(1, 500)), "::,:1,500:,:,,"),
])
def test_qos_strings(qos, text):
    assert rmw.qos_string(qos) == text


def test_gid_is_xxh3_128_of_the_token_low_then_high_little_endian():
    # XXH3-128 of the empty input is 0x99aa06d3014798d8_6001c324468d497f (the xxHash reference vector).
    assert rmw.gid("").hex() == "7f498d4624c30160" + "d8984701d306aa99"
    assert len(rmw.gid("@ros2_lv/0/x/0/0/NN/%/%/n")) == 16 and rmw.gid("a") != rmw.gid("b")


def test_attachment_bytes():
    gid = bytes(range(16))
    att = rmw.attachment(1, 0x0102030405060708, gid)
    assert att.hex() == "0100000000000000" + "0807060504030201" + "10" + gid.hex()
    assert rmw.parse_attachment(att) == (1, 0x0102030405060708, gid)


def test_attachment_matches_zenoh_ext_serialization():
    import zenoh.ext as zext

    gid = rmw.gid("@ros2_lv/0/z/0/1/MP/%/%/n/%tf/t/h/::,:,:,:,,")
    ours = rmw.attachment(12345, 1_765_000_000_123_456_789, gid)
    theirs = zext.z_serialize((zext.Int64(12345), zext.Int64(1_765_000_000_123_456_789), gid)).to_bytes()
    assert ours == theirs
    seq, ts, g = zext.z_deserialize(tuple[zext.Int64, zext.Int64, bytes], zext.z_serialize(
        (zext.Int64(12345), zext.Int64(1_765_000_000_123_456_789), gid)))
    assert rmw.parse_attachment(ours) == (int(seq), int(ts), g)


def test_ros_names():
    assert rmw.ros_name_chunk("cell-1") == "cell_1" and rmw.ros_name_chunk("1st.cell") == "_1st_cell"
    with pytest.raises(ValueError, match="invalid ROS topic"):
        rmw.data_key(0, "/pickcell/cell-1/detections", "geometry_msgs/msg/PoseArray", "RIHS01_00")
