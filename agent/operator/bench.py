"""`pickcell bench operator`: what the operator view costs, and how fast a job change reaches a page.

A real `pickcell router` and a real `pickcell operator` child process; this process plays the
cell: DetectionFrames at 30 Hz (two detections), JPEG previews of 1280x720 at 2 Hz, RobotState at
10 Hz, and a JobStatus at 10 Hz. Per round, three phases of `--duration-s` each:

- `idle`: no traffic (the baseline: the view's own ticking);
- `traffic`: the cell's traffic, no page open;
- `page`: the traffic with one page's streams open (an SSE and an MJPEG reader in this process).

CPU: the view process's utime+stime (/proc/<pid>/stat) over each phase, in % of one core.
Latency (page phase): JobStatus publish -> its `job` event read from the SSE stream, against the
bare Zenoh path in the same run (publish -> a subscriber in this process, through the router).
With `--browser` (Playwright and Debian's chromium installed: the dev extra), a last phase opens
the page in headless Chromium with the traffic running, publishes 100 JobStatus at 10 Hz and notes
when each row appears in the page's DOM (a MutationObserver; both clocks are this machine's).
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from schemas import keys
from schemas.base import now_ns
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.cell import JobState, JobStatus
from schemas.config import load_config
from schemas.errors import PickcellError
from schemas.procs import cli_command, free_port, port_open, stop_process
from schemas.resources import example_config
from schemas.robot import RobotState
from schemas.stats import percentile
from schemas.vision import Detection, DetectionFrame, PixelBox


def _cpu_s(pid: int) -> float:
    """utime + stime of a process, in seconds (/proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait_port(port: int, proc: subprocess.Popen, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not port_open("127.0.0.1", port):
        if proc.poll() is not None:
            raise PickcellError(f"{' '.join(map(str, proc.args[-6:]))}: exited early with code {proc.returncode}")
        if time.monotonic() > deadline:
            raise PickcellError(f"port {port} did not open within {timeout_s} s")
        time.sleep(0.05)


def _preview_jpeg(width: int, height: int) -> bytes:
    import cv2
    import numpy as np

    rng = np.random.default_rng(0)
    img = np.full((height, width, 3), 170, np.uint8) + rng.integers(0, 12, (height, width, 3), dtype=np.uint8)
    cv2.circle(img, (width // 2, height // 2), 40, (0, 0, 200), -1)
    cv2.putText(img, "red-puck 0.97", (width // 2 + 50, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 255, 0), 2)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    if not ok:
        raise PickcellError("cannot encode the benchmark's preview")
    return buf.tobytes()


class Traffic:
    """The cell's streams, each on its own schedule, while `running` is set."""

    def __init__(self, bus: ZenohBus, cell_id: str, jpeg: bytes) -> None:
        self.bus, self.cell_id, self.jpeg = bus, cell_id, jpeg
        self.running = threading.Event()
        self.stop = threading.Event()
        self.sent_jobs: dict[str, int] = {}  # job_id/state -> publish time (ns)
        self._threads = [threading.Thread(target=self._loop, args=(hz, fn), daemon=True)
                         for hz, fn in ((30.0, self._frame), (2.0, self._preview), (10.0, self._state))]
        self.jobs_on = threading.Event()
        self._threads.append(threading.Thread(target=self._loop, args=(10.0, self._job), daemon=True))
        self._seq = 0
        self._jobs = 0

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def close(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(2.0)

    def _loop(self, hz: float, fn: Any) -> None:
        period = 1.0 / hz
        due = time.monotonic()
        while not self.stop.is_set():
            due += period
            if self.running.is_set():
                fn()
            self.stop.wait(max(0.0, due - time.monotonic()))

    def _frame(self) -> None:
        self._seq += 1
        dets = tuple(Detection(label="red-puck", position_m=(0.01 * i, 0.02, 0.69), yaw_rad=0.3, confidence=0.97,
                               settled=True, pixel_box=PixelBox(u=600 + 80 * i, v=360, w=40, h=40, angle_deg=0))
                     for i in range(2))
        self.bus.publish(keys.detections_key(self.cell_id), DetectionFrame(
            cell_id=self.cell_id, stamp_ns=now_ns(), camera_id="cam-1", seq=self._seq, frame_id="camera",
            source="bench", detections=dets))

    def _preview(self) -> None:
        self.bus.publish_bytes(keys.preview_key(self.cell_id), self.jpeg, encoding="image/jpeg")

    def _state(self) -> None:
        self.bus.publish(keys.robot_state_key(self.cell_id), RobotState(
            cell_id=self.cell_id, stamp_ns=now_ns(), connected=True, tcp_pose_rotvec=(0.3, 0.0, 0.3, 3.14, 0.0, 0.0),
            joints_rad=(0.0, -1.5, 1.5, -1.5, -1.5, 0.0), robot_mode=7, safety_mode=1, runtime_state=2))

    def _job(self) -> None:
        if not self.jobs_on.is_set():
            return
        self._jobs += 1
        job_id = f"job-bench-{self._jobs}"
        self.sent_jobs[job_id] = time.monotonic_ns()
        self.bus.publish(keys.job_key(self.cell_id, job_id), JobStatus(
            cell_id=self.cell_id, stamp_ns=now_ns(), job_id=job_id, delivery_id=f"bench-{self._jobs}",
            state=JobState.QUEUED), reliable=True)


class PageStreams:
    """One page's streams (SSE and MJPEG), read in threads; notes when each job event arrives."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.job_seen: dict[str, int] = {}
        self.frames = 0
        self._stop = threading.Event()
        self.ready = threading.Event()  # the SSE snapshot arrived: every later job is an event
        self._threads = [threading.Thread(target=self._sse, daemon=True),
                         threading.Thread(target=self._mjpeg, daemon=True)]
        for t in self._threads:
            t.start()
        if not self.ready.wait(10.0):
            raise PickcellError("the view's event stream sent no snapshot within 10 s")

    def _sse(self) -> None:
        import httpx

        with httpx.stream("GET", self.url + "api/events", timeout=None) as r:
            kind = None
            for line in r.iter_lines():
                if self._stop.is_set():
                    return
                if line.startswith("event: "):
                    kind = line[7:]
                elif line.startswith("data: ") and kind == "snapshot":
                    self.ready.set()
                elif line.startswith("data: ") and kind == "job":
                    t = time.monotonic_ns()
                    job_id = json.loads(line[6:])["job_id"]
                    self.job_seen.setdefault(job_id, t)

    def _mjpeg(self) -> None:
        import httpx

        with httpx.stream("GET", self.url + "preview.mjpg", timeout=None) as r:
            for chunk in r.iter_bytes():
                if self._stop.is_set():
                    return
                self.frames += chunk.count(b"--frame\r\n")

    def close(self) -> None:
        self._stop.set()


OBSERVE = """() => { window.__seen = {};
  new MutationObserver((muts) => { const t = Date.now();
    for (const m of muts) for (const n of m.addedNodes) if (n.dataset && n.dataset.job) window.__seen[n.dataset.job] ??= t;
  }).observe(document.querySelector('#jobs tbody'), {childList: true}); }"""
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                  "--no-first-run", "--disable-sync"]


def browser_latency(url: str, bus: ZenohBus, cell_id: str, n: int = 100) -> dict[str, Any]:
    """JobStatus publish -> its row in the page's DOM, in headless Chromium (ms)."""
    import shutil

    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium")
    if chromium is None:
        raise PickcellError("--browser needs Debian's chromium (apt-get install chromium)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_FLAGS)
        try:
            page = b.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            page.wait_for_selector("#chip-link.ok", timeout=15_000)
            page.evaluate(OBSERVE)
            sent: dict[str, float] = {}
            for i in range(n):
                job_id = f"job-browser-{i}"
                sent[job_id] = time.time() * 1000.0
                bus.publish(keys.job_key(cell_id, job_id), JobStatus(
                    cell_id=cell_id, stamp_ns=now_ns(), job_id=job_id, delivery_id=f"browser-{i}",
                    state=JobState.QUEUED), reliable=True)
                time.sleep(0.1)  # 10 Hz
            deadline = time.monotonic() + 10.0
            seen: dict[str, float] = {}
            while time.monotonic() < deadline and len(seen) < n:
                seen = page.evaluate("window.__seen")
                page.wait_for_timeout(200)
        finally:
            b.close()
    lat = sorted(seen[j] - t for j, t in sent.items() if j in seen)
    return {"browser_jobs_seen": len(lat), "browser_p50_ms": round(percentile(lat, 50), 1),
            "browser_p99_ms": round(percentile(lat, 99), 1), "browser_max_ms": round(lat[-1], 1) if lat else None}


def run_bench_operator(config_path: Path | None, *, duration_s: float = 10.0, rounds: int = 2,
                       json_out: bool = False, browser: bool = False) -> int:
    cfg = load_config(config_path or example_config())
    cell = cfg.cell.id
    work = Path(tempfile.mkdtemp(prefix="pickcell-bench-operator-"))
    rport, vport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{rport}"
    token = work / "token"
    token.write_text(secrets.token_urlsafe(24))
    procs: list[subprocess.Popen] = []
    out: dict[str, Any] = {"duration_s": duration_s, "rounds": []}
    try:
        router = subprocess.Popen([*cli_command(), "router", "--listen", endpoint], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
        procs.append(router)
        _wait_port(rport, router)
        view = subprocess.Popen([*cli_command(), "operator", "--config", str(config_path or example_config()),
                                 "--connect", endpoint, "--listen", f"127.0.0.1:{vport}", "--token-file", str(token)],
                                stdout=subprocess.DEVNULL, stderr=open(work / "view.log", "wb"))  # noqa: SIM115
        procs.append(view)
        _wait_port(vport, view, 30.0)
        url = f"http://127.0.0.1:{vport}/"
        with ZenohBus(zenoh_config_json(connect=[endpoint])) as bus:
            direct: dict[str, int] = {}
            bus.subscribe(keys.jobs_wildcard(cell), JobStatus,
                          lambda st: direct.setdefault(st.job_id, time.monotonic_ns()))
            traffic = Traffic(bus, cell, _preview_jpeg(cfg.camera.width, cfg.camera.height))
            traffic.start()
            time.sleep(1.0)  # the view's subscriptions reach the router (its port opened after them)
            for _ in range(rounds):
                r: dict[str, Any] = {}
                for phase in ("idle", "traffic", "page"):
                    page = PageStreams(url) if phase == "page" else None
                    if phase != "idle":
                        traffic.running.set()
                    if page is not None:
                        traffic.sent_jobs.clear()
                        direct.clear()
                        page.job_seen.clear()
                        traffic.jobs_on.set()
                    c0, t0 = _cpu_s(view.pid), time.monotonic()
                    time.sleep(duration_s)  # the measured interval
                    c1, t1 = _cpu_s(view.pid), time.monotonic()
                    traffic.jobs_on.clear()
                    r[f"cpu_{phase}_pct"] = round(100.0 * (c1 - c0) / (t1 - t0), 2)
                    if page is not None:
                        time.sleep(0.5)
                        sent = dict(traffic.sent_jobs)
                        via_view = sorted((page.job_seen[j] - t) / 1e6 for j, t in sent.items() if j in page.job_seen)
                        bare = sorted((direct[j] - t) / 1e6 for j, t in sent.items() if j in direct)
                        r["jobs_sent"], r["jobs_seen"] = len(sent), len(via_view)
                        r["job_to_sse_p50_ms"] = round(percentile(via_view, 50), 2)
                        r["job_to_sse_p99_ms"] = round(percentile(via_view, 99), 2)
                        r["zenoh_bare_p50_ms"] = round(percentile(bare, 50), 2)
                        r["zenoh_bare_p99_ms"] = round(percentile(bare, 99), 2)
                        r["mjpeg_frames"] = page.frames
                        page.close()
                    traffic.running.clear()
                r["added_by_traffic_pct"] = round(r["cpu_traffic_pct"] - r["cpu_idle_pct"], 2)
                r["added_with_page_pct"] = round(r["cpu_page_pct"] - r["cpu_idle_pct"], 2)
                out["rounds"].append(r)
                if not json_out:
                    print(f"round {len(out['rounds'])}: view CPU (% of one core) idle {r['cpu_idle_pct']}, "  # noqa: T201
                          f"30 Hz detections + 2 Hz previews + 10 Hz state {r['cpu_traffic_pct']}, with a page "
                          f"{r['cpu_page_pct']}; JobStatus -> SSE p50 {r['job_to_sse_p50_ms']} ms, "
                          f"p99 {r['job_to_sse_p99_ms']} ms (bare zenoh p50 {r['zenoh_bare_p50_ms']}, "
                          f"p99 {r['zenoh_bare_p99_ms']} ms; {r['jobs_seen']}/{r['jobs_sent']} seen), "
                          f"{r['mjpeg_frames']} MJPEG frames", flush=True)
            if browser:
                traffic.running.set()
                out["browser"] = browser_latency(url, bus, cell)
                traffic.running.clear()
                if not json_out:
                    b = out["browser"]
                    print(f"browser (headless Chromium, traffic running): JobStatus -> row in the page p50 "  # noqa: T201
                          f"{b['browser_p50_ms']} ms, p99 {b['browser_p99_ms']} ms, max {b['browser_max_ms']} ms "
                          f"({b['browser_jobs_seen']}/100 seen)", flush=True)
            traffic.close()
    finally:
        for p in reversed(procs):
            stop_process(p)
    if json_out:
        print(json.dumps(out), flush=True)  # noqa: T201
    if not port_open("127.0.0.1", vport):
        return 0
    print("pickcell bench operator: the view still listens after its stop", file=sys.stderr)  # noqa: T201
    return 1
