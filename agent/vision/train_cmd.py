"""`pickcell train detector --config PATH --out models/bin-detector.onnx [--images N] [--epochs E] [--seed S]`.

Renders its own data (the scene family of `agent.vision.camera.scene`, seen through the markers and
rectified as the pipeline sees it; worker processes), trains the rotated-box network with a
progress bar on stderr, exports it to ONNX (with its classes and grid in the metadata), evaluates
the exported model through the full learned detector (onnxruntime, one thread: markers,
rectification, network, decoding, NMS, refinement, pose) on held-out renders, and writes the
model card (README.md beside the model). Needs the `[train]` extra (torch, onnx).

Seeds: scene i of the training set is `default_rng(10_000_000 * (S + 1) + i)`, the held-out scene j
`default_rng(10_000_000 * (S + 1) + 5_000_000 + j)` — neither is a `[seed, i]` sequence, which is
what `pickcell synth` and `pickcell eval --synthetic` draw.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import sys
import time
from pathlib import Path

from schemas.errors import ConfigError, PickcellError

log = logging.getLogger(__name__)

M_PER_PX = 0.002
EVAL_MIN_SCORE = 0.1


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _footprints(dets, truths):
    from agent.vision.metrics import Footprint

    t = [Footprint(label=lab, x_m=p[0], y_m=p[1], yaw_rad=yaw, length_m=L, width_m=W,
                   shape="circle" if shape == "cylinder" else "rect") for lab, shape, p, yaw, L, W in truths]
    d = [Footprint(label=m.label, x_m=m.position_m[0], y_m=m.position_m[1], yaw_rad=m.yaw_rad, length_m=m.width_m,
                   width_m=m.height_m, shape="circle" if m.shape == "cylinder" else "rect", score=m.confidence)
         for m in dets]
    return t, d


def run_train_detector(config: Path | None, out: Path, images: int = 1200, epochs: int = 12, seed: int = 0,
                       eval_images: int = 60, workers: int = 2, threads: int = 2, cache: Path | None = None,
                       budget_min: float | None = None) -> dict:
    try:
        import torch
    except ImportError:
        raise PickcellError("training needs torch: pip install -e '.[train]' (torch==2.13.0, onnx)") from None
    from agent.vision.learned.data import render_dataset, render_scenes
    from agent.vision.learned.net import count_macs, count_parameters
    from agent.vision.learned.rectify import RectifiedGrid
    from agent.vision.learned.train import ProgressBar, export_onnx, train
    from schemas.config import load_config

    if config is None:
        raise ConfigError("--config is required (the cell whose [[objects]] are the classes)")
    cfg = load_config(config)
    if cfg.workspace is None:
        raise ConfigError(f"{config}: the learned detector needs a [workspace] table (the markers)")
    if not cfg.objects:
        raise ConfigError(f"{config}: no [[objects]]: they are the classes to train")
    if images < 2 or epochs < 1 or eval_images < 1:
        raise PickcellError("--images must be >= 2, --epochs >= 1, eval images >= 1")
    if out.suffix != ".onnx":
        raise PickcellError(f"--out must name an .onnx file, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(threads)
    classes = [o.name for o in cfg.objects]
    grid = RectifiedGrid.for_config(cfg, M_PER_PX)
    base = 10_000_000 * (seed + 1)
    t_all = time.monotonic()

    bar = ProgressBar(images, "rendering")
    t0 = time.monotonic()
    samples = render_dataset(cfg, grid, [base + i for i in range(images)], workers=workers, progress=bar.update,
                             cache_dir=cache)
    bar.close()
    t_render = time.monotonic() - t0
    n_parts = sum(len(b) for _, b in samples)

    res = train(samples, len(classes), epochs, seed, progress=lambda label, total: ProgressBar(total, label),
                max_seconds=None if budget_min is None else budget_min * 60)
    del samples
    model = res.model
    params = count_parameters(model)
    macs = count_macs(model, grid.height_px, grid.width_px)
    export_onnx(model, out, classes, grid, extra={"seed": seed, "images": images, "epochs": epochs})

    # ---- held-out evaluation of the exported model, through the whole learned detector
    from agent.vision.learned.detector import LearnedDetector
    from agent.vision.metrics import Evaluation
    from agent.vision.workspace import WorkspaceLocator

    ecfg = cfg.model_copy(update={"detector": cfg.detector.model_copy(
        update={"model": str(out.resolve()), "min_score": EVAL_MIN_SCORE})})
    det = LearnedDetector(ecfg, WorkspaceLocator(ecfg))
    bar = ProgressBar(eval_images, "evaluating")
    t0 = time.monotonic()
    scenes = render_scenes(cfg, [base + 5_000_000 + j for j in range(eval_images)], workers=workers)
    ev = Evaluation()
    times = []
    for img, truths in scenes:
        t1 = time.perf_counter()
        found = det.measure(img)
        times.append(time.perf_counter() - t1)
        t, d = _footprints(found, truths)
        ev.add(t, d)
        bar.update(1)
    bar.close()
    t_eval = time.monotonic() - t0
    report = ev.report()
    wall = time.monotonic() - t_all
    card = {
        "command": f"pickcell train detector --config {config} --out {out} --images {images} --epochs {epochs} --seed {seed}"
                   + (f" --budget-min {budget_min:g}" if budget_min is not None else "")
                   + (f" --cache {cache}" if cache is not None else ""),
        "steps": res.steps, "budget_min": budget_min,
        "classes": classes, "grid": {"m_per_px": grid.m_per_px, "width_px": grid.width_px, "height_px": grid.height_px,
                                     "x0_m": grid.x0_m, "y1_m": grid.y1_m},
        "images": images, "parts": n_parts, "cached": cache is not None, "epochs": epochs, "seed": seed, "eval_images": eval_images,
        "parameters": params, "macs": macs, "flops": 2 * macs, "file_bytes": out.stat().st_size,
        "seconds": {"render": t_render, "train": res.seconds, "eval": t_eval, "total": wall},
        "losses": res.losses, "machine": {"cpu": _cpu_name(), "cpus": os.cpu_count(), "torch_threads": threads,
                                          "torch": torch.__version__, "python": platform.python_version()},
        "detector_ms_p50": 1e3 * sorted(times)[len(times) // 2], "report": report,
    }
    write_model_card(out.parent / "README.md", out, card)
    (out.with_suffix(".json")).write_text(json.dumps(card, indent=1, default=float) + "\n")
    return card


def _f(v, scale: float = 1.0, digits: int = 3) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v * scale:.{digits}f}"


def write_model_card(path: Path, model_path: Path, c: dict) -> None:
    r = c["report"]
    s = c["seconds"]
    lines = [
        f"# {model_path.name}: the bin picking rotated-box detector",
        "",
        "Produced by (and only by) this command, on the machine described below:",
        "",
        f"    {c['command']}",
        "",
        "## Model",
        f"- Classes (order = `[[objects]]`): {', '.join(c['classes'])}.",
        f"- Input: the ArUco-rectified workspace, {c['grid']['width_px']} × {c['grid']['height_px']} px BGR at "
        f"{c['grid']['m_per_px'] * 1000:g} mm/px (the markers' rectangle plus 24 mm each side, plane z = 0); "
        "output at stride 4: class heatmaps, centre offset, log length/width, (cos 2θ, sin 2θ).",
        f"- {c['parameters']:,} parameters; {c['macs'] / 1e6:.0f} M multiply-accumulates "
        f"({c['flops'] / 1e9:.2f} GFLOPs) per image; ONNX file {c['file_bytes'] / 1e6:.2f} MB (opset 17).",
        "- Architecture: plain convolutions (BN, ReLU), encoder at stride 2-4-8-16 (the last dilated),",
        "  top-down path to stride 4 with lateral additions, one head (`agent/vision/learned/net.py`).",
        "- Run time: onnxruntime, one thread; the boxes are then refined on the image edges "
        "(`agent/vision/learned/refine.py`), which gives the accuracy.",
        "",
        "## Data",
        f"- {c['images']} rendered scenes ({c['parts']} parts) of the scene family "
        "(`agent/vision/camera/scene.py`: 1-8 parts touching or not, any colours, textures, light, noise, blur,",
        "  camera 0.55-0.85 m, tilt up to 20°, any roll), each rectified through the markers found in it.",
        "- Augmentation: flips, channel permutation, grey, inversion, per-channel gain, gamma, noise.",
        f"- Seed {c['seed']}: training scene i is `default_rng({10_000_000 * (c['seed'] + 1)} + i)`, held-out scene j "
        f"`default_rng({10_000_000 * (c['seed'] + 1) + 5_000_000} + j)`.",
        f"- {c['steps']} steps of batch 16 (at most {c['epochs']} epochs"
        + (f", within a budget of {c['budget_min']:g} min" if c.get("budget_min") else "")
        + "), AdamW, one-cycle learning rate up to 3e-3; loss per epoch: "
        + ", ".join(f"{v:.3f}" for v in c["losses"]) + ".",
        "",
        "## Wall time on this machine",
        f"- {c['machine']['cpu']}, {c['machine']['cpus']} CPUs (shared with other jobs while it ran), torch "
        f"{c['machine']['torch']} on {c['machine']['torch_threads']} threads, Python {c['machine']['python']}.",
        f"- Rendering {s['render']:.0f} s, training {s['train']:.0f} s, held-out evaluation {s['eval']:.0f} s; "
        f"total {s['total']:.0f} s ({s['total'] / 60:.1f} min).",
        "",
        f"## Held-out metrics ({r['images']} scenes, {r['objects']} parts; min score {EVAL_MIN_SCORE})",
        "Rotated IoU of the footprints in the workspace plane (circles for pucks), DOTA all-point AP "
        "(`agent/vision/metrics.py`), the exported model through the whole learned detector.",
        "",
        "| class | parts | AP@0.5 | AP@0.75 | AP@0.5:0.95 | VOC11 AP@0.5 |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, k in r["classes"].items():
        lines.append(f"| {name} | {k['objects']} | {_f(k['ap50'])} | {_f(k['ap75'])} | {_f(k['ap50_95'])} | {_f(k['voc11_ap50'])} |")
    m = r["mean"]
    lines.append(f"| **mean** | {r['objects']} | {_f(m['ap50'])} | {_f(m['ap75'])} | {_f(m['ap50_95'])} | {_f(m['voc11_ap50'])} |")
    pe, oe = r["position_err_m"], r["orientation_err_rad"]
    lines += [
        "",
        f"- Position error (x-y, true positives at IoU ≥ 0.5, n = {pe['n']}): mean {_f(pe['mean'], 1000)} mm, "
        f"max {_f(pe['max'], 1000)} mm.",
        f"- Orientation error asin(|sin Δθ|) (rods and bars, n = {oe['n']}): mean {_f(oe['mean'], 180 / math.pi)}°, "
        f"max {_f(oe['max'], 180 / math.pi)}°.",
        f"- Found {r['found']}, missed {r['missed']}, false {r['false']} (duplicates {r['duplicates']}), "
        f"class confusions {r['confused']}.",
        f"- Learned detector per held-out frame (markers to poses), p50 {c['detector_ms_p50']:.1f} ms here; "
        "`pickcell bench vision --config config/bin.example.toml` measures it against the HSV baseline.",
        "",
        "Check on other scenes: `pickcell eval --mode workspace --config config/bin.example.toml --synthetic 100 --seed 7`.",
        "",
    ]
    path.write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {model_path} and {path}", file=sys.stderr)
