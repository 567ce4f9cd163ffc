"""`pickcell bench vision --config <a learned-detector config>`: the learned pipeline per frame.

One thread (OpenCV and onnxruntime), 1280x720 frames of the scene family (`agent.vision.camera.scene`):
a few scenes in turn, each a stream of frames that differ by sensor noise (a fixed camera). Per
frame: the whole `Pipeline.process` (markers, rectification, inference, decoding and NMS,
refinement and its end check, pose, filter) three ways: the markers tracked and everything after them on every
frame (the issue's figure), every stage on every frame (`track=False`: a full marker search too),
and tracked (a frame whose rectified workspace did not change reuses the last measurements); then
each stage on its own; the seed's bare HSV pipeline on the same
frames is the baseline measured in the same run.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from schemas.stats import percentile


def _frames(cfg, scenes: int, per_scene: int, seed: int) -> list[np.ndarray]:
    from agent.vision.camera.render import render
    from agent.vision.camera.scene import sample_scene

    out = []
    for k in range(scenes):
        rng = np.random.default_rng([seed, k])
        scene = sample_scene(cfg, rng)
        base, _ = render(cfg, scene, rng, noise=False)
        noise_std = max(float(scene.noise_std), 1.0)
        variants = []
        for v in range(8):
            n = np.random.default_rng([seed, k, v]).standard_normal(base.shape, dtype=np.float32) * noise_std
            variants.append(np.clip(base.astype(np.float32) + n + 0.5, 0, 255).astype(np.uint8))
        out += [variants[i % len(variants)] for i in range(per_scene)]
    return out


def _row(name: str, t_s: list[float], base: list[float] | None = None) -> None:
    a = np.array(t_s) * 1e3
    med, p99 = percentile(a, 50), percentile(a, 99)
    ratio = ""
    if base is not None:
        b = np.array(base) * 1e3
        ratio = f"{med / percentile(b, 50):7.2f}"
    print(f"{name:52s} {med:9.2f} {p99:8.2f} {1e3 / med:9.1f} {ratio:>8s}")


def bench_learned(cfg, frames: int = 300, scenes: int = 5, seed: int = 31) -> dict[str, float]:
    """Prints the table; returns the whole pipeline's p50/p99 (ms)."""
    from agent.vision.bench import seed_pipeline
    from agent.vision.camera.base import Frame
    from agent.vision.learned.decode import decode, nms
    from agent.vision.pipeline import Pipeline

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        stream = _frames(cfg, scenes, max(1, frames // scenes), seed)
        pipe = Pipeline(cfg)
        det = pipe.learned
        ranges = [(np.array([0, 120, 70], np.uint8), np.array([10, 255, 255], np.uint8)),
                  (np.array([170, 120, 70], np.uint8), np.array([179, 255, 255], np.uint8))]
        kernel = np.ones((3, 3), np.uint8)
        K = cfg.camera

        def seed_fn(img):
            seed_pipeline(img, ranges, kernel, K.fx, K.fy, K.cx, K.cy, 0.04)

        seq = [0]

        def ours(img):
            seq[0] += 1
            pipe.process(Frame(image_bgr=img, seq=seq[0], stamp_ns=seq[0], source="bench"))

        def timed(fn) -> list[float]:
            out = []
            for img in stream:
                t0 = time.perf_counter()
                fn(img)
                out.append(time.perf_counter() - t0)
            return out

        for img in stream[:10]:  # warm-up (onnxruntime's first runs, caches)
            ours(img)
            seed_fn(img)
        pipe.reset()
        det.reused = 0
        seed_t = timed(seed_fn)
        ours_t = timed(ours)

        def timed_pipeline(p: Pipeline) -> list[float]:
            n = [0]

            def run(img):
                n[0] += 1
                p.process(Frame(image_bgr=img, seq=n[0], stamp_ns=n[0], source="bench"))

            for img in stream[:5]:  # warm-up
                run(img)
            p.reset()
            return timed(run)

        fresh_t = timed_pipeline(Pipeline(cfg, track=False))  # every stage on every frame
        # the figure: markers tracked (a fixed camera), everything after them on every frame
        measuring = Pipeline(cfg)
        measuring.learned.track = False
        measuring_t = timed_pipeline(measuring)
        n_det = len(pipe.process(Frame(image_bgr=stream[-1], seq=10**6, stamp_ns=10**6, source="bench")).detections)
        # the stages, one by one, on the same frames
        st: dict[str, list[float]] = {k: [] for k in ("markers", "rectification", "inference", "decoding + NMS",
                                                       "refinement + pose", "of which the end check")}
        pipe.reset()
        if det.ends is not None:
            det.ends.checked = det.ends.doubted = det.ends.remeasured = det.ends.model_pose = 0
        for img in stream:
            t0 = time.perf_counter()
            pose = det.locator.locate(img)
            t1 = time.perf_counter()
            if pose is None:
                continue
            rect = det.rectifier.rectify(img, pose.T_camera_workspace)
            t2 = time.perf_counter()
            y = det.model.infer(rect)
            t3 = time.perf_counter()
            boxes = nms(decode(y, det.grid, det.model.stride, len(det.specs), cfg.detector.min_score), cfg.detector.nms_iou)
            t4 = time.perf_counter()
            ends_s = det.ends.seconds if det.ends is not None else 0.0
            det.refine_boxes(img, pose.T_camera_workspace, boxes)
            t5 = time.perf_counter()
            for k, dt in zip(("markers", "rectification", "inference", "decoding + NMS", "refinement + pose"),
                             (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True):
                st[k].append(dt)
            if det.ends is not None:
                st["of which the end check"].append(det.ends.seconds - ends_s)
        print(f"learned detector ({cfg.camera.width}x{cfg.camera.height}, 1 thread, {len(stream)} frames of "
              f"{scenes} scenes, fixed camera, ~{n_det} parts in the last frame); ratio = / seed p50:")
        print(f"{'case':52s} {'p50 ms':>9s} {'p99 ms':>8s} {'frames/s':>9s} {'ratio':>8s}")
        _row("seed pipeline (bare HSV), same frames", seed_t)
        _row("pickcell learned, markers tracked, measured every frame", measuring_t, seed_t)
        _row("pickcell learned pipeline, every stage every frame", fresh_t, seed_t)
        _row("pickcell learned pipeline, tracked (Pipeline.process)", ours_t, seed_t)
        print(f"{'':4s}(tracked: {det.reused} of {len(stream)} frames unchanged, measurements reused)")
        for k, v in st.items():
            if v:
                _row(f"  stage: {k}", v)
        if det.ends is not None:
            e = det.ends
            print(f"{'':4s}(end check, over the stage runs: {e.checked} rods checked, {e.doubted} doubted, "
                  f"{e.remeasured} measured again, {e.model_pose} at the model's own pose)")
        a, f, m = np.array(ours_t) * 1e3, np.array(fresh_t) * 1e3, np.array(measuring_t) * 1e3
        return {"p50_ms": percentile(m, 50), "p99_ms": percentile(m, 99),
                "full_search_p50_ms": percentile(f, 50), "full_search_p99_ms": percentile(f, 99),
                "tracked_p50_ms": percentile(a, 50), "tracked_p99_ms": percentile(a, 99)}
    finally:
        cv2.setNumThreads(threads)
