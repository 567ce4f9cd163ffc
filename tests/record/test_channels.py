"""The MCAP channels of the cell's traffic (pure), and the sink's file read back with the mcap reader."""

from __future__ import annotations

import base64
import json

from mcap.reader import make_reader

from agent.record import channels as C
from agent.record.channels import Entry
from schemas.cell import JobState
from schemas.export import json_schema
from schemas.vision import DetectionFrame
from tests.record.helpers import JPEG, T0_NS, delivery, detection, frame, state, status, write_mcap


def test_each_key_gets_its_model_schema_from_the_export_source():
    spec = C.spec_for(frame("cell-1", 1, T0_NS, detection()))
    assert (spec.topic, spec.schema_name, spec.kind) == ("pickcell/cell-1/vision/detections", "DetectionFrame", "json")
    assert json.loads(spec.schema_data) == json_schema(DetectionFrame)
    assert C.spec_for(status("c", "d1", T0_NS, JobState.QUEUED)).schema_name == "JobStatus"
    assert C.spec_for(state("c", T0_NS)).schema_name == "RobotState"
    assert C.spec_for(delivery("c", "d1", T0_NS)).schema_name == "DeliveryEvent"
    assert C.spec_for(Entry(0, "pickcell/c/other/x", b"{}")).schema_name == C.UNTYPED_SCHEMA
    assert C.spec_for(Entry(0, "pickcell/c/other/x", b"\x00\x01")).kind == "raw"


def test_preview_is_a_foxglove_compressed_image_and_decodes_back():
    e = Entry(T0_NS + 123, "pickcell/cell-1/vision/preview", JPEG)
    spec = C.spec_for(e)
    assert spec.schema_name == "foxglove.CompressedImage"
    publish_ns, data = C.encode(e, spec, "cam-1")
    d = json.loads(data)
    assert d["format"] == "jpeg" and d["frame_id"] == "cam-1" and publish_ns == e.log_ns
    assert d["timestamp"] == {"sec": T0_NS // 10**9, "nsec": 123} and base64.b64decode(d["data"]) == JPEG
    assert C.decode("image", spec.topic, data).data == JPEG


def test_publish_time_is_the_stamp_and_liveliness_has_its_channel():
    f = frame("cell-1", 1, T0_NS, detection())
    assert C.encode(f, C.spec_for(f), "cam-1") == (T0_NS, f.data)
    gone = Entry(T0_NS, "pickcell/cell-1/alive/robot/arm", b"", "gone")
    spec = C.spec_for(gone)
    assert spec.topic == "pickcell/cell-1/alive/**"
    assert json.loads(C.encode(gone, spec, "x")[1]) == {"key": "pickcell/cell-1/alive/robot/arm", "alive": False,
                                                         "stamp_ns": T0_NS}


def test_restamp_and_rewrite():
    f = frame("cell-1", 1, T0_NS, detection())
    out = json.loads(C.restamp(f.data, "cell-9", 42))
    assert out["cell_id"] == "cell-9" and out["stamp_ns"] == 42 and out["seq"] == 1
    assert C.rewrite_cell("pickcell/cell-1/jobs/job-x", "cell-9") == "pickcell/cell-9/jobs/job-x"
    assert C.restamp(b"\xff\xd8", "cell-9", 1) == b"\xff\xd8"


def test_sink_file_reads_back_with_summary_metadata_and_attachment(tmp_path):
    entries = [frame("cell-1", i, T0_NS + i * 33_000_000, detection()) for i in range(30)]
    entries += [Entry(T0_NS + 5, "pickcell/cell-1/vision/preview", JPEG),
                Entry(T0_NS + 6, "pickcell/cell-1/alive/vision/cam-1", b"", "alive")]
    path = write_mcap(tmp_path / "a.mcap", entries)
    with open(path, "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        counts = {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}
        assert counts == {"pickcell/cell-1/vision/detections": 30, "pickcell/cell-1/vision/preview": 1,
                          "pickcell/cell-1/alive/**": 1}
        assert {x.encoding for x in s.schemas.values()} == {"jsonschema"}
        assert {c.message_encoding for c in s.channels.values()} == {"json"}
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        assert meta["pickcell"]["cell_id"] == "cell-1" and json.loads(meta["pickcell"]["endpoints"])
        assert [a.name for a in r.iter_attachments()] == ["cell.fast.toml"]
        msgs = list(r.iter_messages(topics=["pickcell/cell-1/vision/detections"]))
        assert [m.publish_time for _, _, m in msgs] == [T0_NS + i * 33_000_000 for i in range(30)]
        assert all(m.log_time == m.publish_time + 2_000_000 for _, _, m in msgs)


def test_a_full_disk_is_a_clear_error():
    import os

    import pytest

    from agent.record.writer import McapSink
    from schemas.errors import PickcellError

    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    sink = McapSink("/dev/full")
    sink.write(frame("cell-1", 1, T0_NS, detection()))
    with pytest.raises(PickcellError, match="cannot write /dev/full"):
        sink.tick(now_s=1e12)
    sink.close()  # logs, does not raise
