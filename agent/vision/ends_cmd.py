"""`pickcell train ends --config PATH --out models/bin-ends.onnx [--images N] [--epochs E] [--seed S]`.

Renders its own scenes, cuts end crops around perturbed true poses of the long parts
(`agent.vision.learned.ends_train`), trains the end-check network with a progress bar on stderr,
exports it to ONNX (classes and crop geometry in the metadata), evaluates the exported file under
onnxruntime on held-out renders, and writes its model card (`<out>.md`) and figures (`<out>.json`).
Needs the `[train]` extra (torch, onnx).

Seeds: training scene i is `default_rng([20_000_000 + S, i])`, held-out scene j
`default_rng([20_500_000 + S, j])`: apart from `pickcell eval --synthetic` and `pickcell synth`
(`[S, i]` with the small seeds users pass) and from the detector's training (single-integer seeds).
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from schemas.errors import ConfigError, PickcellError

TRAIN_SEED_BASE = 20_000_000
HELD_OUT_SEED_BASE = 20_500_000


def run_train_ends(config: Path | None, out: Path, images: int = 2400, epochs: int = 15, seed: int = 0,
                   eval_images: int = 300, workers: int = 2, threads: int = 2) -> dict:
    try:
        import torch
    except ImportError:
        raise PickcellError("training needs torch: pip install -e '.[train]' (torch==2.13.0, onnx)") from None
    from agent.vision.learned.ends import ACROSS_SAMPLES, ALONG_SAMPLES, EndsModel, long_classes
    from agent.vision.learned.ends_train import (
        end_samples,
        export_ends_onnx,
        train_ends,
    )
    from agent.vision.learned.net import count_macs
    from agent.vision.learned.train import ProgressBar
    from agent.vision.train_cmd import _cpu_name
    from schemas.config import load_config

    if config is None:
        raise ConfigError("--config is required (the cell whose long [[objects]] are the classes)")
    cfg = load_config(config)
    classes = long_classes(cfg)
    if not classes:
        raise ConfigError(f"{config}: no long [[objects]] (rods, or boxes 1.5 times as long as wide): nothing to check")
    if images < 1 or epochs < 1 or eval_images < 1:
        raise PickcellError("--images, --epochs and --eval-images must be >= 1")
    if out.suffix != ".onnx":
        raise PickcellError(f"--out must name an .onnx file, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(threads)
    t_all = time.monotonic()

    bar = ProgressBar(images, "rendering")
    t0 = time.monotonic()
    crops, targets, labels = end_samples(cfg, TRAIN_SEED_BASE + seed, images, workers, progress=bar.update)
    bar.close()
    t_render = time.monotonic() - t0
    if len(crops) == 0:
        raise PickcellError(f"the {images} training scenes hold no long part in full view: render more (--images)")
    res = train_ends(crops, targets, labels, epochs, seed, progress=lambda label, total: ProgressBar(total, label))
    n_train = len(crops)
    del crops
    export_ends_onnx(res.model, out, cfg, extra={"seed": seed, "images": images, "epochs": epochs})

    # ---- held-out crops through the exported file (onnxruntime, one thread: as the detector runs it)
    bar = ProgressBar(eval_images, "held out")
    t0 = time.monotonic()
    hc, ht, hl = end_samples(cfg, HELD_OUT_SEED_BASE + seed, eval_images, workers, progress=bar.update)
    bar.close()
    model = EndsModel.load(out, cfg)
    pred = np.concatenate([model.predict(hc[hl == k], k) if np.any(hl == k) else np.zeros((0, 2))
                           for k in range(len(classes))])
    truth = np.concatenate([ht[hl == k] for k in range(len(classes))])
    order = np.concatenate([np.full(int((hl == k).sum()), k) for k in range(len(classes))])
    err_mm = np.abs(pred - truth) * 1e3
    t1 = time.perf_counter()
    reps = 50
    two = np.zeros((2, ACROSS_SAMPLES, ALONG_SAMPLES, 3), np.uint8)
    for _ in range(reps):
        model.predict(two, 0)
    call_ms = 1e3 * (time.perf_counter() - t1) / reps
    t_eval = time.monotonic() - t0

    def stats(e: np.ndarray) -> dict:
        if len(e) == 0:  # no long part in full view in the held-out scenes
            return {"mean": None, "p99": None, "max": None}
        return {"mean": float(e.mean()), "p99": float(np.percentile(e, 99)), "max": float(e.max())}

    per_class = {name: {"crops": int((order == k).sum()), "along_mm": stats(err_mm[order == k, 0]),
                        "across_mm": stats(err_mm[order == k, 1])} for k, name in enumerate(classes)}
    card = {
        "command": f"pickcell train ends --config {config} --out {out} --images {images} --epochs {epochs} "
                   f"--seed {seed} --eval-images {eval_images}",
        "classes": classes, "images": images, "crops": n_train, "epochs": epochs, "seed": seed,
        "eval_images": eval_images, "eval_crops": int(len(hc)),
        "parameters": int(sum(p.numel() for p in res.model.parameters())), "macs_per_crop": count_macs(res.model, ACROSS_SAMPLES, ALONG_SAMPLES, channels=4),
        "file_bytes": out.stat().st_size, "two_crops_ms": call_ms,
        "seconds": {"render": t_render, "train": res.seconds, "eval": t_eval, "total": time.monotonic() - t_all},
        "losses": res.losses, "held_out": {"along_mm": stats(err_mm[:, 0]), "across_mm": stats(err_mm[:, 1]),
                                           "per_class": per_class},
        "machine": {"cpu": _cpu_name(), "cpus": os.cpu_count(), "torch_threads": threads, "torch": torch.__version__,
                    "python": platform.python_version()},
    }
    write_ends_card(out.with_suffix(".md"), out, card)
    out.with_suffix(".json").write_text(json.dumps(card, indent=1, default=float) + "\n")
    return card


def write_ends_card(path: Path, model_path: Path, c: dict) -> None:
    s = c["seconds"]
    h = c["held_out"]
    lines = [
        f"# {model_path.name}: the end check of the learned detector",
        "",
        "Checks where each long part's edge measurement ends and where its axis runs (`agent/vision/learned/ends.py`),",
        "and has it measured again where they disagree. Made by this command, on this machine:",
        "",
        "```",
        c["command"],
        "```",
        "",
        f"- Data: {c['images']} rendered scenes of the family, {c['crops']} end crops of the classes {c['classes']}",
        "  (two measurements drawn off each part's true pose: turned up to 1.5°, moved across up to 7 mm, each end",
        "  along up to 13 mm); crops 48 × 80 samples, 0.5 mm along the axis, on the plane of a rod's axis or a bar's top.",
        f"- Seed {c['seed']}; {c['epochs']} epochs; wall time {s['total']:.0f} s "
        f"(rendering {s['render']:.0f} s, training {s['train']:.0f} s, held-out {s['eval']:.0f} s) on "
        f"{c['machine']['cpu']}, {c['machine']['torch_threads']} torch threads, torch {c['machine']['torch']}.",
        f"- Network: 5 convolutions and 2 linear layers, {c['parameters']:,} parameters, "
        f"{c['macs_per_crop'] / 1e6:.1f} M multiply-adds per crop; ONNX file {c['file_bytes']:,} bytes;",
        f"  one part (two crops) {c['two_crops_ms']:.2f} ms under onnxruntime, one thread.",
        "",
        f"Held out ({c['eval_images']} other scenes, {c['eval_crops']} crops, the exported file): error of the predicted",
        "end (along) and axis (across), mm:",
        "",
        "| class | crops | along mean | along p99 | along max | across mean | across p99 | across max |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    def row(name: str, n: int, a: dict, b: dict) -> str:
        cells = [_mm(a[k]) for k in ("mean", "p99", "max")] + [_mm(b[k]) for k in ("mean", "p99", "max")]
        return f"| {name} | {n} | " + " | ".join(cells) + " |"

    for name, r in h["per_class"].items():
        lines.append(row(name, r["crops"], r["along_mm"], r["across_mm"]))
    lines += [row("all", c["eval_crops"], h["along_mm"], h["across_mm"]), ""]
    path.write_text("\n".join(lines))


def _mm(v: float | None) -> str:
    return "–" if v is None else f"{v:.2f}"
