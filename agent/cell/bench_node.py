"""`pickcell bench node`: what `pickcell vision --source synthetic` delivers through a router.

A real `pickcell router` child and a real `pickcell vision` child; this process is a client of the
router (where the robot agent stands) and measures

- frames/s received on `…/vision/detections`, against the rate the agent is configured for
  (min(synthetic.rate_hz, vision.max_rate_hz)): the baseline of the same run;
- the `…/vision/latest` query round trip (p50, p99), against a baseline in the same run: the same
  querier asking a static queryable (another client session of this process, same router) that
  answers with a payload of the same size.
"""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from schemas import keys
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.config import load_config
from schemas.errors import PickcellError
from schemas.procs import cli_command, free_port, port_open, stop_process
from schemas.resources import example_config
from schemas.stats import percentile
from schemas.vision import DetectionFrame

DEFAULT_CONFIG = example_config()


def _cli() -> list[str]:
    return cli_command()


def _wait(cond: Any, timeout_s: float, what: str, proc: subprocess.Popen | None = None) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            break
        time.sleep(0.02)  # polling a condition in a benchmark driver
    err = proc.stderr.read().decode(errors="replace")[-500:] if proc is not None and proc.stderr else ""
    raise PickcellError(f"bench node: timed out waiting for {what} {err}".strip())


def _percentiles_ms(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e3
    return {"p50_ms": percentile(a, 50), "p99_ms": percentile(a, 99), "n": len(a)}


def _query_times(bus: ZenohBus, key: str, n: int) -> list[float]:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        replies = bus.query(key, DetectionFrame, timeout_s=2.0)
        dt = time.perf_counter() - t0
        if not replies:
            raise PickcellError(f"bench node: no reply from {key}")
        times.append(dt)
    return times


def _wait_route(bus: ZenohBus, key: str, timeout_s: float = 10.0) -> None:
    """A new queryable's declaration reaches the router asynchronously: ask until it answers."""
    deadline = time.monotonic() + timeout_s
    while not bus.query(key, DetectionFrame, timeout_s=1.0):
        if time.monotonic() > deadline:
            raise PickcellError(f"bench node: no reply from {key} within {timeout_s} s")
        time.sleep(0.02)


def run_bench_node(config_path: Path | None, *, duration_s: float = 5.0, queries: int = 200,
                   json_out: bool = False) -> dict[str, Any]:
    config = Path(config_path) if config_path is not None else DEFAULT_CONFIG
    cfg = load_config(config)
    cell = cfg.cell.id
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([*_cli(), "-q", "router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ})
    vision = None
    try:
        _wait(lambda: port_open("127.0.0.1", port), 15, "the router", router)
        conf = zenoh_config_json(connect=[endpoint])
        with ZenohBus(conf) as bus, ZenohBus(conf) as static:
            stamps: list[float] = []
            lock = threading.Lock()

            def on_frame(_: DetectionFrame) -> None:
                with lock:
                    stamps.append(time.perf_counter())

            bus.subscribe(keys.detections_key(cell), DetectionFrame, on_frame)
            vision = subprocess.Popen([*_cli(), "-q", "vision", "--config", str(config), "--source", "synthetic",
                                       "--connect", endpoint], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE, env={**os.environ})
            _wait(lambda: len(stamps) >= 10, 60, "the first frames", vision)  # warm-up
            with lock:
                stamps.clear()
            time.sleep(duration_s)  # the measurement window
            with lock:
                window = list(stamps)
            if len(window) < 2:
                raise PickcellError("bench node: fewer than 2 frames in the window")
            fps = (len(window) - 1) / (window[-1] - window[0])
            target_hz = min(cfg.synthetic.rate_hz, cfg.vision.max_rate_hz)

            latest = _wait(lambda: bus.query(keys.latest_key(cell), DetectionFrame, timeout_s=2.0), 30,
                           "a settled `latest` reply", vision)[0]
            static_key = f"pickcell/{cell}/bench/static"
            static.queryable(static_key, lambda params, payload: latest)
            _wait_route(bus, static_key)
            _query_times(bus, static_key, 10)  # warm-up of both paths
            _query_times(bus, keys.latest_key(cell), 10)
            q_latest = _percentiles_ms(_query_times(bus, keys.latest_key(cell), queries))
            q_static = _percentiles_ms(_query_times(bus, static_key, queries))
    finally:
        if vision is not None:
            stop_process(vision)
        stop_process(router)
    result = {
        "frames_per_s": fps, "frames_per_s_target": target_hz, "frames": len(window), "window_s": duration_s,
        "latest_query": q_latest, "static_query_baseline": q_static,
        "latest_payload_bytes": len(latest.model_dump_json()),
    }
    if json_out:
        print(json.dumps(result))  # data on stdout
    else:
        print(f"pickcell vision --source synthetic through a router ({endpoint}):")
        print(f"  detections received: {fps:.1f} frames/s over {duration_s:.0f} s "
              f"(configured rate {target_hz:.1f} Hz; {len(window)} frames)")
        print(f"  latest query round trip: p50 {q_latest['p50_ms']:.2f} ms, p99 {q_latest['p99_ms']:.2f} ms "
              f"(n={q_latest['n']})")
        print(f"  baseline, static queryable, same payload size: p50 {q_static['p50_ms']:.2f} ms, "
              f"p99 {q_static['p99_ms']:.2f} ms")
    return result
