"""Pure parts of the operator view: alarms, counters, the event fan-out; and the live streams
(server-sent events, MJPEG) through a real uvicorn server on loopback."""

from __future__ import annotations

import asyncio
import threading

import httpx
import pytest

from agent.operator.alarms import AlarmBook, robot_conditions
from agent.operator.hub import EventHub
from agent.operator.stats import job_stats
from schemas.bus import InMemoryBus
from schemas.config import load_config
from tests.conftest import EXAMPLE_CONFIG, free_port, wait_for

S = 1_000_000_000


def test_alarm_raised_cleared_acked_with_times():
    book = AlarmBook()
    a = book.set("protective-stop", True, 10 * S)
    assert a.alarm_id == "protective-stop-1" and a.raised_ns == 10 * S and a.active
    assert book.set("protective-stop", True, 11 * S) is None  # still the same alarm
    assert book.ack(a.alarm_id, "anna", 12 * S).acked_by == "anna"
    c = book.set("protective-stop", False, 13 * S)
    assert c is a and a.cleared_ns == 13 * S and not a.active
    b = book.set("protective-stop", True, 20 * S)
    assert b.alarm_id == "protective-stop-2" and b.acked_ns is None
    assert [x.alarm_id for x in book.all()] == ["protective-stop-2", "protective-stop-1"]
    with pytest.raises(KeyError):
        book.set("coffee-empty", True, 0)


def test_a_blink_is_not_an_alarm():
    book = AlarmBook()
    assert book.set("watchdog", True, 0) is None
    assert book.set("watchdog", False, S) is None  # gone within the debounce: never raised
    assert book.set("watchdog", True, 2 * S) is None
    assert book.set("watchdog", True, 3 * S + 600_000_000).kind == "watchdog"


def test_robot_conditions_from_a_robot_state():
    base = {"connected": True, "safety_mode": 1, "runtime_state": 2, "attention": None, "threads_down": []}
    assert not any(robot_conditions(base).values())
    assert robot_conditions({**base, "safety_mode": 3}) == {**robot_conditions(base), "protective-stop": True}
    estop = robot_conditions({**base, "safety_mode": 7, "runtime_state": 1})
    assert estop["emergency-stop"] and not estop["watchdog"] and not estop["protective-stop"]
    assert robot_conditions({**base, "runtime_state": 1})["watchdog"]
    assert robot_conditions({**base, "connected": False})["controller-unreachable"]
    assert robot_conditions({**base, "attention": "no safe retreat"})["attention"]


def test_job_stats():
    now = 10_000 * S
    rows = [{"state": "loaded", "stamp_ns": now - 600 * S, "cycle_s": 20.0},
            {"state": "loaded", "stamp_ns": now - 300 * S, "cycle_s": 30.0},
            {"state": "failed", "stamp_ns": now - 200 * S, "cycle_s": 5.0},
            {"state": "queued", "stamp_ns": now, "cycle_s": None},
            {"state": "loaded", "stamp_ns": now - 5 * 3600 * S, "cycle_s": 40.0}]  # beyond the hour and the plot
    s = job_stats(rows, now)
    assert s["loaded"] == 3 and s["terminal"] == 4 and s["success_rate"] == 0.75
    assert s["jobs_per_hour"] == pytest.approx(2 / 600 * 3600)
    assert s["mean_cycle_s"] == 30.0
    assert [p[1] for p in s["cycles"]] == [20.0, 30.0, 5.0] and s["cycles"][2][2] == "failed"
    assert job_stats([], now)["success_rate"] is None


def test_hub_coalesces_streams_and_keeps_every_event():
    async def main():
        hub = EventHub(flush_s=0.05)
        hub.bind(asyncio.get_running_loop())
        sub = hub.subscribe()
        for i in range(30):  # a 30 Hz stream between two flushes: only the newest goes out
            hub.publish("detections", {"seq": i})
        for i in range(5):
            hub.publish("job", {"n": i})
        got = []
        while len([k for k, _ in got if k == "job"]) < 5 or not any(k == "detections" for k, _ in got):
            got.append(await asyncio.wait_for(sub.queue.get(), 2))
        hub.close_all()
        return got

    got = asyncio.run(main())
    assert [t for k, t in got if k == "job"] == [f'{{"n":{i}}}' for i in range(5)]
    assert [t for k, t in got if k == "detections"] == ['{"seq":29}']


def test_a_page_that_stops_reading_is_let_go():
    async def main():
        hub = EventHub()
        hub.bind(asyncio.get_running_loop())
        slow = hub.subscribe()
        for i in range(2000):
            hub.publish("job", {"n": i})  # handed to the loop; sent once this task waits
        items = []
        async for item in slow.events():
            items.append(item)
        hub.close_all()
        return slow, items

    slow, items = asyncio.run(main())
    assert slow.closed and len(items) < 2000  # ended, not grown without bound


# ----------------------------------------------------------------------------- live streams, real server


@pytest.fixture
def live_view(tmp_path):
    import uvicorn

    from agent.operator.server import OperatorView

    cfg = load_config(EXAMPLE_CONFIG)
    bus = InMemoryBus()
    ov = OperatorView(cfg, bus, token="x" * 20, reads_need_token=False)
    ov.start()
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(ov.app, host="127.0.0.1", port=port, log_level="warning",
                                           timeout_graceful_shutdown=1))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    wait_for(lambda: server.started, 10, what="uvicorn started")
    try:
        yield ov, bus, f"http://127.0.0.1:{port}"
    finally:
        ov.hub.close_threadsafe()
        server.should_exit = True
        t.join(10)
        ov.stop()
        assert not t.is_alive()


def test_events_stream_snapshot_then_job(live_view):
    from schemas import keys
    from schemas.base import now_ns
    from schemas.cell import JobState, JobStatus

    ov, bus, url = live_view
    events = []
    with httpx.stream("GET", f"{url}/api/events", timeout=10) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        kind = None
        for line in r.iter_lines():
            if line.startswith("event: "):
                kind = line[7:]
            elif line.startswith("data: "):
                events.append(kind)
                if kind == "snapshot":
                    bus.publish(keys.job_key("cell-1", "job-a"), JobStatus(
                        cell_id="cell-1", stamp_ns=now_ns(), job_id="job-a", delivery_id="a", state=JobState.QUEUED))
                if kind == "job":
                    break
    assert events[0] == "snapshot" and "job" in events


def test_mjpeg_stream_sends_each_new_preview(live_view):
    from schemas import keys

    ov, bus, url = live_view
    jpegs = [b"\xff\xd8one\xff\xd9", b"\xff\xd8two\xff\xd9"]
    bus.publish_bytes(keys.preview_key("cell-1"), jpegs[0], encoding="image/jpeg")
    seen = b""
    with httpx.stream("GET", f"{url}/preview.mjpg", timeout=10) as r:
        assert r.headers["content-type"] == "multipart/x-mixed-replace; boundary=frame"
        for chunk in r.iter_bytes():
            seen += chunk
            if jpegs[0] in seen and jpegs[1] not in seen:
                bus.publish_bytes(keys.preview_key("cell-1"), jpegs[1], encoding="image/jpeg")
            if jpegs[1] in seen:
                break
    assert seen.count(b"--frame\r\nContent-Type: image/jpeg") == 2
