"""`pickcell bench record`: the recorder's CPU (% of one core) and MB per hour, against a baseline
from the same run.

A real `pickcell router` child; this process publishes the cell's traffic at its real rates
(DetectionFrames at 30 Hz with the example's detections, RobotState at 10 Hz, a 1280x720 JPEG preview
of the synthetic camera at 2 Hz). Two children receive it side by side: `pickcell record --out`
(the measured one) and the baseline, a bare zenoh client subscribed to the same key expression
whose callback only takes the bytes (the cost of receiving alone). Their CPU is read from
/proc/<pid>/stat once a second: p50 and p99 of the one-second samples, per repetition. MB per hour is
the closed file's size over the recorded span.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from schemas import keys
from schemas.base import now_ns
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.config import load_config
from schemas.errors import PickcellError
from schemas.procs import cli_command, free_port, port_open, stop_process, wait_until
from schemas.resources import example_config
from schemas.robot import RobotState
from schemas.stats import percentile
from schemas.vision import Detection, DetectionFrame, PixelBox

TICK_S = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """utime + stime of a process, seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK_S


def preview_jpeg(cfg: Any) -> bytes:
    import cv2

    from agent.vision.camera.synthetic import render_scene

    img, _ = render_scene(cfg, cfg.synthetic.scene, rng=np.random.default_rng(0))
    cv2.rectangle(img, (600, 320), (680, 400), (0, 255, 0), 2)  # an annotation, as the vision agent draws
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, cfg.vision.preview_jpeg_quality])
    if not ok:
        raise PickcellError("bench record: cannot encode the preview")
    return buf.tobytes()


class Traffic:
    """The cell's three streams at their rates, from one thread (one publisher per key)."""

    def __init__(self, bus: ZenohBus, cfg: Any, jpeg: bytes) -> None:
        self.bus, self.cell, self.jpeg = bus, cfg.cell.id, jpeg
        self.stop = threading.Event()
        self.sent = 0
        dets = tuple(Detection(label=o.name, position_m=(0.01 * i, 0.02, 0.66), yaw_rad=0.1, confidence=0.93,
                               settled=True, pixel_box=PixelBox(u=640, v=360, w=40, h=40, angle_deg=5.0),
                               width_m=o.width_m, track_id=i) for i, o in enumerate(cfg.objects or ()))
        self.dets = dets or (Detection(label="part", position_m=(0, 0, 0.66), yaw_rad=0, confidence=0.9,
                                       settled=True, pixel_box=PixelBox(u=1, v=1, w=1, h=1, angle_deg=0)),)
        self.thread = threading.Thread(target=self.run, daemon=True, name="bench-traffic")

    def run(self) -> None:
        t0, i = time.monotonic(), 0
        c = self.cell
        while not self.stop.is_set():
            self.bus.publish(keys.detections_key(c), DetectionFrame(
                cell_id=c, stamp_ns=now_ns(), camera_id="cam-1", seq=i, frame_id="camera", source="synthetic",
                detections=self.dets))
            if i % 3 == 0:
                self.bus.publish(keys.robot_state_key(c), RobotState(
                    cell_id=c, stamp_ns=now_ns(), connected=True, tcp_pose_rotvec=(0.3, 0.0, 0.3, 3.14159, 0.0, 0.0),
                    joints_rad=(0.0, -1.57, 1.57, -1.57, -1.57, 0.0), robot_mode=7, safety_mode=1, runtime_state=2))
            if i % 15 == 0:
                self.bus.publish_bytes(keys.preview_key(c), self.jpeg, encoding="image/jpeg")
            self.sent += 1
            i += 1
            self.stop.wait(max(0.0, t0 + i / 30.0 - time.monotonic()))  # the 30 Hz schedule itself


def _baseline_main(endpoint: str, key: str) -> None:
    """The baseline child: receive every sample, do nothing with it."""
    with ZenohBus(zenoh_config_json(connect=[endpoint])) as bus:
        n = [0]
        bus.subscribe_keyed(key, lambda _k, _d: n.__setitem__(0, n[0] + 1))
        print("ready", flush=True)
        sys.stdin.read()  # until the bench closes our stdin


def _sample(pids: dict[str, int], duration_s: float) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {k: [] for k in pids}
    last = {k: cpu_s(p) for k, p in pids.items()}
    t_last = time.monotonic()
    end = t_last + duration_s
    while time.monotonic() < end:
        time.sleep(1.0)  # the sampling period of the CPU meter
        now = time.monotonic()
        for k, p in pids.items():
            c = cpu_s(p)
            out[k].append(100.0 * (c - last[k]) / (now - t_last))
            last[k] = c
        t_last = now
    return out


def run_bench_record(config_path: Path | None, *, duration_s: float = 20.0, repeats: int = 2,
                     json_out: bool = False) -> int:
    cfg_path = Path(config_path) if config_path else example_config()
    cfg = load_config(cfg_path)
    jpeg = preview_jpeg(cfg)
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    router = subprocess.Popen([*cli_command(), "router", "--listen", ep], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=env)
    results: list[dict[str, Any]] = []
    tmp = Path(tempfile.mkdtemp(prefix="pickcell-bench-record-"))
    try:
        wait_until(lambda: port_open("127.0.0.1", port), 15, "the router")
        with ZenohBus(zenoh_config_json(connect=[ep])) as bus:
            for rep in range(repeats):
                out = tmp / f"rec-{rep}.mcap"
                rec = subprocess.Popen([*cli_command(), "record", "--config", str(cfg_path), "--connect", ep,
                                        "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                       env=env)
                base = subprocess.Popen([sys.executable, "-c", "import sys; from agent.record.bench import "
                                         f"_baseline_main; _baseline_main({ep!r}, {f'pickcell/{cfg.cell.id}/**'!r})"],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                        env=env)
                try:
                    assert base.stdout is not None
                    base.stdout.readline()
                    ready = threading.Event()
                    h = bus.watch_liveliness(keys.alive_key(cfg.cell.id, "record", "mcap"),
                                                 lambda _k, alive, ev=ready: alive and ev.set())
                    wait_until(ready.is_set, 30, "the recorder's liveliness token", alive=rec)
                    h.undeclare()
                    traffic = Traffic(bus, cfg, jpeg)
                    traffic.thread.start()
                    time.sleep(2.0)  # warm-up: routes declared, first chunks written
                    cpu = _sample({"recorder": rec.pid, "baseline": base.pid}, duration_s)
                    traffic.stop.set()
                    traffic.thread.join(5)
                finally:
                    stop_process(rec, 20.0)
                    if base.stdin:
                        base.stdin.close()
                    stop_process(base, 5.0)
                results.append(_figures(rep, out, cpu, len(jpeg)))
    finally:
        stop_process(router)
    report(results, json_out)
    return 0


def _figures(rep: int, path: Path, cpu: dict[str, list[float]], jpeg_bytes: int) -> dict[str, Any]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    st = s.statistics
    span_s = (st.message_end_time - st.message_start_time) / 1e9
    counts = {s.channels[c].topic.rsplit("/", 2)[-1] if not s.channels[c].topic.endswith("**") else "alive": n
              for c, n in st.channel_message_counts.items()}
    size = path.stat().st_size
    fig = {"repeat": rep, "recorded_span_s": round(span_s, 1), "file_bytes": size, "messages": counts,
           "mb_per_hour": round(size / span_s * 3600 / 1e6, 1) if span_s > 0 else None, "preview_jpeg_bytes": jpeg_bytes}
    for k, v in cpu.items():
        fig[f"{k}_cpu_pct_p50"] = round(percentile(v, 50), 2)
        fig[f"{k}_cpu_pct_p99"] = round(percentile(v, 99), 2)
        fig[f"{k}_cpu_pct_mean"] = round(float(np.mean(v)), 2)
    fig["recorder_over_baseline_pct_mean"] = round(fig["recorder_cpu_pct_mean"] - fig["baseline_cpu_pct_mean"], 2)
    return fig


def report(results: list[dict[str, Any]], json_out: bool) -> None:
    for r in results:
        print(f"repeat {r['repeat']}: recorder CPU p50 {r['recorder_cpu_pct_p50']:.2f} % / p99 "
              f"{r['recorder_cpu_pct_p99']:.2f} % of one core (mean {r['recorder_cpu_pct_mean']:.2f} %); baseline "
              f"(receive only) p50 {r['baseline_cpu_pct_p50']:.2f} % / p99 {r['baseline_cpu_pct_p99']:.2f} % "
              f"(mean {r['baseline_cpu_pct_mean']:.2f} %); file {r['file_bytes'] / 1e6:.2f} MB over "
              f"{r['recorded_span_s']} s = {r['mb_per_hour']} MB/h; messages {r['messages']}", flush=True)
    if json_out:
        print(json.dumps({"repeats": results}), flush=True)
