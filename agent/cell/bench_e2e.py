"""`pickcell bench e2e`: frame capture -> detection received through the router, and router load.

Part 1: a real `pickcell vision --source synthetic` child process publishes DetectionFrames through
a real `pickcell router` child; a client subscriber (this process, standing where the robot agent
stands) measures `time_ns() - frame.stamp_ns` (the capture stamp, same host clock). Baseline in the
same run: a bare put -> callback of a payload of the same size through the same router.

Part 2: K cells (K = 1, 4, 16) each publishing DetectionFrames at 30 Hz through the router (one
publisher child process for all K streams); latency at a subscriber of all cells and the router's
CPU use (from /proc/<pid>/stat), so users can size a plant.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from schemas import keys
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.errors import PickcellError
from schemas.procs import cli_command, free_port, port_open, stop_process
from schemas.resources import example_config
from schemas.stats import percentile
from schemas.vision import DetectionFrame

DEFAULT_CONFIG = example_config()


def _wait_port(port: int, proc: subprocess.Popen, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise PickcellError(f"child exited early with code {proc.returncode}")
        if port_open("127.0.0.1", port):
            return
        time.sleep(0.05)
    raise PickcellError(f"port {port} did not open within {timeout_s} s")


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cli() -> list[str]:
    return cli_command()


class _Collector:
    def __init__(self) -> None:
        self.lat_ms: list[float] = []
        self.lock = threading.Lock()
        self.n = 0

    def add_ms(self, v: float) -> None:
        with self.lock:
            self.lat_ms.append(v)
            self.n += 1

    def count(self) -> int:
        with self.lock:
            return self.n


def _wait_count(col: _Collector, n: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while col.count() < n and time.monotonic() < deadline:
        time.sleep(0.05)


def bench_capture_to_robot(endpoint: str, config: Path, frames: int) -> dict[str, Any]:
    from schemas.config import load_config

    cfg = load_config(config)
    col = _Collector()
    with ZenohBus(zenoh_config_json(connect=[endpoint])) as bus:
        def on_frame(f: DetectionFrame) -> None:
            col.add_ms((time.time_ns() - f.stamp_ns) / 1e6)

        bus.subscribe(keys.detections_key(cfg.cell.id), DetectionFrame, on_frame)
        vision = subprocess.Popen([*_cli(), "-q", "vision", "--config", str(config), "--source", "synthetic",
                                   "--connect", endpoint], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            _wait_count(col, 10, 30)  # warm-up
            with col.lock:
                col.lat_ms.clear()
                col.n = 0
            _wait_count(col, frames, frames / 10 + 30)
        finally:
            stop_process(vision)
        lat = list(col.lat_ms)
        if not lat:
            err = vision.stderr.read().decode(errors="replace")[-500:] if vision.stderr else ""
            raise PickcellError(f"no DetectionFrame received from `pickcell vision`: {err}")

        # Baseline: bare put -> callback through the same router, same payload size, same rate.
        sample = DetectionFrame(cell_id=cfg.cell.id, camera_id="x", seq=0, stamp_ns=0, frame_id="camera", source="b")
        size = len(sample.model_dump_json())
        base = _Collector()
        with ZenohBus(zenoh_config_json(connect=[endpoint])) as pub:
            bkey = "pickcell/bench/baseline"

            def on_raw(s: Any) -> None:
                t = int.from_bytes(s.payload.to_bytes()[:8], "big")
                base.add_ms((time.time_ns() - t) / 1e6)

            sub = bus.session.declare_subscriber(bkey, on_raw)
            for _ in range(200):  # warm up until the route through the router exists
                pub.session.put(bkey, time.time_ns().to_bytes(8, "big"))
                if base.count():
                    break
                time.sleep(0.02)
            with base.lock:
                base.lat_ms.clear()
                base.n = 0
            for _ in range(len(lat)):
                pub.session.put(bkey, time.time_ns().to_bytes(8, "big") + b"x" * max(0, size - 8))
                time.sleep(1 / 30)
            _wait_count(base, len(lat), 5)
            sub.undeclare()
    return {"frames": len(lat), "p50_ms": percentile(lat, 50), "p99_ms": percentile(lat, 99), "max_ms": max(lat),
            "baseline_put_p50_ms": percentile(base.lat_ms, 50), "baseline_put_p99_ms": percentile(base.lat_ms, 99)}


_PUBLISHER = r"""
import sys, time, json
from schemas.bus import ZenohBus, zenoh_config_json
from schemas import keys
from schemas.vision import Detection, DetectionFrame, PixelBox
endpoint, k, duration_s, rate_hz = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
det = Detection(label="red-puck", position_m=(0.01, 0.02, 0.67), yaw_rad=0.0, confidence=0.95, settled=True,
                pixel_box=PixelBox(u=655, v=389, w=59.7, h=59.7, angle_deg=0))
with ZenohBus(zenoh_config_json(connect=[endpoint])) as bus:
    cells = [f"bench-{i}" for i in range(k)]
    period = 1.0 / rate_hz
    t0 = time.monotonic(); n = 0
    print("ready", flush=True)
    sys.stdin.readline()
    t0 = time.monotonic()
    while time.monotonic() - t0 < duration_s:
        for c in cells:
            bus.publish(keys.detections_key(c), DetectionFrame(cell_id=c, camera_id="cam", seq=n, stamp_ns=time.time_ns(),
                        frame_id="camera", source="bench", detections=(det,)))
        n += 1
        nxt = t0 + n * period
        time.sleep(max(0.0, nxt - time.monotonic()))
    print(n, flush=True)
"""


def bench_router_load(endpoint: str, router_pid: int, k: int, duration_s: float, rate_hz: float = 30.0) -> dict[str, Any]:
    col = _Collector()
    with ZenohBus(zenoh_config_json(connect=[endpoint])) as bus:
        def on_frame(f: DetectionFrame) -> None:
            col.add_ms((time.time_ns() - f.stamp_ns) / 1e6)

        bus.subscribe("pickcell/*/vision/detections", DetectionFrame, on_frame)
        pub = subprocess.Popen([sys.executable, "-c", _PUBLISHER, endpoint, str(k), str(duration_s), str(rate_hz)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            if pub.stdout.readline().strip() != "ready":
                raise PickcellError("load publisher failed to start")
            cpu0, t0 = _cpu_s(router_pid), time.monotonic()
            pub.stdin.write("go\n")
            pub.stdin.flush()
            rounds = int(pub.stdout.readline().strip() or 0)
            cpu1, t1 = _cpu_s(router_pid), time.monotonic()
            _wait_count(col, rounds * k, 3)
        finally:
            stop_process(pub)
    lat = list(col.lat_ms)
    sent = rounds * k
    return {"cells": k, "rate_hz_per_cell": rate_hz, "sent": sent, "received": len(lat),
            "p50_ms": percentile(lat, 50), "p99_ms": percentile(lat, 99),
            "router_cpu_pct_of_core": 100.0 * (cpu1 - cpu0) / max(1e-9, t1 - t0)}


def run_bench_e2e(config: Path | None, frames: int = 300, duration_s: float = 5.0,
                  cells: tuple[int, ...] = (1, 4, 16), json_out: bool = False) -> None:
    config = config or DEFAULT_CONFIG
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([*_cli(), "-q", "router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait_port(port, router)
        cap = bench_capture_to_robot(endpoint, config, frames)
        loads = [bench_router_load(endpoint, router.pid, k, duration_s) for k in cells]
    finally:
        stop_process(router)
    if json_out:
        print(json.dumps({"capture_to_robot": cap, "router_load": loads}))
        return
    print("frame capture -> detection received by a router client (ms)")
    print(f"  pickcell vision (synthetic 1280x720): n={cap['frames']}  p50={cap['p50_ms']:.2f}  "
          f"p99={cap['p99_ms']:.2f}  max={cap['max_ms']:.2f}   (target p99 <= 10 ms)")
    print(f"  baseline bare put->callback, same size: p50={cap['baseline_put_p50_ms']:.2f}  "
          f"p99={cap['baseline_put_p99_ms']:.2f}")
    print("router load, K cells publishing DetectionFrames at 30 Hz each")
    print("      K   sent  recv   p50_ms  p99_ms  router_cpu_%core")
    for r in loads:
        print(f"  {r['cells']:5d} {r['sent']:6d} {r['received']:5d}  {r['p50_ms']:7.2f} {r['p99_ms']:7.2f}  "
              f"{r['router_cpu_pct_of_core']:8.1f}")
