"""Per-stage time of AnyOKP on 64x64 maps, reference (17 D concatenation) vs fast path, and whole detect().

python bench/perception_speed.py [--backbone B] [--device cpu|cuda] [--repeats N]
Prints Markdown tables: stage medians for both paths and their ratio (same run, same inputs), whole detect()
per 512x512 frame for effnet_lite0 (one support view and the recommended rotated views) and dino_vitb8 (random
weights: timing only), and peak memory.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a checkout without `pip install -e .`


def peak_rss_reset() -> None:
    """Reset the process's peak-RSS mark (Linux); no-op elsewhere."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def peak_rss_mb() -> float:
    """Peak resident memory since the last reset, in MiB (Linux VmHWM)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def rss_mb() -> float:
    """Current resident memory in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def scene(size: int = 512):
    """A real-photo support and query (tests/photo_scenes.py), the query resized to size x size."""
    import cv2
    from photo_scenes import NAMES, query_scene, support_scene

    s, kps = support_scene()
    q, _ = query_scene(0)
    return s, kps, NAMES, cv2.resize(q, (size, size))


def stage_medians(okp, protos, q, repeats: int) -> tuple[dict[str, float], float]:
    """Median seconds per stage over `repeats` detect() calls (after one warm-up), and the peak-RSS increase over all of them."""
    base = rss_mb()
    peak_rss_reset()
    okp.detect(q, protos)  # warm-up, counted in the peak: it allocates the reused Gram workspace
    runs = []
    for _ in range(repeats):
        runs.append(okp.detect(q, protos).timings)
    peak = peak_rss_mb() - base
    return {k: statistics.median(r[k] for r in runs) for k in runs[0]}, peak


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbone", default="dino_vitb8", help="backbone for the stage table (random weights unless local ones exist)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)

    from anyokp import AnyOKP

    s, kps, names, q = scene()
    dev = torch.device(args.device)
    cpu = platform.processor() or platform.machine()
    gpu = torch.cuda.get_device_name(dev) if dev.type == "cuda" else None
    print(f"machine: {os.cpu_count()} CPU cores ({cpu}), torch {torch.__version__}, threads {torch.get_num_threads()}"
          + (f", GPU {gpu}" if gpu else "") + f", device {dev}")
    weights = None if args.backbone == "effnet_lite0" else "random"
    fast = AnyOKP(backbone=args.backbone, device=dev, weights=weights)
    ref = AnyOKP(backbone=args.backbone, device=dev, weights=weights, fast=False)
    protos = fast.learn(s, kps, names)
    D = fast.backbone.feature_dim
    tf, pf = stage_medians(fast, protos, q, args.repeats)
    tr, pr = stage_medians(ref, protos, q, max(2, args.repeats // 2))

    a, b = fast.detect(q, protos), ref.detect(q, protos)
    same_cands = a.candidates.shape == b.candidates.shape and np.allclose(a.candidates, b.candidates, atol=1e-3)
    from anyokp.matching import best_prototypes, best_prototypes_reference

    z, _, _ = fast.features(q)
    with torch.inference_mode():
        i1, _ = best_prototypes(protos.support_features, z, True, protos.support_sq_norms, protos.support_boxes)
        i2, _ = best_prototypes_reference(protos.support_features, z, True, protos.support_boxes)
    agree = (i1 == i2).float().mean().item()

    print(f"\n### Stages, {args.backbone} (D = {D}), 64x64 maps, 512x512 frame, median of {args.repeats} (ms)\n")
    print("| stage | reference (17 D concat) | fast | ratio |")
    print("|---|---:|---:|---:|")
    for k, label in [("backbone", "backbone"), ("objectness", "objectness"), ("bpp", "binning + BPP"),
                     ("nms", "NMS"), ("grouping", "grouping"), ("total", "total")]:
        r, f = tr[k] * 1e3, tf[k] * 1e3
        print(f"| {label} | {r:.1f} | {f:.1f} | {r / max(f, 1e-9):.1f}x |")
    print(f"\nbest-prototype indices identical: {agree * 100:.3f} % of query pixels; same candidates: {same_cands}")
    print(f"peak RSS increase during detect(): reference {pr:.0f} MiB, fast {pf:.0f} MiB")

    print("\n### Whole detect() per 512x512 frame (median ms; peak RSS increase MiB)\n")
    from anyokp.views import RECOMMENDED_ROTATIONS

    print("| backbone | weights | D | support views | detect ms | peak MiB |")
    print("|---|---|---:|---|---:|---:|")
    for name, rotations in (("effnet_lite0", (0.0,)), ("effnet_lite0", RECOMMENDED_ROTATIONS), ("dino_vitb8", (0.0,))):
        w = None if name == "effnet_lite0" else "random"
        same = name == args.backbone and len(rotations) == 1
        okp = fast if same else AnyOKP(backbone=name, device=dev, weights=w, rotations=rotations)
        pr_ = protos if same else okp.learn(s, kps, names)
        t, peak = stage_medians(okp, pr_, q, args.repeats)
        views = ", ".join(f"{a:g}" for a in rotations) + " deg"
        print(f"| {name} | {'ImageNet (packaged)' if w is None else 'random (timing only)'} | {okp.backbone.feature_dim} | "
              f"{views} | {t['total'] * 1e3:.0f} | {peak:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
