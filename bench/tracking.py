"""Tracking on moving sim sequences (`sim_scenes.sequences`): ID switches, IDF1, MOTA and the tracker's cost per frame.

python bench/tracking.py [--seed 2026] [--objects a,b] [--frames 60] [--instances 2-4] [--rotations 0,-45,45]
                         [--tau-ins X] [--data DIR] [--json-out FILE]

Per object: learn the prototypes from the sequence's support (`effnet_lite0` unless --backbone), detect every
frame once, then score on the same detections: the tracker (anyokp.track, defaults), the tracker without its
constant-velocity prediction (ablation), and no tracker (an instance's ID = its index in the frame's detection,
what `stream` gave before). The tracker is also run on the GT keypoints themselves (perfect detections) to
separate its own errors from the detector's. GT instances count in a frame when at least min_keypoints(N_KP) of
their keypoints are visible. Scores: anyokp.track_metrics (IDF1 of Ristani et al., CLEAR MOTA; a match is a
median keypoint distance under 5 % of the image width over >= 2 shared keypoints).
"""
from __future__ import annotations

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import timm  # noqa: F401  (must load before any MuJoCo EGL context)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyokp.errors import AnyOKPError  # noqa: E402
from anyokp.fileio import atomic_write_json  # noqa: E402
from anyokp.metrics import min_keypoints  # noqa: E402
from anyokp.track import Tracker, TrackerConfig  # noqa: E402
from anyokp.track_metrics import TrackingScores, score_sequence  # noqa: E402
from anyokp.types import Detection, Instance  # noqa: E402

REPORTED_SEED = 2026
DEFAULT_OBJECTS = ["drill", "extinguisher", "hammer", "screwdriver"]


def cached_sequences(seed: int, frames: int, objects: list[str], instances: tuple[int, int], row_gap: float) -> Path:
    """The moving sequences of `seed`, rendered on first use into the benchmark cache."""
    from bench.sim_accuracy import cache_root
    from sim_scenes.sequences import FORMAT_VERSION, ROW_GAP, write_moving_dataset

    env = os.environ.get("ANYOKP_BENCH_CACHE")
    root = Path(env) / "tracking" if env else cache_root().parent / "tracking"
    gap = f"_gap{row_gap:g}" if row_gap != ROW_GAP else ""
    path = root / f"v{FORMAT_VERSION}_seed{seed}_frames{frames}_inst{instances[0]}-{instances[1]}_{'-'.join(sorted(objects))}{gap}"
    if not (path / "dataset.json").is_file():
        root.mkdir(parents=True, exist_ok=True)
        print(f"rendering moving sequences (seed {seed}, {len(objects)} x {frames} frames) into {path}", file=sys.stderr)
        write_moving_dataset(path, seed, sorted(objects), frames, instances, overwrite=path.exists(), row_gap=row_gap)
    return path


def gt_tracks(cat, kept: np.ndarray, n_kp: int, ignored: bool = False) -> list[dict[int, dict[int, tuple[float, float]]]]:
    """Per frame, GT identity -> visible learned keypoints, for instances with enough of them visible (with
    `ignored`: the others that still show 2 or more, which the scoring neither requires nor charges as FP)."""
    from bench.sim_accuracy import remap_gt

    need = min_keypoints(n_kp)
    out = []
    for fr in cat.frames:
        ids = [int(i["instance"]) for i in fr.raw["instances"]]
        out.append({g: kp for g, kp in zip(ids, remap_gt(fr.instances, kept))
                    if (2 <= len(kp) < need if ignored else len(kp) >= need)})
    return out


def track(frames: list[Detection], n_kp: int, config: TrackerConfig | None, coast: int = 0):
    """Tracked instances per frame ({track id: keypoints}, confirmed only; with `coast`, also the lost tracks unseen
    for at most that many frames, at their predictions) and per-update (wall, CPU) times in ms."""
    tr = Tracker(n_kp, config)
    hyp, ms = [], []
    for det in frames:
        t0, c0 = time.perf_counter(), time.thread_time()
        res = tr.update(det)
        ms.append((1000 * (time.perf_counter() - t0), 1000 * (time.thread_time() - c0)))
        h = {t.track_id: t.instance.keypoints for t in res.instances if t.track_id is not None}
        h.update({lt.track_id: lt.keypoints for lt in res.lost if lt.missed <= coast})
        hyp.append(h)
    return hyp, ms


def _inst_json(inst: Instance) -> dict:
    return {"score": inst.score, "keypoints": [[k, u, v] for k, (u, v) in sorted(inst.keypoints.items())]}


def _inst_load(d: dict) -> Instance:
    return Instance({int(k): (float(u), float(v)) for k, u, v in d["keypoints"]}, float(d["score"]))


def _det_json(det: Detection) -> dict:
    """What the tracker reads of a detection: its instances and its candidates (for the track-guided recovery)."""
    return {"instances": [_inst_json(i) for i in det.instances], "candidates": np.round(det.candidates, 3).tolist(),
            "width": int(det.width), "height": int(det.height)}


def _det_load(d: dict, names: list[str]) -> Detection:
    c = np.asarray(d["candidates"], float).reshape(-1, 4)
    return Detection([_inst_load(i) for i in d["instances"]], c, int(d["width"]), int(d["height"]), names, "cached")


def run_object(cat, okp, bar=None, cache: dict | None = None) -> dict:
    """Detect every frame of one sequence (or take them from `cache`), then score each association method on them."""
    from anyokp.imageio import load_rgb
    from bench.sim_accuracy import load_support

    sup = load_support(cat)
    cached = cache is not None and cat.name in cache
    protos = None if cached else okp.learn(sup.rgb, sup.keypoints, sup.names, sup.mask)
    n_kp = len(sup.names)
    width = int(cat.frames[0].raw["width"])
    gt = gt_tracks(cat, sup.kept, n_kp)
    ign = gt_tracks(cat, sup.kept, n_kp, ignored=True)
    dets, det_s = [], []
    if cache is not None and cat.name in cache:
        dets = [_det_load(f, sup.names) for f in cache[cat.name]["frames"]]
        det_s = cache[cat.name]["detect_s"]
        if bar is not None:
            bar.update(len(dets))
    else:
        for fr in cat.frames:
            t0 = time.perf_counter()
            d = okp.detect(load_rgb(fr.image), protos)
            det_s.append(time.perf_counter() - t0)
            dets.append(d)
            if bar is not None:
                bar.update(1)
        if cache is not None:
            cache[cat.name] = {"frames": [_det_json(d) for d in dets], "detect_s": det_s}
    gt_as_det = [Detection([Instance(dict(kp), 1.0) for kp in f.values()], np.zeros((0, 4)), width, 0, sup.names, "gt")
                 for f in gt]
    rows = {}
    for name, frames, cfg, coast in (
            ("tracker", dets, None, 0),
            ("tracker + lost tracks at their prediction for <= 3 frames", dets, None, 3),
            ("tracker, no velocity", dets, TrackerConfig(constant_velocity=False), 0),
            ("tracker, no track-guided recovery", dets, TrackerConfig(recover=False), 0),
            ("tracker on GT keypoints", gt_as_det, None, 0)):
        hyp, ms = track(frames, n_kp, cfg, coast)
        rows[name] = (score_sequence(gt, hyp, width, ignore_frames=ign), ms)
    per_frame = [{i: inst.keypoints for i, inst in enumerate(d.instances)} for d in dets]
    rows["no tracker (detection order)"] = (score_sequence(gt, per_frame, width, ignore_frames=ign), [])
    return {"frames": len(cat.frames), "n_kp": n_kp, "instances": len(cat.frames[0].raw["instances"]),
            "detect_s": float(np.median(det_s)), "rows": rows}


def _fmt(s: TrackingScores, ms: list[tuple[float, float]]) -> str:
    if ms:
        wall, cpu = np.array(ms).T
        t = f"{np.mean(cpu):.2f} / {np.median(wall):.2f} / {np.percentile(wall, 95):.2f}"
    else:
        t = "-"
    return (f"| {s.frames} | {s.gt} | {s.id_switches} | {s.switches_per_100:.2f} | {s.idf1:.3f} | {s.mota:.3f} | "
            f"{s.fp} | {s.fn} | {t} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/tracking.py", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=REPORTED_SEED)
    ap.add_argument("--objects", default=",".join(DEFAULT_OBJECTS))
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--instances", default="2-4")
    ap.add_argument("--data", default=None, help="a folder written by `python -m sim_scenes.sequences` (default: cached)")
    ap.add_argument("--backbone", default="effnet_lite0")
    ap.add_argument("--device", default=None)
    ap.add_argument("--rotations", default=None, help="support views, e.g. 0,-45,45")
    ap.add_argument("--tau-ins", type=float, default=None)
    ap.add_argument("--row-gap", type=float, default=None, help="metres between the rows' footprints (sim_scenes.sequences)")
    ap.add_argument("--detections", default=None, metavar="FILE",
                    help="detections cache: read when it exists (scoring only), else written after detecting")
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args(argv)
    try:
        from anyokp import AnyOKP
        from sim_scenes.dataset import load_dataset, parse_instances

        objects = [o.strip() for o in args.objects.split(",") if o.strip()]
        from sim_scenes.sequences import ROW_GAP

        gap = ROW_GAP if args.row_gap is None else args.row_gap
        data = Path(args.data) if args.data else cached_sequences(args.seed, args.frames, objects,
                                                                  parse_instances(args.instances), gap)
        ds = load_dataset(data)
        kw = {"tau_ins": args.tau_ins} if args.tau_ins is not None else {}
        okp = AnyOKP(args.backbone, device=args.device, **kw)
        if args.rotations:
            from anyokp.views import parse_rotations

            okp.rotations = parse_rotations(args.rotations)
        from tqdm import tqdm

        names = [n for n in ds.categories if n in objects]
        bar = tqdm(total=sum(len(ds.categories[n].frames) for n in names), desc="detect", unit="frame", file=sys.stderr)
        cache, fresh = None, False
        if args.detections:
            cache_path = Path(args.detections)
            fresh = not cache_path.is_file()
            cache = {} if fresh else json.loads(cache_path.read_text())
        res = {n: run_object(ds.categories[n], okp, bar, cache) for n in names}
        bar.close()
        if fresh:
            atomic_write_json(cache_path, cache)
    except AnyOKPError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    head = ("| frames | GT inst. | ID switches | per 100 frames | IDF1 | MOTA | FP | FN | "
            "tracking ms: CPU mean / wall median / wall p95 |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    methods = list(next(iter(res.values()))["rows"])
    print(f"\n{args.backbone}, seed {ds.seed}, {data}")
    for m in methods:
        print(f"\n**{m}**\n\n| object (instances) {head}")
        tot, all_ms = TrackingScores(), []
        for n, r in res.items():
            s, ms = r["rows"][m]
            print(f"| {n} ({r['instances']}) " + _fmt(s, ms))
            tot, all_ms = tot.add(s), all_ms + ms
        idf1 = np.average([r["rows"][m][0].idf1 for r in res.values()], weights=[r["rows"][m][0].gt for r in res.values()])
        line = _fmt(tot, all_ms).split("|")
        line[5] = f" {idf1:.3f} "  # IDF1 per sequence, weighted by GT instances (identities differ per sequence)
        print("| **all** " + "|".join(line))
    print("\ndetect() median s/frame: " + ", ".join(f"{n} {r['detect_s']:.2f}" for n, r in res.items()))
    if args.json_out:
        atomic_write_json(args.json_out, {n: {"instances": r["instances"], "detect_s": r["detect_s"], **{
            m: {"switches": s.id_switches, "per_100": s.switches_per_100, "idf1": s.idf1, "mota": s.mota,
                "fp": s.fp, "fn": s.fn, "gt": s.gt, "ms_cpu_mean": float(np.mean([c for _, c in ms])) if ms else None,
                "ms_wall_median": float(np.median([w for w, _ in ms])) if ms else None} for m, (s, ms) in r["rows"].items()}}
            for n, r in res.items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
