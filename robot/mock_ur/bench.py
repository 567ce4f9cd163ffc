"""`pickcell bench mock-ur`: the mock's RTDE stream at 500 Hz to three clients.

Measures, in one run: (1) the baseline, an idle 500 Hz absolute-deadline sleep loop in its own
process (this machine's scheduling noise); (2) a `pickcell mock-ur` child streaming the
RTDEReceiveInterface recipe (58 variables) to three raw RTDE clients, each in its own process,
which timestamp every data package on arrival. Jitter = |inter-arrival - period|. The mock's CPU
is its process CPU time (utime + stime from /proc) over the wall time of the measurement.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from typing import Any

from robot.mock_ur.launcher import MockUR
from robot.mock_ur.rawclient import RECEIVE_VARIABLES, RawRtdeClient
from schemas.stats import summary as percentiles

JITTER_P99_LIMIT_S = 0.002
CPU_LIMIT = 0.25


def _sleep_loop(rate_hz: float, duration_s: float, out: Any) -> None:
    period = 1.0 / rate_hz
    stamps = []
    next_t = time.monotonic() + period
    end = next_t + duration_s
    while next_t < end:
        d = next_t - time.monotonic()
        if d > 0:
            time.sleep(d)
        stamps.append(time.monotonic())
        next_t += period
    out.put(stamps)


def _client(host: str, rate_hz: float, warmup_s: float, duration_s: float, out: Any) -> None:
    c = RawRtdeClient(host)
    try:
        c.handshake(RECEIVE_VARIABLES, rate_hz)
        t_start = time.monotonic() + warmup_s
        t_end = t_start + duration_s
        stamps = []
        while True:
            t, _ = c.next_package()
            if t >= t_end:
                break
            if t >= t_start:
                stamps.append(t)
        out.put(stamps)
    finally:
        c.close()


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _jitter(stamps: list[float], period_s: float) -> list[float]:
    return [abs((b - a) - period_s) for a, b in zip(stamps, stamps[1:], strict=False)]


def run_bench_mock_ur(duration_s: float = 10.0, host: str = "127.0.0.250", clients: int = 3,
                      rate_hz: float = 500.0, json_out: bool = False) -> int:
    """Print the figures; returns 0 when jitter p99 <= 2 ms and CPU < 25 % of one core, else 1."""
    period = 1.0 / rate_hz
    ctx = mp.get_context("spawn")
    q: Any = ctx.Queue()
    p = ctx.Process(target=_sleep_loop, args=(rate_hz, duration_s, q))
    p.start()
    base_stamps = q.get(timeout=duration_s + 30)
    p.join()
    base = percentiles(_jitter(base_stamps, period))

    warmup_s = 1.0
    with MockUR(host) as mock:
        procs = [ctx.Process(target=_client, args=(host, rate_hz, warmup_s, duration_s, q)) for _ in range(clients)]
        for pr in procs:
            pr.start()
        # CPU window: the same wall window as the clients' measurement (after their warm-up)
        time.sleep(warmup_s + 0.5)  # interpreter start-up of the spawned clients, then warm-up
        c0, w0 = _cpu_s(mock.pid), time.monotonic()  # type: ignore[arg-type]
        time.sleep(duration_s - 1.0)
        c1, w1 = _cpu_s(mock.pid), time.monotonic()  # type: ignore[arg-type]
        results = [q.get(timeout=duration_s + 30) for _ in procs]
        for pr in procs:
            pr.join(10)
        stats = mock.control.stats()
    cpu = (c1 - c0) / (w1 - w0)
    per_client = [percentiles(_jitter(s, period)) for s in results]
    all_j = percentiles([j for s in results for j in _jitter(s, period)])
    received = [len(s) for s in results]
    ok = all_j["p99"] <= JITTER_P99_LIMIT_S and cpu < CPU_LIMIT
    summary = {
        "rate_hz": rate_hz, "clients": clients, "duration_s": duration_s, "variables": len(RECEIVE_VARIABLES),
        "baseline_sleep_loop_jitter_ms": {k: (v * 1e3 if k != "n" else v) for k, v in base.items()},
        "mock_jitter_ms": {k: (v * 1e3 if k != "n" else v) for k, v in all_j.items()},
        "per_client_p99_ms": [c["p99"] * 1e3 for c in per_client],
        "packages_per_client": received, "expected_per_client": int(duration_s * rate_hz),
        "mock_cpu_fraction_of_one_core": cpu,
        "mock_cycle_late_p99_ms": (stats["late_p99_s"] or 0.0) * 1e3,
        "pass": ok,
    }
    if json_out:
        print(json.dumps(summary))
    else:
        b, m = summary["baseline_sleep_loop_jitter_ms"], summary["mock_jitter_ms"]
        print(f"mock-ur RTDE stream: {clients} clients x {rate_hz:.0f} Hz, {len(RECEIVE_VARIABLES)} variables, "
              f"{duration_s:.0f} s")
        print(f"  baseline (idle {rate_hz:.0f} Hz sleep loop) jitter  p50 {b['p50']:.3f} ms  p99 {b['p99']:.3f} ms  "
              f"max {b['max']:.3f} ms")
        print(f"  mock inter-arrival jitter             p50 {m['p50']:.3f} ms  p99 {m['p99']:.3f} ms  "
              f"max {m['max']:.3f} ms  (limit p99 <= {JITTER_P99_LIMIT_S * 1e3:.1f} ms)")
        print(f"  per-client p99 ms: {', '.join(f'{x:.3f}' for x in summary['per_client_p99_ms'])}; "
              f"packages {received} of {summary['expected_per_client']} each")
        print(f"  mock CPU: {cpu * 100:.1f} % of one core (limit {CPU_LIMIT * 100:.0f} %); "
              f"control-cycle lateness p99 {summary['mock_cycle_late_p99_ms']:.3f} ms")
        print(f"  {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1
