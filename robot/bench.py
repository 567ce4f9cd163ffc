"""`pickcell bench robot`: delivery event -> first motion command, with a settled detection at hand.

Set-up, all on this machine: a `pickcell router` child, a `pickcell mock-ur` child (fast motion,
short mill timings), and the robot agent as a `pickcell robot` child (its driver a grandchild),
as on a cell PC. This process plays the camera (settled DetectionFrames at 30 Hz) and the AMR.

Measured: from `time.monotonic()` just before the DeliveryEvent is published here to the mock's
`move_start` event of that job's first motion (the mock stamps it with `time.monotonic()` in the
control cycle that received the command, the same host clock). So the figure covers Zenoh through
the router, the agent's journal commit, its checks (arm readiness, the controller's
isPoseWithinSafetyLimits and getInverseKinematicsHasSolution round trips) and the command through
ur_rtde to the controller. Baseline in the same run: a bare zenoh put -> subscriber callback
through the same router.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from schemas import keys
from schemas.base import now_ns
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.cell import DeliveryEvent, JobStatus
from schemas.config import load_config
from schemas.errors import PickcellError
from schemas.procs import cli_command, free_port, port_open, stop_process, wait_until
from schemas.resources import example_config
from schemas.robot import RobotState
from schemas.stats import percentile, summary
from schemas.vision import Detection, DetectionFrame, PixelBox

log = logging.getLogger(__name__)

BENCH_HOST = "127.0.43.1"
TARGET_P99_S = 0.020
BREAKDOWN = ("queue", "detection", "checks", "journal", "command", "total")


def _wait(cond, timeout_s: float, what: str) -> None:  # noqa: ANN001
    wait_until(cond, timeout_s, f"bench robot: {what}")


def _dashboard(host: str, line: str) -> str:
    """One dashboard command over a plain socket (the operator's pendant, in the bench)."""
    import socket

    with socket.create_connection((host, 29999), timeout=3.0) as s:
        f = s.makefile("rwb")
        f.readline()  # welcome
        f.write((line + "\n").encode())
        f.flush()
        return f.readline().decode().strip()


def _bench_config_text(src: Path | None, host: str, journal: Path) -> str:
    import tomlkit

    path = src or example_config()
    doc = tomlkit.parse(path.read_text(encoding="utf-8"))
    doc.setdefault("robot", tomlkit.table())["host"] = host
    doc.setdefault("pick", tomlkit.table())["journal_path"] = str(journal)
    doc["pick"]["detection_timeout_s"] = 5.0
    mock = doc.setdefault("mock", tomlkit.table())
    for k, v in (("speed_scale", 4.0), ("door_move_s", 0.02), ("clamp_s", 0.02), ("cycle_s", 0.02),
                 ("gripper_close_s", 0.02)):
        mock[k] = v
    return tomlkit.dumps(doc)


def bare_zenoh_baseline(endpoint: str, n: int = 300) -> list[float]:
    """put -> callback latency (s) of a 200-byte message through the router, two client sessions."""
    conf = zenoh_config_json(mode="client", connect=[endpoint])
    got: dict[int, float] = {}
    cond = threading.Condition()
    with ZenohBus(conf) as a, ZenohBus(conf) as b:
        import zenoh  # only for the raw subscriber: the baseline has no decoding

        def cb(sample: zenoh.Sample) -> None:
            t = time.monotonic()
            i = int(sample.payload.to_bytes()[:8])
            with cond:
                got[i] = t
                cond.notify_all()

        sub = b.session.declare_subscriber("bench/baseline", cb)
        pub = a.session.declare_publisher("bench/baseline", congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.3)  # let the subscription propagate through the router before the first put
        sent: dict[int, float] = {}
        for i in range(n):
            sent[i] = time.monotonic()
            pub.put(f"{i:08d}".encode() + b"x" * 192)
            with cond:
                cond.wait_for(lambda i=i: i in got, timeout=1.0)
            time.sleep(0.005)
        sub.undeclare()
        pub.undeclare()
    return [got[i] - sent[i] for i in sent if i in got]


def run_bench_robot(deliveries: int, config_path: Path | None, *, json_out: bool = False) -> int:
    from robot.mock_ur.launcher import MockUR
    from robot.planner import grasp_point_base_m

    py = sys.executable
    tmp = Path(tempfile.mkdtemp(prefix="pickcell-bench-robot-"))
    cfg_path = tmp / "cell.toml"
    cfg_path.write_text(_bench_config_text(config_path, BENCH_HOST, tmp / "jobs.sqlite3"), encoding="utf-8")
    cfg = load_config(cfg_path)
    cell = cfg.cell.id
    if not cfg.objects:
        raise PickcellError("bench robot: the config has no [[objects]]")
    spec = cfg.objects[0]
    # The part seen by the camera: the design camera pose puts it at base (0.40, -0.02, top face).
    T_cb = np.linalg.inv(np.asarray(cfg.handeye.T_base_camera, float))
    top_base = np.array([0.40, -0.02, spec.thickness_m])
    p_cam = T_cb[:3, :3] @ top_base + T_cb[:3, 3]
    det = Detection(label=spec.name, position_m=tuple(float(v) for v in p_cam), yaw_rad=0.0, confidence=0.95,
                    settled=True, pixel_box=PixelBox(u=640, v=360, w=40, h=40, angle_deg=0.0))
    grasp = grasp_point_base_m(det, "camera", cfg)

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs: list[subprocess.Popen] = []
    logf = open(tmp / "children.log", "wb")  # noqa: SIM115 - closed in finally
    mock = MockUR(BENCH_HOST, config_path=cfg_path, control_port=free_port(BENCH_HOST))
    stop_feed = threading.Event()
    try:
        procs.append(subprocess.Popen([*cli_command(py), "router", "--listen", endpoint],
                                      stdout=subprocess.DEVNULL, stderr=logf, env=env))
        _wait(lambda: port_open("127.0.0.1", port), 20, "the router")
        mock.start()
        procs.append(subprocess.Popen([*cli_command(py), "robot", "--config", str(cfg_path), "--connect",
                                       endpoint], stdout=subprocess.DEVNULL, stderr=logf, env=env))
        statuses: dict[str, JobStatus] = {}
        lock = threading.Lock()

        def on_status(st: JobStatus) -> None:
            with lock:
                statuses[st.delivery_id] = st

        with ZenohBus(zenoh_config_json(mode="client", connect=[endpoint])) as bus:
            bus.subscribe(keys.jobs_wildcard(cell), JobStatus, on_status)
            arm_up = threading.Event()
            bus.subscribe(keys.robot_state_key(cell), RobotState, lambda st: st.connected and arm_up.set())
            _wait(arm_up.is_set, 60, f"the robot agent's RobotState (see {tmp / 'children.log'})")

            def feed() -> None:
                seq = 0
                while not stop_feed.wait(1 / 30):
                    bus.publish(keys.detections_key(cell), DetectionFrame(
                        cell_id=cell, stamp_ns=now_ns(), camera_id=cfg.camera.id, seq=seq, frame_id="camera",
                        source="bench", detections=(det,)))
                    seq += 1

            threading.Thread(target=feed, name="bench-camera", daemon=True).start()
            latencies_s: list[float] = []
            parts_ms: list[dict[str, float]] = []  # the agent's own breakdown, from each terminal JobStatus
            failed: list[str] = []
            for i in range(deliveries + 1):  # the first one warms up (driver start, mill pose checks)
                did = f"bench-{i:03d}"
                for p in mock.control.world()["parts"]:
                    mock.control.remove_part(p["part_id"])
                mock.control.place_part(f"p{i}", spec.name, [*grasp, 0.0, 0.0, 0.0], width_m=spec.width_m,
                                        thickness_m=spec.thickness_m)
                time.sleep(0.1)  # fresh frames of the placed part reach the agent (the camera runs at 30 Hz)
                ev = DeliveryEvent(cell_id=cell, stamp_ns=now_ns() - 100_000_000, delivery_id=did,
                                   label=spec.name, amr_id="bench")  # dropped 0.1 s ago, seen since
                t_pub = time.monotonic()
                bus.publish(keys.delivery_key(cell), ev, reliable=True)
                _wait(lambda did=did: did in statuses and statuses[did].state.terminal, 120 if i == 0 else 60,
                      f"job of {did} (see {tmp / 'children.log'})")
                moves = mock.control.events(since=t_pub, types=["move_start"])
                if statuses[did].state.value != "loaded" or not moves:
                    why = [e.get("reason") for e in mock.control.events(since=t_pub, types=["protective_stop",
                                                                                             "script_error"])]
                    failed.append(f"{did}: {statuses[did].state.value} {statuses[did].reason}; controller: {why}")
                    if statuses[did].reason and "protective stop" in statuses[did].reason:
                        _dashboard(BENCH_HOST, "unlock protective stop")  # as the operator would
                    continue
                if i > 0:
                    latencies_s.append(moves[0]["t_s"] - t_pub)
                    parts_ms.append(statuses[did].latency_ms or {})
            stop_feed.set()
            baseline_s = bare_zenoh_baseline(endpoint)
    finally:
        stop_feed.set()
        for p in reversed(procs):
            stop_process(p, 10.0)
        mock.stop()
        logf.close()
    res = _figures(deliveries, latencies_s, baseline_s, parts_ms, failed)
    ok = bool(latencies_s) and not failed and percentile(latencies_s, 99) <= TARGET_P99_S
    if not failed:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)  # kept (with children.log) when a job failed
    if json_out:
        print(json.dumps(res))  # noqa: T201
    else:
        _print_report(res, ok, len(latencies_s))
    return 0 if ok else 1


def _figures(deliveries: int, latencies_s: list[float], baseline_s: list[float], parts_ms: list[dict[str, float]],
             failed: list[str]) -> dict:
    ms = 1e3
    return {
        "deliveries": deliveries, "loaded": len(latencies_s), "failed": failed,
        "first_motion_ms": {"p50": ms * percentile(latencies_s, 50), "p99": ms * percentile(latencies_s, 99),
                            "max": ms * max(latencies_s, default=float("nan"))},
        "baseline_zenoh_put_to_callback_ms": {"p50": ms * percentile(baseline_s, 50),
                                              "p99": ms * percentile(baseline_s, 99), "n": len(baseline_s)},
        "breakdown_ms": {part: summary([p[part] for p in parts_ms if part in p]) for part in BREAKDOWN},
        "target_p99_ms": ms * TARGET_P99_S,
        "measured_at": "mock move_start event (controller side) vs publish time, same host monotonic clock",
    }


def _print_report(res: dict, ok: bool, jobs: int) -> None:
    fm, bl = res["first_motion_ms"], res["baseline_zenoh_put_to_callback_ms"]
    print(f"delivery event -> first motion command ({jobs} jobs, settled detection at hand; "  # noqa: T201
          f"measured at the controller: mock move_start vs publish, same host clock)")
    print(f"  p50 {fm['p50']:.1f} ms   p99 {fm['p99']:.1f} ms   max {fm['max']:.1f} ms   "  # noqa: T201
          f"target p99 <= {res['target_p99_ms']:.0f} ms: {'PASS' if ok else 'FAIL'}")
    print(f"baseline, bare zenoh put -> callback through the same router ({bl['n']} msgs): "  # noqa: T201
          f"p50 {bl['p50']:.2f} ms   p99 {bl['p99']:.2f} ms")
    print("the agent's own breakdown (delivery callback -> first move command returned):")  # noqa: T201
    for part, s in res["breakdown_ms"].items():
        print(f"  {part:<10} p50 {s['p50']:6.2f} ms   p99 {s['p99']:6.2f} ms")  # noqa: T201
    for f in res["failed"]:
        print(f"  failed: {f}")  # noqa: T201
