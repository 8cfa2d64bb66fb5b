"""Per-stage time of AnyOKP's detect() per 512x512 frame: backbone runtimes, stages, cost per support view.

python bench/perception_speed.py [--device cpu|cuda] [--repeats N] [--views 1,3,5,8]

One run, one real-photo query (tests/photo_scenes.py), effnet_lite0 with its packaged ImageNet weights:
1. the backbone under each installed runtime (torch, onnxruntime, openvino): median ms and the worst per-pixel
   cosine to torch's features;
2. every stage of detect() (letterbox, backbone, objectness, BPP, NMS, edges, grouping, drawing), the default
   path against today's path (torch backbone, view 0 searched whole, BPP by tensor passes) in the same run;
3. whole detect() for 1, 3, 5 and 8 support views (rotated views until real ones exist), both paths, interleaved
   frame by frame so that load from other processes hits both alike; then the final line
   `detect_ms views=1 <ms> views=3 <ms> views=5 <ms> views=8 <ms>` (the default path's medians).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a checkout without `pip install -e .`

import anyokp  # noqa: E402,F401  (before torch: it sets torch's OpenMP wait policy, see anyokp/__init__.py)
import numpy as np  # noqa: E402
import timm  # noqa: E402,F401  (before anything that may open an EGL context, see tests/conftest.py)
import torch  # noqa: E402

#: Support views per count: in-plane rotations of the one support image (the cost per view is that of a real view).
ROTATIONS = {1: (0.0,), 3: (0.0, -45.0, 45.0), 5: (0.0, -30.0, 30.0, -60.0, 60.0),
             8: (0.0, -30.0, 30.0, -60.0, 60.0, -90.0, 90.0, 180.0)}
STAGES = ("letterbox", "backbone", "objectness", "bpp", "nms", "edges", "grouping", "drawing", "total")


def scene(size: int = 512):
    """A real-photo support and query (tests/photo_scenes.py), the query resized to size x size."""
    import cv2
    from photo_scenes import NAMES, query_scene, support_scene

    s, kps = support_scene()
    q, _ = query_scene(0)
    return s, kps, NAMES, cv2.resize(q, (size, size))


@contextlib.contextmanager
def todays_bpp():
    """The best-prototype search as it was before the fused CPU kernel: tensor passes over the whole Gram."""
    from anyokp import bpp_cpu

    saved, bpp_cpu.numba = bpp_cpu.numba, None
    try:
        yield
    finally:
        bpp_cpu.numba = saved


def whole_first_view(protos):
    """The same prototypes with view 0 searched whole, as learn() did before every view was cropped."""
    boxes = protos.support_boxes.clone()
    boxes[0] = torch.tensor([0, protos.support_features.shape[-2], 0, protos.support_features.shape[-1]])
    return dataclasses.replace(protos, support_boxes=boxes)


def same_detection(a, b) -> bool:
    """The same candidates (identity, position within 1e-4 px, score within 1e-4) and instances (keypoints)."""
    return (a.candidates.shape == b.candidates.shape and np.allclose(a.candidates, b.candidates, rtol=0, atol=1e-4)
            and [sorted(i.keypoints) for i in a.instances] == [sorted(i.keypoints) for i in b.instances])


def timed_detect(okp, protos, q, draw: bool) -> dict[str, float]:
    """One detect() (and the drawing when asked): its stage times in ms."""
    from anyokp.viz import draw_detection

    c0 = time.process_time()
    det = okp.detect(q, protos)
    t = {k: v * 1e3 for k, v in det.timings.items()}
    t["cpu"] = (time.process_time() - c0) * 1e3  # all threads of this process: robust to load from others
    if draw:
        t0 = time.perf_counter()
        draw_detection(q, det)
        t["drawing"] = (time.perf_counter() - t0) * 1e3
    return t


def interleaved(paths: list[tuple], q, repeats: int, draw: bool = False) -> list[dict[str, float]]:
    """Median stage ms of each (okp, protos, is_today) path, runs alternating path by path (one warm-up each)."""
    runs: list[list[dict]] = [[] for _ in paths]
    for okp, protos, today in paths:
        with todays_bpp() if today else contextlib.nullcontext():
            timed_detect(okp, protos, q, draw)
    for _ in range(repeats):
        for i, (okp, protos, today) in enumerate(paths):
            with todays_bpp() if today else contextlib.nullcontext():
                runs[i].append(timed_detect(okp, protos, q, draw))
    return [{k: statistics.median(r[k] for r in rs) for k in rs[0]} for rs in runs]


def backbone_table(dev: torch.device, q, repeats: int) -> None:
    from anyokp import AnyOKP
    from anyokp.runtimes import installed_runtimes, min_cosine

    print("\n### Backbone runtimes, effnet_lite0, 512x512 (median ms)\n")
    print("| runtime | backbone ms | vs torch | worst per-pixel 1 - cosine to torch |")
    print("|---|---:|---:|---:|")
    names = ["torch"] + ([r for r in installed_runtimes() if r != "torch"] if dev.type == "cpu" else [])
    models = {r: AnyOKP(backbone="effnet_lite0", device=dev, runtime=r) for r in names}
    x = torch.from_numpy(q).permute(2, 0, 1)[None].float().div(255.0).to(dev)
    ref = models["torch"].backbone.extract(x)
    times = {r: [] for r in names}
    for r in names:
        models[r].backbone.extract(x)  # warm-up
    for _ in range(repeats):
        for r in names:  # interleaved: the same load for every runtime
            t0 = time.perf_counter()
            models[r].backbone.extract(x)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            times[r].append((time.perf_counter() - t0) * 1e3)
    t_torch = statistics.median(times["torch"])
    for r in names:
        cos = min_cosine(ref.cpu(), models[r].backbone.extract(x).cpu())
        t = statistics.median(times[r])
        print(f"| {r} | {t:.1f} | {t_torch / t:.2f}x | {1 - cos:.1e} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--repeats", type=int, default=7, help="timed detect() calls per setting (after one warm-up)")
    ap.add_argument("--views", default="1,3,5,8", help="support-view counts to time (of 1, 3, 5, 8)")
    args = ap.parse_args(argv)
    counts = [int(v) for v in args.views.split(",")]
    if any(c not in ROTATIONS for c in counts) or args.repeats < 1:
        print(f"error: --views takes counts from {sorted(ROTATIONS)} and --repeats at least 1", file=sys.stderr)
        return 2

    from anyokp import AnyOKP

    s, kps, names, q = scene()
    dev = torch.device(args.device)
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    gpu = torch.cuda.get_device_name(dev) if dev.type == "cuda" else None
    load0 = os.getloadavg()
    print(f"machine: {os.cpu_count()} CPU cores ({cpu}), torch {torch.__version__}, threads {torch.get_num_threads()}"
          + (f", GPU {gpu}" if gpu else "") + f", device {dev}; load average {load0[0]:.1f} at the start")

    backbone_table(dev, q, args.repeats)

    fast = AnyOKP(backbone="effnet_lite0", device=dev)
    today = AnyOKP(backbone="effnet_lite0", device=dev, runtime="torch")
    protos = {c: AnyOKP(backbone="effnet_lite0", device=dev, rotations=ROTATIONS[c]).learn(s, kps, names)
              for c in sorted(set(counts) | {1})}
    old = {c: whole_first_view(p) for c, p in protos.items()}
    a, b = fast.detect(q, protos[1]), today.detect(q, old[1])
    same = (a.candidates.shape == b.candidates.shape, len(a.instances) == len(b.instances))
    # the fused CPU search against the tensor-pass BPP on the same views and features: the same answer
    with todays_bpp():
        a_t = {c: fast.detect(q, protos[c]) for c in protos}
    same_bpp = all(same_detection(fast.detect(q, protos[c]), a_t[c]) for c in protos)

    print(f"\n### Stages of detect(), one support view (median of {args.repeats}, ms)\n")
    new_t, old_t = interleaved([(fast, protos[1], False), (today, old[1], True)], q, args.repeats, draw=True)
    box0 = protos[1].support_boxes[0].tolist()
    crop = "view cropped" if box0 != [0, 64, 0, 64] else "view whole"
    print(f"| stage | default ({fast.backbone.runtime}, fused BPP, {crop}) | today's path (torch, BPP tensor "
          f"passes, view whole) | ratio |")
    print("|---|---:|---:|---:|")
    for k in STAGES + ("cpu",):
        print(f"| {k} | {new_t.get(k, 0):.1f} | {old_t.get(k, 0):.1f} | {old_t.get(k, 0) / max(new_t.get(k, 0), 1e-9):.1f}x |")
    print(f"\nsame number of candidates / instances as today's path: {same[0]} / {same[1]} "
          f"({len(a.candidates)} candidates, {len(a.instances)} instances); box of view 0: "
          f"{protos[1].support_boxes[0].tolist()}")
    print(f"default path, fused BPP against the tensor-pass BPP on the same views ({', '.join(map(str, protos))} "
          f"views): same candidates and instances: {same_bpp}")

    print(f"\n### Whole detect() per support-view count (rotated views; median of {args.repeats}, ms)\n")
    print("| views | rotations (deg) | searched support cells | default ms | BPP ms | today's path ms | ratio | "
          "CPU ms default / today |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    from anyokp.matching import searched_rect

    medians = {}
    for c in counts:
        n, o = interleaved([(fast, protos[c], False), (today, old[c], True)], q, args.repeats)
        medians[c] = n["total"]
        cells = sum((y1 - y0) * (x1 - x0) for y0, y1, x0, x1 in
                    (searched_rect(tuple(bx), 64, 64) for bx in protos[c].support_boxes.tolist()))
        print(f"| {c} | {', '.join(f'{r:g}' for r in ROTATIONS[c])} | {cells} | {n['total']:.0f} | {n['bpp']:.0f} | "
              f"{o['total']:.0f} | {o['total'] / n['total']:.1f}x | {n['cpu']:.0f} / {o['cpu']:.0f} |")
    load1 = os.getloadavg()
    print(f"\nload average {load1[0]:.1f} at the end (other processes share the {os.cpu_count()} cores)")
    print("detect_ms " + " ".join(f"views={c} {medians[c]:.0f}" for c in counts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
