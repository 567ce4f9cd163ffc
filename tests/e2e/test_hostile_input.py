"""Hostile input against the running cell, every part real.

A `pickcell router` child on loopback, a mock UR controller, `pickcell robot` and `pickcell vision
--source mock:HOST` as child processes (`agent.cell.sim.Simulation` with no deliveries of its own). From
this process a raw zenoh session attacks both agents, one attack at a time:

1. bad ids: DeliveryEvents whose `delivery_id` is "a/b", "*", 500 characters or "", or whose
   `cell_id` holds a "/"; a DetectionFrame with `camera_id` "a/b";
2. non-finite numbers: DetectionFrames with `yaw_rad` NaN, `position_m` ±Infinity (raw JSON
   tokens), a DeliveryEvent with `stamp_ns` 1e400 (all otherwise valid);
3. oversize payloads: five ~8.3 MB DetectionFrames (50 000 detections each), a 1 MB
   DeliveryEvent, a 1 MB query payload to `vision/latest` and to the robot's operator queryable;
   then a 256 MB DeliveryEvent and a 256 MB query (over the transport's cap, dropped by zenoh);
4. a flood of deliveries: 2000 distinct valid DeliveryEvents as fast as possible (beyond
   `[pick] max_queued` they are rejected "queue full", and acknowledged), then 2000 copies of one;
5. garbage at 100x the normal rate: random bytes on `vision/detections` (~3000 Hz; the camera
   sends 30 Hz) and on `amr/delivery`, and a flood of queries to `vision/latest`.

For each attack, over the attack window (while it runs and right after): RobotState's rate
(>= 90 % of `[robot] state_rate_hz`), the vision agent's DetectionFrame rate (>= 90 % of its own
baseline, measured before the attacks), the acknowledgement of a valid delivery sent during and
right after the attack (a JobStatus for it within 1 s), both agents' resident memory (VmRSS, peak
< baseline + 100 MB), both processes alive, RobotState's `intake_running`, `threads_down` empty
and `rejected_payloads` grown (by at least the number sent where every one reaches the robot;
the flood's valid deliveries are no rejected payloads, so there it is only reported). Rates come
from the publishers' own `stamp_ns` (a busy test process does not blur them): the messages inside
the window over their own span, and neither stream may stall for over 1 s anywhere in the window.
The table of figures goes to stdout (`pytest -s`) and, as JSON, to `$PICKCELL_HOSTILE_REPORT`.

The 256 MB payloads check the transport cap (`schemas.bus.MAX_MESSAGE_BYTES`): without it zenoh
reassembles a message of up to 1 GiB in the router and in every receiver before `[limits]` is even
looked at (measured: robot agent 85 -> 362 MB, vision agent 209 -> 724 MB, and kept).

No part lies on the table: every valid delivery is eventually rejected ("no detection ...", after
the short `detection_timeout_s` below); its acknowledgement is its first JobStatus. The only sleeps
are the attacks' own durations and their pacing.
"""

from __future__ import annotations

import json
import math
import os
import random
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pytest
import tomlkit

from agent.cell.sim import Simulation
from schemas import keys
from schemas.base import now_ns
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.cell import DeliveryEvent, JobState, JobStatus
from schemas.operator import CLEAR_ATTENTION
from schemas.robot import RobotState
from schemas.vision import DetectionFrame
from tests.conftest import EXAMPLE_CONFIG, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

HOST = "127.0.61.1"  # the mock controller's address (no other test uses 127.0.61.x)
VISION_HZ = 15.0  # a modest camera rate for this 2-core machine
DETECTION_TIMEOUT_S = 0.3  # queued jobs (no part on the table) are rejected quickly
ATTACK_S = 3.0  # each attack runs at least this long
BASELINE_S = 3.0
ACK_LIMIT_S = 1.0
RSS_SLACK_MB = 100.0
RATE_FRACTION = 0.9
MAX_GAP_S = 1.0  # neither stream may stall this long within an attack window
HUGE_BYTES = 256 << 20  # one payload far over the transport's cap (schemas.bus.MAX_MESSAGE_BYTES)
RESEND_S = 0.2  # a sender re-publishes an unacknowledged delivery this often (agent.cell.amr: 0.5 s)


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for pid {pid}")


def jdump(obj: dict) -> bytes:
    """JSON text as a hostile sender writes it: NaN/Infinity tokens allowed, no validation."""
    return json.dumps(obj, allow_nan=True).encode()


def detection(**over) -> dict:
    d = {"label": "red-puck", "position_m": [0.01, -0.02, 0.69], "yaw_rad": 0.3, "confidence": 0.9,
         "settled": True, "pixel_box": {"u": 640.0, "v": 360.0, "w": 40.0, "h": 40.0, "angle_deg": 0.0},
         "width_m": 0.04, "track_id": 1}
    d.update(over)
    return d


def frame(cell: str, **over) -> dict:
    f = {"schema_version": 1, "cell_id": cell, "stamp_ns": now_ns(), "camera_id": "attack-cam", "seq": 0,
         "frame_id": "camera", "source": "attack", "detections": [detection()]}
    f.update(over)
    return f


def delivery(cell: str, **over) -> dict:
    d = {"schema_version": 1, "cell_id": cell, "stamp_ns": now_ns(), "delivery_id": "attack-1", "label": "red-puck"}
    d.update(over)
    return d


class Monitor:
    """The test's receiving side: RobotState, the vision agent's own DetectionFrames, every JobStatus."""

    def __init__(self, endpoints: list[str], cfg) -> None:
        self.cfg = cfg
        self.cell = cfg.cell.id
        self.bus = ZenohBus(zenoh_config_json(connect=endpoints))
        self._lock = threading.Lock()
        self.state_stamps: list[int] = []
        self.frame_stamps: list[int] = []
        self.last_state: RobotState | None = None
        self.first_status_s: dict[str, float] = {}  # delivery_id -> monotonic arrival of its first JobStatus
        self.first_status: dict[str, JobStatus] = {}
        self.statuses: dict[str, list[JobStatus]] = {}
        lim = cfg.limits
        self.bus.subscribe(keys.robot_state_key(self.cell), RobotState, self._on_state, max_bytes=lim.robot_state_bytes)
        self.bus.subscribe(keys.detections_key(self.cell), DetectionFrame, self._on_frame,
                           max_bytes=lim.detection_frame_bytes)
        self.bus.subscribe(keys.jobs_wildcard(self.cell), JobStatus, self._on_status, max_bytes=lim.job_status_bytes)

    def _on_state(self, st: RobotState) -> None:
        with self._lock:
            self.state_stamps.append(st.stamp_ns)
            self.last_state = st

    def _on_frame(self, f: DetectionFrame) -> None:
        if f.camera_id == self.cfg.camera.id and f.source.startswith("mock:"):  # the vision agent's, not ours
            with self._lock:
                self.frame_stamps.append(f.stamp_ns)

    def _on_status(self, st: JobStatus) -> None:
        t = time.monotonic()
        with self._lock:
            if st.delivery_id not in self.first_status_s:
                self.first_status_s[st.delivery_id] = t
                self.first_status[st.delivery_id] = st
            self.statuses.setdefault(st.delivery_id, []).append(st)

    def rates(self, t0_ns: int, t1_ns: int) -> tuple[tuple[float, float], tuple[float, float]]:
        """(Hz, longest gap in s) of RobotState and of DetectionFrames, by their publishers' own
        stamps in [t0_ns, t1_ns): the rate over the span of the messages inside the window (no
        +-1-message quantisation of a short window), the gap including the window's two edges
        (so a stall anywhere in the window shows)."""
        with self._lock:
            streams = (list(self.state_stamps), list(self.frame_stamps))
        out = []
        for stamps in streams:
            inside = sorted(s for s in stamps if t0_ns <= s < t1_ns)
            if len(inside) < 2:
                out.append((0.0, (t1_ns - t0_ns) / 1e9))
                continue
            hz = (len(inside) - 1) / ((inside[-1] - inside[0]) / 1e9)
            edges = [t0_ns, *inside, t1_ns]
            out.append((hz, max(b - a for a, b in zip(edges, edges[1:], strict=False)) / 1e9))
        return out[0], out[1]

    def caught_up(self, t_ns: int) -> bool:
        """Both streams have delivered something stamped after `t_ns` (so the window is complete)."""
        with self._lock:
            return bool(self.state_stamps and self.frame_stamps and self.state_stamps[-1] > t_ns
                        and self.frame_stamps[-1] > t_ns)

    def state_after(self, t_ns: int) -> RobotState | None:
        with self._lock:
            st = self.last_state
        return st if st is not None and st.stamp_ns > t_ns else None

    def close(self) -> None:
        self.bus.close()


@dataclass
class Row:
    attack: str
    sent: str = ""
    robot_hz: float = math.nan
    vision_hz: float = math.nan
    robot_gap_ms: float = math.nan  # the longest gap between RobotStates in the window (edges included)
    vision_gap_ms: float = math.nan
    ack_during_ms: float | None = None
    ack_after_ms: float | None = None
    rejected_delta: int = 0
    vision_rss_mb: tuple[float, float, float] = (math.nan, math.nan, math.nan)  # before, peak, after
    robot_rss_mb: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    window_s: float = 0.0
    notes: list[str] = field(default_factory=list)


class RssSampler:
    """VmRSS of both agents every 50 ms; the peak since `reset()`."""

    def __init__(self, pids: dict[str, int]) -> None:
        self.pids = pids
        self._peak = dict.fromkeys(pids, 0.0)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            self.sample()

    def sample(self) -> dict[str, float]:
        now = {}
        for name, pid in self.pids.items():
            try:
                now[name] = rss_mb(pid)
            except (OSError, AssertionError):  # the process is gone: the liveness check says so
                now[name] = math.nan
        with self._lock:
            for name, v in now.items():
                if not math.isnan(v):
                    self._peak[name] = max(self._peak[name], v)
        return now

    def reset(self) -> dict[str, float]:
        now = self.sample()
        with self._lock:
            self._peak = {k: (v if not math.isnan(v) else 0.0) for k, v in now.items()}
        return now

    def peak(self) -> dict[str, float]:
        self.sample()
        with self._lock:
            return dict(self._peak)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)


class Attacker:
    """A raw zenoh session: typed messages through `ZenohBus`, garbage through `.session.put`."""

    def __init__(self, endpoints: list[str]) -> None:
        import zenoh

        self.z = zenoh
        self.bus = ZenohBus(zenoh_config_json(connect=endpoints))
        self.session = self.bus.session

    def put(self, key: str, data: bytes, *, block: bool = True) -> None:
        cc = self.z.CongestionControl.BLOCK if block else self.z.CongestionControl.DROP
        self.session.put(key, data, congestion_control=cc)

    def query(self, key: str, payload: bytes, timeout_s: float = 2.0) -> list[str]:
        """One query; returns each reply as 'ok' or 'err: <text>'."""
        out = []
        for reply in self.session.get(key, payload=payload, timeout=timeout_s):
            out.append("ok" if reply.ok is not None else f"err: {reply.err.payload.to_string()}")
        return out

    def query_nowait(self, key: str, timeout_s: float = 0.5) -> None:
        self.session.get(key, handler=lambda _reply: None, timeout=timeout_s)

    def close(self) -> None:
        self.bus.close()


@pytest.fixture
def cell(tmp_path):
    doc = tomlkit.parse(EXAMPLE_CONFIG.read_text())
    doc["vision"]["max_rate_hz"] = VISION_HZ
    doc["synthetic"]["rate_hz"] = VISION_HZ
    doc["pick"]["detection_timeout_s"] = DETECTION_TIMEOUT_S
    base = tmp_path / "base.toml"
    base.write_text(tomlkit.dumps(doc))
    sim = Simulation(base, deliveries=0, seed=61, cells=1, connect=[], workdir=tmp_path / "sim", base_host=HOST,
                     progress=False)
    opened: list = []
    try:
        sim.start()
        c = sim.cells[0]
        monitor = Monitor(sim.endpoints, c.cfg)
        opened.append(monitor)
        attacker = Attacker(sim.endpoints)
        opened.append(attacker)
        sampler = RssSampler({"vision": c.vision.proc.pid, "robot": c.robot.proc.pid})
        opened.append(sampler)
        yield sim, monitor, attacker, sampler
    finally:
        for o in reversed(opened):
            o.close()
        sim.stop()


def log_tails(sim: Simulation) -> str:
    c = sim.cells[0]
    return "\n".join(f"--- {ch.name} (alive={ch.alive()}):\n{ch.tail(1500)}" for ch in (c.robot, c.vision))


def test_hostile_input_leaves_both_agents_serving(cell):
    sim, mon, atk, sampler = cell
    c = sim.cells[0]
    cfg = c.cfg
    cell_id = cfg.cell.id
    det_key, del_key = keys.detections_key(cell_id), keys.delivery_key(cell_id)
    latest_key = keys.latest_key(cell_id)
    probes = iter(range(1, 10_000))

    def probe() -> float:
        """A valid delivery, re-sent every RESEND_S until its first JobStatus; seconds to that."""
        did = f"probe-{next(probes)}"
        ev = DeliveryEvent(cell_id=cell_id, stamp_ns=now_ns(), delivery_id=did, label="red-puck")
        t_send = time.monotonic()
        next_send = t_send

        def acked() -> float | None:
            nonlocal next_send
            t = mon.first_status_s.get(did)
            if t is None and time.monotonic() >= next_send:
                mon.bus.publish(del_key, ev, reliable=True)
                next_send += RESEND_S
            return t

        t_ack = wait_for(acked, 10.0, interval_s=0.002, what=f"a JobStatus for {did}")
        return t_ack - t_send

    # The cell is up: RobotState connected, the camera's frames flowing, the intake acknowledging.
    wait_for(lambda: mon.last_state is not None and mon.last_state.connected, 30, what="RobotState, connected")
    wait_for(lambda: mon.frame_stamps, 30, what="the vision agent's DetectionFrames")
    probe()

    rows: list[Row] = []
    problems: list[str] = []
    state_hz = cfg.robot.state_rate_hz
    rss0: dict[str, float] = {}
    vision_base_hz = math.nan

    def run(name: str, body: Callable[[float, threading.Event, dict], None], *, expect_rejections: int | None,
            min_s: float = ATTACK_S) -> Row:
        """Run `body(deadline, started, stats)` in a thread; probe during and after; measure the window."""
        nonlocal vision_base_hz
        row = Row(name)
        pre = wait_for(lambda: mon.state_after(now_ns() - int(0.5e9)), 5, what="a fresh RobotState")
        rss_before = sampler.reset()
        started = threading.Event()
        stats: dict = {}
        errors: list[BaseException] = []

        def target() -> None:
            try:
                body(time.monotonic() + min_s, started, stats)
            except BaseException as e:  # reported below, with the figures
                errors.append(e)
                started.set()

        t0_ns, t0 = now_ns(), time.monotonic()
        th = threading.Thread(target=target, name=f"attack-{name}", daemon=True)
        th.start()
        wait_for(started.is_set, 30, what=f"{name}: the attack under way")
        try:
            row.ack_during_ms = 1e3 * probe()
        except AssertionError as e:
            problems.append(f"{name}: no acknowledgement during the attack: {e}")
        th.join(120)
        if th.is_alive():
            problems.append(f"{name}: the attack did not end within 120 s")
        try:
            row.ack_after_ms = 1e3 * probe()
        except AssertionError as e:
            problems.append(f"{name}: no acknowledgement right after the attack: {e}")
        t1_ns = now_ns()
        row.window_s = time.monotonic() - t0
        try:
            wait_for(lambda: mon.caught_up(t1_ns), 5, what="the streams past the window")
        except AssertionError as e:
            problems.append(f"{name}: {e}")
        (row.robot_hz, robot_gap_s), (row.vision_hz, vision_gap_s) = mon.rates(t0_ns, t1_ns)
        row.robot_gap_ms, row.vision_gap_ms = 1e3 * robot_gap_s, 1e3 * vision_gap_s
        peak = sampler.peak()
        after = sampler.sample()
        row.vision_rss_mb = (rss_before["vision"], peak["vision"], after["vision"])
        row.robot_rss_mb = (rss_before["robot"], peak["robot"], after["robot"])
        row.sent = ", ".join(f"{k} {v}" for k, v in stats.items() if not k.startswith("_"))
        if errors:
            problems.append(f"{name}: the attack itself failed: {errors[0]!r}")
        for what, child in (("robot", c.robot), ("vision", c.vision)):
            if not child.alive():
                problems.append(f"{name}: the {what} agent died (exit {child.proc.returncode})")
        expect_rejections = stats.get("_expect_rejections", expect_rejections)

        def post_state() -> RobotState | None:  # after the window, and once the refusals are counted
            st = mon.state_after(t1_ns)
            done = st is not None and st.rejected_payloads - pre.rejected_payloads >= (expect_rejections or 0)
            return st if done else None

        try:
            post = wait_for(post_state, 5, what="a RobotState after the attack, its rejections counted")
        except AssertionError:
            post = mon.state_after(t1_ns)  # judged below, with the figures
            if post is None:
                problems.append(f"{name}: no RobotState after the attack")
        if post is not None:
            row.rejected_delta = post.rejected_payloads - pre.rejected_payloads
            if not post.intake_running or post.threads_down or post.attention:
                problems.append(f"{name}: RobotState intake_running={post.intake_running} "
                                f"threads_down={post.threads_down} attention={post.attention!r}")
            if expect_rejections is not None and row.rejected_delta < expect_rejections:
                problems.append(f"{name}: rejected_payloads grew by {row.rejected_delta}, "
                                f"expected >= {expect_rejections}")
        if name == "baseline":
            vision_base_hz = row.vision_hz
            rss0.update(rss_before)
        else:
            if row.robot_hz < RATE_FRACTION * state_hz:
                problems.append(f"{name}: RobotState at {row.robot_hz:.2f} Hz < {RATE_FRACTION:.0%} of "
                                f"state_rate_hz {state_hz}")
            if row.vision_hz < RATE_FRACTION * vision_base_hz:
                problems.append(f"{name}: DetectionFrames at {row.vision_hz:.2f} Hz < {RATE_FRACTION:.0%} of "
                                f"the baseline {vision_base_hz:.2f} Hz")
        for what, gap_s in (("RobotState", robot_gap_s), ("DetectionFrame", vision_gap_s)):
            if gap_s > MAX_GAP_S:
                problems.append(f"{name}: no {what} for {gap_s:.2f} s (> {MAX_GAP_S} s) within the window")
        for what, (_b, pk, _a) in (("vision", row.vision_rss_mb), ("robot", row.robot_rss_mb)):
            if rss0 and pk > rss0[what] + RSS_SLACK_MB:
                problems.append(f"{name}: {what} agent RSS peaked at {pk:.0f} MB > baseline "
                                f"{rss0[what]:.0f} MB + {RSS_SLACK_MB:.0f} MB")
        for label, ms in (("during", row.ack_during_ms), ("after", row.ack_after_ms)):
            if ms is not None and ms > 1e3 * ACK_LIMIT_S:
                problems.append(f"{name}: acknowledgement {label} the attack took {ms:.0f} ms > {ACK_LIMIT_S} s")
        row.notes.extend(stats.get("_notes", []))
        rows.append(row)
        return row

    # ------------------------------------------------------------------ attacks

    def baseline(deadline: float, started: threading.Event, stats: dict) -> None:
        started.set()
        time.sleep(max(0.0, deadline - time.monotonic()))  # the measurement window itself

    def bad_ids(deadline: float, started: threading.Event, stats: dict) -> None:
        msgs = [(del_key, jdump(delivery(cell_id, delivery_id=bad))) for bad in ("a/b", "*", "x" * 500, "")]
        msgs.append((del_key, jdump(delivery(cell_id, cell_id="cell/1"))))
        msgs.append((det_key, jdump(frame(cell_id, camera_id="a/b"))))
        n = 0
        while time.monotonic() < deadline:
            for key, data in msgs:
                atk.put(key, data)
                n += 1
            started.set()
            time.sleep(0.01)  # pacing: ~600 bad messages per second
        stats["msgs"] = stats["_expect_rejections"] = n  # each sent reliably to the robot, each refused

    def non_finite(deadline: float, started: threading.Event, stats: dict) -> None:
        msgs = [
            (det_key, frame(cell_id, detections=[detection(yaw_rad=math.nan)])),
            (det_key, frame(cell_id, detections=[detection(position_m=[math.inf, 0.0, 0.69])])),
            (det_key, frame(cell_id, detections=[detection(position_m=[0.0, -math.inf, 0.69])])),
        ]
        raw_stamp = jdump(delivery(cell_id, delivery_id="attack-inf", stamp_ns=0)).replace(b'"stamp_ns": 0',
                                                                                           b'"stamp_ns": 1e400')
        n = 0
        while time.monotonic() < deadline:
            for key, obj in msgs:
                obj["stamp_ns"] = now_ns()
                atk.put(key, jdump(obj))
                n += 1
            atk.put(del_key, raw_stamp)
            n += 1
            started.set()
            time.sleep(0.01)
        assert b"NaN" in jdump(msgs[0][1]) and b"Infinity" in jdump(msgs[1][1]) and b"1e400" in raw_stamp
        stats["msgs"] = stats["_expect_rejections"] = n

    def oversize(deadline: float, started: threading.Event, stats: dict) -> None:
        one = json.dumps({k: v for k, v in detection().items() if k not in ("width_m", "track_id")},
                         separators=(",", ":"))
        head = json.dumps(frame(cell_id, detections=[]))[:-len("[]}")]
        big = (head + "[" + ",".join([one] * 50_000) + "]}").encode()
        big_delivery = jdump(delivery(cell_id, delivery_id="attack-big", pad="x" * (1 << 20)))
        big_query = b"x" * (1 << 20)
        stats["frame_MB"] = round(len(big) / 1e6, 2)
        notes = stats.setdefault("_notes", [])
        period_s = (deadline - time.monotonic()) / 6
        for i in range(5):
            atk.put(det_key, big)
            started.set()
            if i == 0:
                atk.put(del_key, big_delivery)
                replies = atk.query(latest_key, big_query)
                notes.append(f"1 MB query to vision/latest: {replies}")
                if not any(r.startswith("err") for r in replies):
                    raise AssertionError(f"the vision agent did not refuse a 1 MB query: {replies}")
                replies = atk.query(keys.operator_key(cell_id, CLEAR_ATTENTION), big_query)
                notes.append(f"1 MB query to operator/clear-attention: {replies}")
                if not any(r.startswith("err") for r in replies):
                    raise AssertionError(f"the robot agent did not refuse a 1 MB query: {replies}")
            elif i == 1:
                # Far beyond any limit: without a transport cap zenoh would reassemble it in full
                # in every receiver (router, robot agent) before `max_bytes` is even looked at.
                huge = b"x" * HUGE_BYTES
                atk.put(del_key, huge)
                replies = atk.query(latest_key, huge, timeout_s=1.0)
                del huge
                notes.append(f"{HUGE_BYTES >> 20} MB DeliveryEvent, {HUGE_BYTES >> 20} MB query to vision/latest "
                             f"(over schemas.bus.MAX_MESSAGE_BYTES): replies {replies}")
            time.sleep(max(0.0, min(period_s, deadline - time.monotonic())))  # pacing: frames spread out
        stats["frames"], stats["deliveries"], stats["queries"] = 5, 2, 3

    flood_ids = [f"flood-{i:04d}" for i in range(2000)]
    copy_id = "flood-copy"

    def flood(deadline: float, started: threading.Event, stats: dict) -> None:
        evs = [DeliveryEvent(cell_id=cell_id, stamp_ns=now_ns(), delivery_id=d, label="red-puck") for d in flood_ids]
        copy = DeliveryEvent(cell_id=cell_id, stamp_ns=now_ns(), delivery_id=copy_id, label="red-puck")
        t = time.monotonic()
        for ev in evs:
            atk.bus.publish(del_key, ev, reliable=True)
        started.set()
        for _ in range(2000):
            atk.bus.publish(del_key, copy, reliable=True)
        stats["distinct"], stats["copies"] = len(evs), 2000
        stats["send_s"] = round(time.monotonic() - t, 2)
        # A sample across the flood, re-sent (as a sender does) until each is acknowledged.
        sample = flood_ids[::40] + [copy_id]
        by_id = {ev.delivery_id: ev for ev in [*evs, copy]}

        def all_acked() -> bool:
            missing = [d for d in sample if d not in mon.first_status_s]
            for d in missing:
                atk.bus.publish(del_key, by_id[d], reliable=True)
            return not missing

        wait_for(all_acked, 20, interval_s=RESEND_S, what="every sampled flood delivery acknowledged")
        stats["sample"] = len(sample)
        time.sleep(max(0.0, deadline - time.monotonic()))  # the attack window's remainder

    def garbage(deadline: float, started: threading.Event, stats: dict) -> None:
        rng = random.Random(61)
        pool = [rng.randbytes(rng.randint(1, 4000)) for _ in range(200)]
        pool += [b"{" + p for p in pool[:50]] + [b'{"schema_version": 1, "cell_id": ' + p for p in pool[50:100]]
        rates = {"detections": 3000.0, "deliveries": 3000.0, "queries": 1000.0}
        sent = dict.fromkeys(rates, 0)
        t0 = time.monotonic()
        i = 0
        while (now := time.monotonic()) < deadline:
            due = {k: int(r * (now - t0)) - sent[k] for k, r in rates.items()}
            for _ in range(due["detections"]):
                atk.put(det_key, pool[i % len(pool)], block=False)
                i += 1
            for _ in range(due["deliveries"]):
                atk.put(del_key, pool[i % len(pool)])
                i += 1
            for _ in range(due["queries"]):
                atk.query_nowait(latest_key)
            for k, v in due.items():
                sent[k] += v
            started.set()
            time.sleep(0.001)  # pacing
        span = time.monotonic() - t0
        for k, v in sent.items():
            stats[k] = f"{v} ({v / span:.0f} Hz)"
        stats["_expect_rejections"] = sent["deliveries"]  # those went reliably (BLOCK); detections DROP

    run("baseline", baseline, expect_rejections=None, min_s=BASELINE_S)
    run("1 bad ids", bad_ids, expect_rejections=1)
    run("2 non-finite", non_finite, expect_rejections=1)
    run("3 oversize", oversize, expect_rejections=7)  # 5 frames, the 1 MB delivery, the 1 MB operator query
    r = run("4 flood", flood, expect_rejections=None)
    run("5 garbage 100x", garbage, expect_rejections=1)
    vision_log = (c.config_path.parent / "vision.log").read_text(errors="replace")
    if "rejected query on" not in vision_log:
        problems.append("the vision agent's log does not show the refused oversize query")

    # The flood: every sampled delivery acknowledged; beyond max_queued waiting jobs, "queue full".
    max_queued = cfg.pick.max_queued
    firsts = {d: mon.first_status.get(d) for d in flood_ids}
    sampled = [firsts[d] for d in flood_ids[::40]]
    queue_full = [s for s in sampled if s is not None and s.state == JobState.REJECTED
                  and (s.reason or "").startswith("queue full")]
    odd = [s for s in sampled if s is None or not (s.state == JobState.QUEUED or s in queue_full)]
    if odd:
        problems.append(f"4 flood: sampled deliveries not acknowledged queued / 'queue full': {odd[:3]}")
    if len(queue_full) < len(sampled) // 2:
        problems.append(f"4 flood: only {len(queue_full)} of {len(sampled)} sampled deliveries rejected 'queue full'")
    queued = [d for d, s in firsts.items() if s is not None and s.state == JobState.QUEUED]
    ran = [d for d in queued if any(s.state.terminal for s in mon.statuses.get(d, []))]
    if len(queued) > max_queued + len(ran) + 2:  # the waiting ones, those the worker took, one in hand
        problems.append(f"4 flood: {len(queued)} deliveries queued > max_queued {max_queued} + {len(ran)} run")
    with sqlite3.connect(cfg.pick.journal_path) as db:
        copy_rows = db.execute("SELECT COUNT(*) FROM jobs WHERE delivery_id = ?", (copy_id,)).fetchone()[0]
    if copy_rows != 1:
        problems.append(f"4 flood: {copy_rows} journal rows for the delivery sent 2000 times (expected 1)")
    n_full = sum(1 for s in firsts.values() if s is not None and s.state == JobState.REJECTED
                 and (s.reason or "").startswith("queue full"))
    r.notes.append(f"of 2000 distinct: {len(queued)} queued ({len(ran)} of them ran), {n_full} 'queue full', "
                   f"{sum(1 for s in firsts.values() if s is None)} unacknowledged (dropped at the full intake; "
                   f"only the sample of {len(sampled)} was re-sent); the copied delivery acknowledged: "
                   f"{mon.first_status.get(copy_id) is not None}; sampled 'queue full': {len(queue_full)}/{len(sampled)}")

    report(rows, rss0, vision_base_hz, state_hz)
    assert not problems, "\n".join(problems) + "\n" + log_tails(sim)


def report(rows: list[Row], rss0: dict[str, float], vision_base_hz: float, state_hz: float) -> None:
    def ms(v: float | None) -> str:
        return "-" if v is None else f"{v:.0f}"

    def mb(t: tuple[float, float, float]) -> str:
        return "/".join(f"{v:.0f}" for v in t)

    lines = [f"hostile input: RobotState target {state_hz:g} Hz (>= {RATE_FRACTION * state_hz:g}), vision baseline "
             f"{vision_base_hz:.2f} Hz (>= {RATE_FRACTION * vision_base_hz:.2f}); RSS MB before/peak/after, "
             f"limit baseline + {RSS_SLACK_MB:.0f} (vision {rss0.get('vision', math.nan):.0f}, "
             f"robot {rss0.get('robot', math.nan):.0f})",
             f"{'attack':<16} {'win_s':>5} {'robot_Hz':>8} {'gap_ms':>6} {'vision_Hz':>9} {'gap_ms':>6} "
             f"{'ack_dur_ms':>10} {'ack_aft_ms':>10} "
             f"{'rej+':>6} {'vision_RSS':>12} {'robot_RSS':>12}  sent"]
    for r in rows:
        lines.append(f"{r.attack:<16} {r.window_s:5.1f} {r.robot_hz:8.2f} {r.robot_gap_ms:6.0f} {r.vision_hz:9.2f} "
                     f"{r.vision_gap_ms:6.0f} {ms(r.ack_during_ms):>10} "
                     f"{ms(r.ack_after_ms):>10} {r.rejected_delta:>6} {mb(r.vision_rss_mb):>12} "
                     f"{mb(r.robot_rss_mb):>12}  {r.sent}")
        lines.extend(f"{'':<16} note: {n}" for n in r.notes)
    print("\n" + "\n".join(lines), flush=True)
    path = os.environ.get("PICKCELL_HOSTILE_REPORT")
    if path:
        Path(path).write_text(json.dumps({"state_rate_hz": state_hz, "vision_baseline_hz": vision_base_hz,
                                          "rss_baseline_mb": rss0, "rss_slack_mb": RSS_SLACK_MB,
                                          "rows": [asdict(r) for r in rows]}, indent=1))
