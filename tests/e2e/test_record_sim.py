"""Recording the simulated cell end to end (every part real: router, mock UR, agents, `pickcell record`):
a protective stop leaves a snapshot MCAP of the failed job; it replays into a fresh cell id with the
recorded count and spacing; `--explain` says what the agent decided on a rejected delivery, and why."""

from __future__ import annotations

import collections
import json
import socket
import statistics
import subprocess
import threading
import time

import pytest
from mcap.reader import make_reader

from agent.cell.sim import Simulation
from agent.record.explain import explain_recording
from agent.record.replay import Replayer, open_recording
from agent.record.snapshot import snapshot_name
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.cell import JobState
from tests.conftest import FAST_CONFIG, REPO, pickcell_cmd, wait_for
from tests.e2e.sim_faults_helpers import Delivery

pytestmark = pytest.mark.integration


@pytest.fixture
def rec_sim(tmp_path):
    sim = Simulation(FAST_CONFIG, deliveries=0, seed=11, cells=1, connect=[], workdir=tmp_path / "work",
                     base_host="127.0.0.121", progress=False, record_dir=tmp_path / "rec")
    try:
        sim.start()
        yield sim
    finally:
        sim.stop()


def summary_counts(path) -> dict[str, int]:
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
        return {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}


def unlock_protective_stop(host: str) -> None:
    with socket.create_connection((host, 29999), timeout=5) as s:
        f = s.makefile("rw")
        f.readline()
        f.write("unlock protective stop\n")
        f.flush()
        assert "releasing" in f.readline().lower()


def test_protective_stop_snapshot_replays_and_a_rejected_delivery_is_explained(rec_sim, tmp_path):
    sim, cell = rec_sim, rec_sim.cells[0]
    jobs_dir = cell.config_path.parent / "jobs"
    d1 = Delivery(sim, 0)
    d1.wait_state(JobState.PICKING)
    cell.mock.control.inject("pstop_next_move", fraction=0.4)
    r1 = d1.join()
    assert r1.status == "failed" and "protective stop" in (r1.reason or ""), r1
    snap1 = jobs_dir / snapshot_name(f"job-{d1.delivery_id}")
    wait_for(snap1.exists, 20, interval_s=0.1, what="the failed job's snapshot")
    counts = summary_counts(snap1)
    for suffix in ("/vision/detections", "/robot/state", "/amr/delivery", f"/jobs/job-{d1.delivery_id}",
                   "/vision/preview"):
        assert any(t.endswith(suffix) and n > 0 for t, n in counts.items()), (suffix, counts)
    rec1 = open_recording(snap1)
    msgs = list(rec1.messages())
    failed_at = min(m.log_ns for m in msgs if m.topic.endswith(f"/jobs/job-{d1.delivery_id}")
                    and json.loads(m.data)["state"] == "failed")
    assert max(m.log_ns for m in msgs) >= failed_at + 1.5e9  # the 2 s after the failure are in it
    out1 = explain_recording(rec1)
    assert f"delivery {d1.delivery_id}" in out1 and "recorded outcome: failed" in out1 and "protective stop" in out1
    assert "decision: PICK" in out1  # every check before motion passed: the stop came during the motion

    # Replay the snapshot into a fresh cell id; a subscriber counts what arrives.
    got: list[tuple[int, str]] = []
    lock = threading.Lock()
    with ZenohBus(zenoh_config_json(connect=sim.endpoints)) as sub, \
            ZenohBus(zenoh_config_json(connect=sim.endpoints)) as pub:
        def on(key: str, _data: bytes) -> None:
            with lock:
                got.append((time.time_ns(), key))

        h = sub.subscribe_keyed("pickcell/replayed-1/**", on)
        wait_for(lambda: (pub.publish_bytes("pickcell/replayed-1/sync", b"{}", encoding="application/json")
                          or any(k.endswith("/sync") for _, k in got)), 10, interval_s=0.05, what="route")
        Replayer(pub, rec1, cell_id="replayed-1").run()

        def arrived() -> collections.Counter[str]:
            with lock:
                return collections.Counter(k.replace("replayed-1", "cell-1") for _, k in got if not k.endswith("/sync"))

        wanted = {t: n for t, n in counts.items() if "/alive/" not in t}
        wait_for(lambda: all(arrived()[t] >= n for t, n in wanted.items()), 15, what="every replayed message")
        h.undeclare()
    arrived = arrived()
    for topic, n in counts.items():
        if "/alive/" not in topic:
            assert arrived[topic] == n, (topic, arrived[topic], n)
    rec_t = [m.log_ns / 1e9 for m in msgs if m.topic.endswith("/vision/detections")]
    got_t = [t / 1e9 for t, k in got if k.endswith("/vision/detections")]
    span_rec, span_got = rec_t[-1] - rec_t[0], got_t[-1] - got_t[0]
    assert abs(span_got - span_rec) <= 0.05 * span_rec, (span_got, span_rec)
    med_rec = statistics.median(b - a for a, b in zip(rec_t, rec_t[1:], strict=False))
    med_got = statistics.median(b - a for a, b in zip(got_t, got_t[1:], strict=False))
    assert abs(med_got - med_rec) <= 0.05 * med_rec, (med_got, med_rec)

    # A delivery with no part in the cell: rejected once detection_timeout_s is over; explained offline.
    unlock_protective_stop(cell.host)
    d2 = f"{cell.cell_id}-s{sim.seed}-empty"
    cell.tracker.deliver(d2, label=sim.label, timeout_s=30)
    st = cell.tracker.wait_terminal(d2, 60)
    assert st is not None and st.state == JobState.REJECTED, st
    snap2 = jobs_dir / snapshot_name(f"job-{d2}")
    wait_for(snap2.exists, 20, interval_s=0.1, what="the rejected job's snapshot")
    r = subprocess.run([*pickcell_cmd(), "replay", str(snap2), "--explain"], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    (tmp_path / "explain.txt").write_text(r.stdout)
    assert f"delivery {d2}" in r.stdout and "recorded outcome: rejected" in r.stdout
    assert "decision: REJECT: no detection of red-puck" in r.stdout, r.stdout
    assert "the same reason the agent gave" in r.stdout, r.stdout


def test_sim_record_flag_writes_one_file_per_cell(tmp_path):
    rec = tmp_path / "rec"
    r = subprocess.run([*pickcell_cmd(), "-q", "sim", "--config", str(FAST_CONFIG), "--deliveries", "1", "--json",
                        "--base-host", "127.0.0.122", "--workdir", str(tmp_path / "work"), "--record", str(rec)],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    counts = summary_counts(rec / "cell-1.mcap")  # closed cleanly: the summary is there
    assert counts["pickcell/cell-1/vision/detections"] > 10 and counts["pickcell/cell-1/robot/state"] > 10
    assert counts["pickcell/cell-1/amr/delivery"] >= 1 and counts["pickcell/cell-1/vision/preview"] >= 1
    assert any(t.startswith("pickcell/cell-1/jobs/") for t in counts) and "pickcell/cell-1/alive/**" in counts
    assert not list((tmp_path / "work" / "cell-1" / "jobs").glob("*.mcap"))  # loaded: no snapshot
