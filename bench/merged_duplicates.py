"""Merged duplicates: output instances holding keypoints of two true instances, with the grouping's layout check off
and on, from one detect per frame.

python bench/merged_duplicates.py --data DIR [--frames N] [--onboarded DIR] [--objects a,b] [--stream-object NAME]
                                  [--tols off,0.4] [--cases N] [--json-out FILE]

Sets: every object of the dataset with its onboarded card (robot.onboard folders in --onboarded, as
bench/view_selection.py), its first N frames, detected with 8 of the card's views searched whole ("8") and with all
of them, 8 selected per frame ("all"), --tau-ins 0.55. Stream: the first N frames of --stream-object's sequence
(default watering_can: cans side by side) with the sim pick's own prototypes (robot.tasks.sim_setup.learn_cached),
all 32 views searched and 8 ranked per frame. Each frame is detected once with the check off; its candidates and
edges are then grouped at every --tols value (anyokp.grouping.group_candidates), so the rows of one data set share
one search. Merged: bench.view_selection.merged_instances (true positives of two GT instances); R_KP / P_KP / R_INS /
P_INS as the other benches (anyokp.metrics, per object then over objects). --cases prints that many merged
instances, each keypoint with the GT instance it belongs to (-1: none), before and after.
"""
from __future__ import annotations

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import timm  # noqa: F401  (before any MuJoCo EGL context)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyokp import AnyOKP, pipeline  # noqa: E402
from anyokp.errors import AnyOKPError  # noqa: E402
from anyokp.fileio import atomic_write_json  # noqa: E402
from anyokp.grouping import group_candidates, view_layouts  # noqa: E402
from anyokp.imageio import load_rgb  # noqa: E402
from anyokp.metrics import SCORES, image_metrics, mean_metrics  # noqa: E402
from bench.sim_accuracy import onboarded_prototypes, remap_gt  # noqa: E402
from bench.view_selection import merged_instances, subset  # noqa: E402


class GroupingInputs:
    """Records what detect() hands the grouping (the check off), to group it again at other settings."""

    def __init__(self) -> None:
        self.last: dict | None = None
        orig = pipeline.group_candidates

        def spy(ident, score, pairs, phi, tau_e, mk, presence=None, xy=None, layouts=None, layout_tol=None):
            self.last = dict(ident=ident, score=score, pairs=pairs, phi=phi, tau_e=tau_e, mk=mk, presence=presence,
                             xy=np.asarray(xy))
            return orig(ident, score, pairs, phi, tau_e, mk, presence)

        pipeline.group_candidates = spy


def owners(inst: dict, gt: list[dict], width: int, radius_frac: float = 0.05) -> dict[int, int]:
    """Each keypoint of a predicted instance: the GT instance whose same keypoint lies nearest within the TP radius
    (-1: none)."""
    out = {}
    for k, uv in inst.items():
        best, who = radius_frac * width, -1
        for g, gi in enumerate(gt):
            if k in gi:
                d = float(np.hypot(uv[0] - gi[k][0], uv[1] - gi[k][1]))
                if d < best:
                    best, who = d, g
        out[k] = who
    return out


def regroup(rec: dict, tol: float | None) -> tuple[list[dict], float]:
    """The instances (identity -> image uv) of one recorded frame grouped with layout_tol=tol, and the grouping ms."""
    t0 = time.perf_counter()
    groups = group_candidates(rec["ident"], rec["score"], rec["pairs"], rec["phi"], rec["tau_e"], rec["mk"],
                              rec["presence"], xy=rec["xy"], layouts=rec["layouts"], layout_tol=tol)
    ms = 1000 * (time.perf_counter() - t0)
    pred = []
    for g in groups:
        sc = 0.5 * (np.mean(rec["score"][g.vertices]) + (np.mean(g.edge_scores) if g.edge_scores else 0.0))
        if sc >= rec["tau_ins"]:
            pred.append({int(rec["ident"][v]): tuple(map(float, rec["uv"][v])) for v in g.vertices})
    return pred, ms


def record(okp: AnyOKP, spy: GroupingInputs, protos, frame, kept: np.ndarray, name: str, mode: str) -> dict:
    """One frame detected once (check off), with what is needed to group it again and score it."""
    q = load_rgb(frame.image)
    det = okp.detect(q, protos)
    rec = dict(spy.last, uv=det.candidates[:, 1:3], gt=remap_gt(frame.instances, kept), W=q.shape[1],
               K=len(kept), cov_max=protos.max_covisible(), tau_ins=okp.tau_ins, cat=name, mode=mode,
               frame=Path(frame.image).name,
               layouts=view_layouts(protos.prototype_index.cpu().numpy(), protos.support_features.shape[-1]))
    return rec


def collect(args) -> list[dict]:
    from sim_scenes.dataset import load_dataset

    ds = load_dataset(Path(args.data))
    spy, recs = GroupingInputs(), []
    if args.onboarded:
        okp = AnyOKP("effnet_lite0", views=8, tau_ins=0.55, layout_tol=None)
        for name in ds.categories:
            if args.objects and name not in args.objects.split(","):
                continue
            cat = ds.categories[name]
            protos, kept = onboarded_prototypes(okp, Path(args.onboarded), cat)
            for n in (8, None):
                sub = protos.select_views(subset(protos.n_views, n))
                for f in cat.frames[:args.frames]:
                    recs.append(record(okp, spy, sub, f, kept, name, f"sets {n or 'all'}"))
                print(f"{name} {n or 'all'}: {len(recs)} frames", file=sys.stderr, flush=True)
    if args.stream_object:
        from robot.tasks.sim_setup import learn_cached

        if args.stream_object not in ds.categories:
            raise AnyOKPError(f"no '{args.stream_object}' sequence in '{args.data}': pick one of {sorted(ds.categories)}")
        okp = AnyOKP("effnet_lite0", views="all", layout_tol=None)
        protos, _ = learn_cached(okp, args.stream_object, log=lambda *a: None)
        cat = ds.categories[args.stream_object]
        kept = np.array([cat.keypoint_names.index(n) for n in protos.names])
        for mode in ("all", 8):
            okp.views = None if mode == "all" else 8
            for f in cat.frames[:args.frames]:
                recs.append(record(okp, spy, protos, f, kept, args.stream_object, f"stream {mode}"))
            print(f"stream {mode}: {len(recs)} frames", file=sys.stderr, flush=True)
    return recs


def score(recs: list[dict], tols: list[float | None], cases: int) -> dict:
    rows, shown = [], []
    for mode in dict.fromkeys(r["mode"] for r in recs):
        for tol in tols:
            per_cat, merged, n_inst, ms = {}, 0, 0, []
            for r in (r for r in recs if r["mode"] == mode):
                pred, t = regroup(r, tol)
                ms.append(t)
                per_cat.setdefault(r["cat"], []).append(image_metrics(pred, r["gt"], r["K"], r["W"],
                                                                      covisible=r["cov_max"]))
                bad = [p for p in pred if merged_instances([p], r["gt"], r["W"])]
                merged, n_inst = merged + len(bad), n_inst + len(pred)
                if tol is None and len(shown) < cases:
                    after, _ = regroup(r, tols[-1])
                    shown += [dict(mode=mode, object=r["cat"], frame=r["frame"],
                                   merged=owners(p, r["gt"], r["W"]),
                                   after=[owners(a, r["gt"], r["W"]) for a in after
                                          if any(a.get(k) == uv for k, uv in p.items())]) for p in bad][:cases - len(shown)]
            m = mean_metrics([mean_metrics(v) for v in per_cat.values()])
            rows.append(dict(mode=mode, tol=tol, frames=len(ms), merged=merged, instances=n_inst,
                             group_ms_median=float(np.median(ms)), **{k: float(m[k]) for k in SCORES}))
    return {"rows": rows, "cases": shown}


def format_table(out: dict) -> str:
    lines = ["| data | views | layout check | frames | R_KP | P_KP | R_INS | P_INS | merged / instances | group ms median |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in out["rows"]:
        data, views = r["mode"].split(" ", 1)
        lines.append(f"| {data} | {views} | {'off' if r['tol'] is None else r['tol']} | {r['frames']} | "
                     + " | ".join(f"{r[k]:.3f}" for k in SCORES)
                     + f" | {r['merged']} / {r['instances']} | {r['group_ms_median']:.1f} |")
    for c in out["cases"]:
        lines.append(f"merged: {c['mode']} {c['object']} {c['frame']}: keypoint -> GT instance {c['merged']}; "
                     f"after: {c['after']}")
    return "\n".join(lines)


def _tols(text: str) -> list[float | None]:
    try:
        return [None if t.strip() == "off" else float(t) for t in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--tols takes 'off' or numbers, comma-separated, not '{text}'") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="dataset folder from `python -m sim_scenes.dataset`")
    ap.add_argument("--frames", type=int, default=5, help="first N frames of each sequence (default 5)")
    ap.add_argument("--onboarded", default=None, metavar="DIR", help="robot.onboard folders per object: the sets rows")
    ap.add_argument("--objects", default=None, help="comma-separated objects of the sets rows (default: all)")
    ap.add_argument("--stream-object", default=None, help="the stream rows' sequence (the sim pick's prototypes)")
    ap.add_argument("--tols", type=_tols, default=[None, 0.4], help="layout_tol values, 'off' for none (default off,0.4)")
    ap.add_argument("--cases", type=int, default=6, help="merged instances to print (default 6)")
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args(argv)
    if not args.onboarded and not args.stream_object:
        print("error: nothing to measure: give --onboarded DIR and/or --stream-object NAME", file=sys.stderr)
        return 2
    if not (Path(args.data) / "dataset.json").is_file():
        print(f"error: no dataset in '{args.data}': make one with `python -m sim_scenes.dataset --out DIR`",
              file=sys.stderr)
        return 2
    t0 = time.time()
    try:
        out = score(collect(args), args.tols, args.cases)
    except AnyOKPError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out.update(data=str(args.data), frames=args.frames, machine=f"{platform.processor() or platform.machine()}, "
               f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}", minutes=(time.time() - t0) / 60)
    print(format_table(out))
    if args.json_out:
        atomic_write_json(args.json_out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
