"""The failed-job snapshot ring buffer (pure bookkeeping; its file read back with the mcap reader)."""

from __future__ import annotations

from mcap.reader import make_reader

from agent.record.snapshot import Snapshotter, failed_job, snapshot_name
from schemas.cell import JobState
from tests.record.helpers import T0_NS, detection, frame, status

S = 1_000_000_000


def feed(snap: Snapshotter, seconds: float, start_s: float = 0.0, rate_hz: float = 10.0) -> None:
    n = int(seconds * rate_hz)
    for i in range(n):
        t = T0_NS + int((start_s + i / rate_hz) * S)
        snap.offer(frame("cell-1", i, t - 2_000_000, detection()))
        snap.tick(t)


def read(path):
    with open(path, "rb") as f:
        return [(c.topic, m.log_time) for _, c, m in make_reader(f).iter_messages()]


def test_failed_job_names():
    assert snapshot_name("job-cell-1-d1") == "job-cell-1-d1.mcap" and snapshot_name("x") == "job-x.mcap"
    assert failed_job(status("cell-1", "d1", T0_NS, JobState.FAILED)) == "job-d1"
    assert failed_job(status("cell-1", "d1", T0_NS, JobState.REJECTED)) == "job-d1"
    assert failed_job(status("cell-1", "d1", T0_NS, JobState.LOADED)) is None
    assert failed_job(frame("cell-1", 1, T0_NS)) is None


def test_a_failed_job_writes_the_window_before_and_after_once(tmp_path):
    snap = Snapshotter(tmp_path / "jobs", snapshot_s=5.0, after_s=2.0)
    feed(snap, 30.0)  # 30 s of frames: only the last 5 s before the failure are kept for it
    t_fail = T0_NS + 30 * S
    snap.offer(status("cell-1", "d1", t_fail, JobState.FAILED, "protective stop"))
    feed(snap, 1.5, start_s=30.0)
    assert snap.written == []  # not before after_s
    snap.offer(status("cell-1", "d1", t_fail + 1 * S, JobState.FAILED, "protective stop"))  # the ack, again
    feed(snap, 3.0, start_s=31.5)
    assert snap.written == [tmp_path / "jobs" / "job-d1.mcap"]
    msgs = read(snap.written[0])
    times = [t for topic, t in msgs if topic.endswith("detections")]
    assert min(times) >= t_fail - 5 * S and max(times) <= t_fail + 2 * S
    assert max(times) >= t_fail + 1.8 * S and min(times) <= t_fail - 4.8 * S  # the whole window is there
    assert sum(1 for topic, _ in msgs if "/jobs/" in topic) == 2
    assert not list((tmp_path / "jobs").glob("*.part"))


def test_loaded_jobs_write_nothing_and_the_buffer_is_bounded(tmp_path):
    snap = Snapshotter(tmp_path, snapshot_s=2.0, after_s=1.0)
    feed(snap, 20.0)
    snap.offer(status("cell-1", "d1", T0_NS + 20 * S, JobState.LOADED))
    feed(snap, 5.0, start_s=20.0)
    assert snap.written == [] and not list(tmp_path.iterdir())
    assert len(snap._buf) <= 2 + 32  # snapshot_s + after_s at 10 Hz, and the status


def test_an_existing_snapshot_is_kept_and_stop_writes_the_pending(tmp_path):
    (tmp_path / "job-d1.mcap").write_bytes(b"earlier")
    snap = Snapshotter(tmp_path, snapshot_s=2.0, after_s=10.0)
    feed(snap, 3.0)
    snap.offer(status("cell-1", "d1", T0_NS + 3 * S, JobState.REJECTED, "low confidence"))
    snap.offer(status("cell-1", "d2", T0_NS + 3 * S, JobState.FAILED, "x"))
    snap.flush()
    assert (tmp_path / "job-d1.mcap").read_bytes() == b"earlier"
    assert snap.written == [tmp_path / "job-d2.mcap"] and read(snap.written[0])
