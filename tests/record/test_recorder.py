"""`pickcell record` as a process on a real router: what was published is in the file (read back
with the mcap package's reader), SIGINT closes it with its summary, and a recorder killed with
SIGKILL leaves a file readable up to its last chunk."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time

import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader

from schemas import keys
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.procs import stop_process
from tests.conftest import FAST_CONFIG, REPO, pickcell_cmd, wait_for
from tests.record.helpers import JPEG, detection, frame, state

pytestmark = pytest.mark.integration
CELL = "cell-1"


def start_recorder(endpoint: str, out, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*pickcell_cmd(), "record", "--config", str(FAST_CONFIG), "--connect", endpoint,
                             "--out", str(out), *extra], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env={**os.environ})


def wait_recording(bus: ZenohBus, proc: subprocess.Popen) -> None:
    seen = threading.Event()
    h = bus.watch_liveliness(keys.alive_key(CELL, "record", "mcap"), lambda k, alive: alive and seen.set())
    try:
        wait_for(lambda: seen.is_set() or proc.poll() is not None, 30, what="the recorder's token")
        assert proc.poll() is None, proc.stderr.read().decode()
    finally:
        h.undeclare()


def written(path) -> dict[str, list]:
    """What a file being written holds so far (its closed chunks), read as a stream."""
    got: dict[str, list] = {"seq": [], "cam-9": []}
    with open(path, "rb") as f:
        try:
            for _, ch, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                d = json.loads(m.data)
                if ch.topic.endswith("/detections"):
                    got["seq"].append(d["seq"])
                elif ch.topic.endswith("/alive/**") and d["key"].endswith("cam-9"):
                    got["cam-9"].append(d["alive"])
        except EndOfFile:
            pass
    return got


def publish_cell(bus: ZenohBus, n_frames: int, rate_hz: float = 30.0) -> None:
    """Frames at rate_hz, a state every third frame, a preview every 15th (30/10/2 Hz)."""
    t0 = time.monotonic()
    for i in range(n_frames):
        e = frame(CELL, i, time.time_ns(), detection())
        bus.publish_bytes(e.key, e.data, encoding="application/json")
        if i % 3 == 0:
            s = state(CELL, time.time_ns())
            bus.publish_bytes(s.key, s.data, encoding="application/json")
        if i % 15 == 0:
            bus.publish_bytes(keys.preview_key(CELL), JPEG, encoding="image/jpeg")
        time.sleep(max(0.0, t0 + (i + 1) / rate_hz - time.monotonic()))  # the publishing rate itself


def test_recording_holds_what_was_published_and_closes_on_sigint(router_endpoint, tmp_path):
    out = tmp_path / "cell.mcap"
    with ZenohBus(zenoh_config_json(connect=[router_endpoint])) as bus:
        proc = start_recorder(router_endpoint, out)
        try:
            wait_recording(bus, proc)
            token = bus.liveliness_token(keys.alive_key(CELL, "vision", "cam-9"))
            publish_cell(bus, 60)
            token.undeclare()
            wait_for(lambda: (59 in (t := written(out))["seq"]) and False in t["cam-9"], 10, interval_s=0.1,
                     what="the last frame and the token's end in the file")  # its chunks are closed every second
            proc.send_signal(signal.SIGINT)
            assert proc.wait(30) == 0, proc.stderr.read().decode()
        finally:
            stop_process(proc)
    with open(out, "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        counts = {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}
        assert counts["pickcell/cell-1/vision/detections"] == 60
        assert counts["pickcell/cell-1/robot/state"] == 20
        assert counts["pickcell/cell-1/vision/preview"] == 4
        names = {s.channels[c].topic: s.schemas[s.channels[c].schema_id].name for c in s.channels}
        assert names["pickcell/cell-1/vision/preview"] == "foxglove.CompressedImage"
        alive = [json.loads(m.data) for _, _, m in r.iter_messages(topics=["pickcell/cell-1/alive/**"])]
        mine = [a["alive"] for a in alive if a["key"] == "pickcell/cell-1/alive/vision/cam-9"]
        assert mine == [True, False]
        frames = list(r.iter_messages(topics=["pickcell/cell-1/vision/detections"]))
        assert [json.loads(m.data)["seq"] for _, _, m in frames] == list(range(60))
        assert all(m.publish_time == json.loads(m.data)["stamp_ns"] <= m.log_time for _, _, m in frames)
        assert [a.name for a in r.iter_attachments()] == [FAST_CONFIG.name]


def test_a_sigkilled_recorder_leaves_a_file_readable_up_to_its_last_chunk(router_endpoint, tmp_path):
    out = tmp_path / "killed.mcap"
    with ZenohBus(zenoh_config_json(connect=[router_endpoint])) as bus:
        proc = start_recorder(router_endpoint, out)
        try:
            wait_recording(bus, proc)
            size0 = out.stat().st_size
            publish_cell(bus, 90)  # 3 s at 30 Hz: chunks are closed every second
            wait_for(lambda: out.stat().st_size > size0 + 10_000, 10, what="a chunk on disk")
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
        finally:
            stop_process(proc)
    with open(out, "rb") as f:
        seqs = []
        with pytest.raises(EndOfFile):  # no footer, no summary: the file was cut
            for _, ch, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                if ch.topic.endswith("/detections"):
                    seqs.append(json.loads(m.data)["seq"])
    assert len(seqs) >= 30 and seqs == list(range(len(seqs)))  # a clean prefix of what was published
    from agent.record.replay import open_recording

    assert sum(1 for m in open_recording(out).messages() if m.topic.endswith("/detections")) == len(seqs)


def test_cli_errors_are_one_line(tmp_path):
    r = subprocess.run([*pickcell_cmd(), "record", "--config", str(FAST_CONFIG)], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "nothing to record" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([*pickcell_cmd(), "record", "--config", str(FAST_CONFIG), "--out", str(tmp_path)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "is a directory" in r.stderr and "Traceback" not in r.stderr


def test_a_bad_key_expression_is_a_one_line_error(router_endpoint, tmp_path):
    r = subprocess.run([*pickcell_cmd(), "record", "--config", str(FAST_CONFIG), "--connect", router_endpoint,
                        "--out", str(tmp_path / "x.mcap"), "--key", "pickcell//x"], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "not a valid key expression" in r.stderr and "Traceback" not in r.stderr, r.stderr
