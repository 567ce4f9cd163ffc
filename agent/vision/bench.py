"""`pickcell bench vision [--frames N] [--files K] [--config PATH]`: vision speed figures.

1. Per-frame latency (median, p99) and frames/s at 640x480 and 1280x720 of the full pipeline
   (`Pipeline.process`: detection, sub-pixel outline, pose, calibration, filter) against the bare
   seed pipeline (HSV → inRange → erode/dilate → Canny → findContours → largest bounding box →
   pinhole arithmetic), both from images in memory and with `cv2.imread` of PNG files, measured
   in the same run — with OpenCV's default threads and on one core (`cv2.setNumThreads(1)`).
2. Tracking (`bench_tracking`, one thread): the camera is fixed and a delivered part lies still,
   so the figure that matters in the cell is a stream of frames of one scene differing by sensor
   noise. The tracked pipeline (`agent.vision.tracking`) against the bare seed pipeline on the
   same frames, at 640x480 and 1280x720 (camera mode), for a still scene and for a new scene every
   30 frames (a full search each time); and the HSV workspace mode (`workspace.example.toml`:
   ArUco markers tracked too), tracked against untracked, with its frames/s.
3. Process to process: `pickcell detect` over K 1280x720 PNG files against a script running the
   seed pipeline over the same files (best of 3, wall clock).
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from schemas.stats import percentile

SEED_SCRIPT = r'''
import json, sys
import cv2
import numpy as np
RANGES = [((0, 120, 70), (10, 255, 255)), ((170, 120, 70), (179, 255, 255))]
FX, FY, CX, CY, W_M = {fx}, {fy}, {cx}, {cy}, {w_m}
kernel = np.ones((3, 3), np.uint8)
for path in sys.argv[1:]:
    img = cv2.imread(path)
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, np.array(RANGES[0][0]), np.array(RANGES[0][1]))
    mask |= cv2.inRange(hsv, np.array(RANGES[1][0]), np.array(RANGES[1][1]))
    mask = cv2.dilate(cv2.erode(mask, kernel), kernel)
    edges = cv2.Canny(mask, 50, 150)
    contours, _ = cv2.findContours(edges, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = None
    if contours:
        x, y, w, h = max((cv2.boundingRect(c) for c in contours), key=lambda b: b[2] * b[3])
        z = FX * W_M / w
        out = [(x + w / 2 - CX) * z / FX, (y + h / 2 - CY) * z / FY, z]
    sys.stdout.write(json.dumps({{"source": path, "position_m": out}}) + "\n")
'''

EXAMPLE_TOML = """
[camera]
width = {w}
height = {h}
fx = {fx}
fy = {fx}
cx = {cx}
cy = {cy}
dist = [-0.05, 0.02, 0.0, 0.0, 0.0]
[[objects]]
name = "red-puck"
width_m = 0.040
height_m = 0.040
hsv = [[0, 120, 70, 10, 255, 255], [170, 120, 70, 179, 255, 255]]
z_range_m = [0.55, 0.85]
thickness_m = 0.020
color_bgr = [30, 30, 200]
[synthetic]
T_table_camera = [[1, 0, 0, 0.35], [0, -1, 0, 0], [0, 0, -1, 0.69], [0, 0, 0, 1]]
"""


def seed_pipeline(img: np.ndarray, ranges, kernel, fx: float, fy: float, cx: float, cy: float, w_m: float):
    """The bare seed pipeline (after imread), for in-process timing."""
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, ranges[0][0], ranges[0][1])
    for lo, hi in ranges[1:]:
        mask |= cv2.inRange(hsv, lo, hi)
    mask = cv2.dilate(cv2.erode(mask, kernel), kernel)
    edges = cv2.Canny(mask, 50, 150)
    contours, _ = cv2.findContours(edges, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    x, y, w, h = max((cv2.boundingRect(c) for c in contours), key=lambda b: b[2] * b[3])
    z = fx * w_m / w
    return ((x + w / 2 - cx) * z / fx, (y + h / 2 - cy) * z / fy, z)


def _cfg_text(w: int, h: int) -> str:
    fx = 1000.0 * w / 1280
    return EXAMPLE_TOML.format(w=w, h=h, fx=fx, cx=w / 2, cy=h / 2)


def _stats(times_s: list[float]) -> tuple[float, float, float]:
    a = np.array(times_s) * 1e3
    return percentile(a, 50), percentile(a, 99), float(1e3 / percentile(a, 50))


def _time(fn, items, n: int) -> list[float]:
    out = []
    for i in range(n):
        x = items[i % len(items)]
        t0 = time.perf_counter()
        fn(x)
        out.append(time.perf_counter() - t0)
    return out


def run_bench_vision(frames: int = 300, config: Path | None = None, files: int = 300) -> None:
    import tomllib

    from agent.vision.camera.base import Frame
    from agent.vision.camera.synthetic import random_scene, render_scene
    from agent.vision.pipeline import Pipeline
    from schemas.config import load_config, parse_config

    if config is not None and load_config(config).detector.kind == "learned":
        from agent.vision.learned.bench import bench_learned

        bench_learned(load_config(config), frames)  # the learned pipeline, then the HSV figures on their scenes
        config = None
    tmp = Path(tempfile.mkdtemp(prefix="pickcell-bench-"))
    default_threads = cv2.getNumThreads()
    try:
        print(f"pickcell bench vision: {frames} frames per case, {os.cpu_count()} CPUs, "
              f"OpenCV {cv2.__version__} ({default_threads} threads by default)")
        print(f"{'case':44s} {'median ms':>10s} {'p99 ms':>8s} {'frames/s':>9s}")
        for (w, h) in ((640, 480), (1280, 720)):
            if config is not None and (w, h) == (1280, 720):
                cfg = load_config(config)
                if (cfg.camera.width, cfg.camera.height) != (w, h):
                    cfg = parse_config(tomllib.loads(_cfg_text(w, h)), "<bench>")
            else:
                cfg = parse_config(tomllib.loads(_cfg_text(w, h)), "<bench>")
            rng = np.random.default_rng(7)
            imgs = []
            for _ in range(6):
                img, _ = render_scene(cfg, random_scene(cfg, rng, 3), rng=rng)
                imgs.append(img)
            paths = []
            for i, img in enumerate(imgs):
                p = tmp / f"{w}x{h}_{i}.png"
                cv2.imwrite(str(p), img)
                paths.append(str(p))
            spec = cfg.objects[0]
            ranges = [(np.array(r[:3], np.uint8), np.array(r[3:], np.uint8)) for r in spec.hsv]
            kernel = np.ones((3, 3), np.uint8)
            K = cfg.camera
            pipe = Pipeline(cfg)
            seq = [0]

            def ours(img, pipe=pipe, seq=seq):
                seq[0] += 1
                pipe.process(Frame(image_bgr=img, seq=seq[0], stamp_ns=seq[0], source="bench"))

            def seed(img, ranges=ranges, kernel=kernel, K=K, spec=spec):
                seed_pipeline(img, ranges, kernel, K.fx, K.fy, K.cx, K.cy, spec.width_m)

            for threads in (default_threads, 1):
                cv2.setNumThreads(threads)
                tag = f"{w}x{h}, {threads} thread{'s' if threads > 1 else ''}"
                for name, fn, items in (
                    ("pickcell pipeline", ours, imgs), ("seed pipeline", seed, imgs),
                    ("imread + pickcell pipeline", lambda p, f=ours: f(cv2.imread(p)), paths),
                    ("imread + seed pipeline", lambda p, f=seed: f(cv2.imread(p)), paths),
                ):
                    _time(fn, items, min(20, frames))  # warm-up
                    med, p99, fps = _stats(_time(fn, items, frames))
                    print(f"{name + ', ' + tag:44s} {med:10.2f} {p99:8.2f} {fps:9.1f}")
            cv2.setNumThreads(default_threads)

        bench_tracking(frames)  # the fixed camera: tracked HSV pipelines on still scenes, one thread

        # ---- process to process
        cfg_path = tmp / "bench.toml"
        if config is not None:
            cfg_path = Path(config)
            cfg = load_config(cfg_path)
        else:
            cfg_path.write_text(_cfg_text(1280, 720))
            cfg = load_config(cfg_path)
        rng = np.random.default_rng(11)
        base = [render_scene(cfg, random_scene(cfg, rng, 3), rng=rng)[0] for _ in range(10)]
        file_paths = []
        for i in range(files):
            p = tmp / f"p2p_{i:04d}.png"
            cv2.imwrite(str(p), base[i % len(base)])
            file_paths.append(str(p))
        spec = cfg.objects[0]
        script = tmp / "seed_detect.py"
        script.write_text(SEED_SCRIPT.format(fx=cfg.camera.fx, fy=cfg.camera.fy, cx=cfg.camera.cx,
                                             cy=cfg.camera.cy, w_m=spec.width_m))
        exe = shutil.which("pickcell", path=str(Path(sys.executable).parent)) or shutil.which("pickcell")
        ours_cmd = ([exe] if exe else [sys.executable, "-m", "agent.cell.cli"]) + \
            ["-q", "detect", *file_paths, "--config", str(cfg_path), "--json"]
        seed_cmd = [sys.executable, str(script), *file_paths]

        def wall(cmd) -> float:
            best = math.inf
            for _ in range(3):
                t0 = time.perf_counter()
                r = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
                dt = time.perf_counter() - t0
                if r.returncode != 0:
                    raise RuntimeError(f"{cmd[0]} failed: {r.stderr.decode()[-300:]}")
                best = min(best, dt)
            return best

        t_seed, t_ours = wall(seed_cmd), wall(ours_cmd)
        print(f"process to process, {files} files 1280x720 PNG (best of 3):")
        print(f"  seed pipeline script : {t_seed:6.2f} s ({t_seed / files * 1e3:.2f} ms/image)")
        print(f"  pickcell detect --json: {t_ours:6.2f} s ({t_ours / files * 1e3:.2f} ms/image)  "
              f"ratio {t_ours / t_seed:.2f}x (target <= 1.3x)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ----------------------------------------------------------------------------- tracking


def _stream(cfg, scenes: int, variants: int, frames: int, seed: int) -> list[np.ndarray]:
    """`frames` frames: `scenes` random scenes in turn (frames // scenes each), each frame one of
    `variants` renderings of its scene that differ by sensor noise only."""
    from agent.vision.camera.synthetic import random_scene, render_scene

    rng = np.random.default_rng(seed)
    per = max(1, frames // scenes)
    out: list[np.ndarray] = []
    for k in range(scenes):
        scene = random_scene(cfg, rng, 3)
        imgs = [render_scene(cfg, scene, rng=np.random.default_rng([seed, k, v]))[0] for v in range(variants)]
        out += [imgs[i % variants] for i in range(per)]
    return out


def _run_stream(fn, stream: list[np.ndarray]) -> list[float]:
    out = []
    for img in stream:
        t0 = time.perf_counter()
        fn(img)
        out.append(time.perf_counter() - t0)
    return out


def _run_interleaved(fns, stream: list[np.ndarray]) -> list[list[float]]:
    """Each frame through every function in turn (the order rotating frame by frame), so that the
    load of a shared machine falls on all of them alike; the times of each."""
    out: list[list[float]] = [[] for _ in fns]
    for k, img in enumerate(stream):
        for j in range(len(fns)):
            i = (j + k) % len(fns)
            t0 = time.perf_counter()
            fns[i](img)
            out[i].append(time.perf_counter() - t0)
    return out


def bench_tracking(frames: int = 300) -> None:
    """The tracked HSV pipelines on streams of still scenes (see the module docstring), one thread."""
    import tomllib

    from agent.vision.camera.base import Frame
    from agent.vision.pipeline import Pipeline
    from agent.vision.tracking import TrackStats
    from agent.vision.workspace import MarkerStats
    from schemas.config import load_config, parse_config
    from schemas.resources import example_config

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        print(f"tracking (fixed camera), 1 thread, {frames} frames per stream, each frame through ours and the "
              "seed's in turn; ratio = ours / seed:")
        print(f"{'case':56s} {'median ms':>10s} {'p99 ms':>8s} {'frames/s':>9s} {'ratio p50/p99':>14s}")

        def pipe_fn(pipe: Pipeline):
            seq = [0]

            def run(img, pipe=pipe, seq=seq):
                seq[0] += 1
                pipe.process(Frame(image_bgr=img, seq=seq[0], stamp_ns=seq[0], source="bench"))
            return run

        def row(name: str, t: list[float], base: list[float] | None = None) -> None:
            med, p99, fps = _stats(t)
            ratio = ""
            if base is not None:
                bmed, bp99, _ = _stats(base)
                ratio = f"{med / bmed:6.2f} {p99 / bp99:6.2f}"
            print(f"{name:56s} {med:10.2f} {p99:8.2f} {fps:9.1f} {ratio:>14s}")

        for (w, h) in ((640, 480), (1280, 720)):
            cfg = parse_config(tomllib.loads(_cfg_text(w, h)), "<bench>")
            spec = cfg.objects[0]
            ranges = [(np.array(r[:3], np.uint8), np.array(r[3:], np.uint8)) for r in spec.hsv]
            kernel = np.ones((3, 3), np.uint8)
            K = cfg.camera

            def seed(img, ranges=ranges, kernel=kernel, K=K, spec=spec):
                seed_pipeline(img, ranges, kernel, K.fx, K.fy, K.cx, K.cy, spec.width_m)

            for label, scenes in (("still scene", 1), ("new scene every 30 frames", max(1, frames // 30))):
                stream = _stream(cfg, scenes, 10, frames, seed=17 + w)
                pipe = Pipeline(cfg)
                _run_stream(pipe_fn(pipe), stream[:20])  # warm-up
                pipe.reset()
                pipe.tracker.stats = TrackStats()
                _run_stream(seed, stream[:20])
                ours_t, seed_t = _run_interleaved([pipe_fn(pipe), seed], stream)
                st = pipe.tracker.stats
                row(f"seed pipeline, {w}x{h}, {label}", seed_t)
                row(f"pickcell tracked, {w}x{h}, {label}", ours_t, seed_t)
                print(f"{'':4s}(full searches {st.full_searches}, blobs re-measured {st.refined}, reused {st.reused})")

        # the HSV workspace mode: ArUco markers + bars (config/workspace.example.toml), 1280x720
        cfg = load_config(example_config("workspace.example.toml"))
        stream = _stream(cfg, 1, 10, frames, seed=23)
        spec = cfg.objects[0]
        ranges = [(np.array(r[:3], np.uint8), np.array(r[3:], np.uint8)) for r in spec.hsv]
        kernel = np.ones((3, 3), np.uint8)
        K = cfg.camera

        def seed_ws(img, ranges=ranges, kernel=kernel, K=K, spec=spec):
            seed_pipeline(img, ranges, kernel, K.fx, K.fy, K.cx, K.cy, spec.width_m)

        full, tracked = Pipeline(cfg, track=False), Pipeline(cfg)
        for p in (full, tracked):
            _run_stream(pipe_fn(p), stream[:20])
            p.reset()
        tracked.workspace.stats = MarkerStats()
        seed_t, full_t, tracked_t = _run_interleaved([seed_ws, pipe_fn(full), pipe_fn(tracked)], stream)
        row(f"seed pipeline (no markers), {cfg.camera.width}x{cfg.camera.height} workspace scene", seed_t)
        row("pickcell HSV workspace mode, untracked", full_t, seed_t)
        row("pickcell HSV workspace mode, tracked (markers + blobs)", tracked_t, seed_t)
        ms = tracked.workspace.stats
        print(f"{'':4s}(marker full searches {ms.full_searches}, re-found {ms.refound}, reused {ms.reused}; "
              f"tracked / untracked p50 {_stats(tracked_t)[0] / _stats(full_t)[0]:.2f})")
    finally:
        cv2.setNumThreads(threads)
