"""View selection on onboarded prototypes: detect() time and the four metrics, full search against selected views.

python bench/view_selection.py --onboarded DIR [--data DIR | --seed S] [--frames N] [--objects a,b] [--sets 1,8,64,all]
                               [--k 8] [--recall-k 1,2,4,8,16,32] [--tau-ins 0.55] [--layout-tol off|0.4]
                               [--json-out FILE] [--no-full]
python bench/view_selection.py --stream OBJECT [--data DIR | --seed S] [--frames N] [--stream-views all,8/rank,8,4]

DIR holds robot.onboard folders per object (bench/onboarding.py --out DIR). For each set size n (1, 8, 64 or all
of a card's support views; n views evenly spaced over the card's, view 0 first) every frame is detected with the
full search over those views (`views="all"`) and with the k views anyokp.view_select ranks first (`views=k`). The
backbone runs once per frame; each row's ms is its detect() time plus that frame's backbone + objectness time
(the medians over all frames); CPU ms is the process CPU time of the same (`time.process_time`, every thread: on
a shared machine it moves less with the load than the wall time). The ranking recall is how often the full search's best view of a grouped keypoint
(the candidates kept in instances) is among the top k ranked views ("selected": among the views searched with k,
the top k and each identity's own). Merged instances (an output instance whose
keypoints are true positives of two GT instances) are counted per row. "recheck" is the selected search's check of
its candidates against every view's prototypes of the other identities (anyokp.view_select.own_identity). --layout-tol off runs without the
grouping's layout check (anyokp.grouping.layout_consistent_split; on by default, as in AnyOKP()).

--stream OBJECT: `anyokp stream --track` (anyokp.stream.run_stream) on a 640x480 MP4 of the dataset's OBJECT
sequence with the sim pick's own prototypes (robot.tasks.sim_setup.learn_cached: the support and side views, each
turned by SURVEY_ROTATIONS), every frame processed in order, each of --stream-views (`--views all`, k = 8 ranked on
every frame without the track's prior views "8/rank", 8 and 4 with it), alternated 3 times in one run: fps (frames
processed / wall time), latency (grab to detection) median and p95, the views searched per frame, the four
metrics of the frames' detections against the dataset's truth and the merged instances, the process CPU time per
frame (every thread), and a second table of detect()'s stages per frame (medians). A "/pad" label (e.g. "8/pad")
also searches the letterbox padding's query cells (anyokp.pipeline.SEARCH_PADDING); "/main" that, and builds the
support blocks afresh every frame (anyokp.matching.BlockCache off): the search as it was before 2026-12-24's pass.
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

from anyokp import AnyOKP  # noqa: E402
from anyokp.errors import AnyOKPError  # noqa: E402
from anyokp.fileio import atomic_write_json  # noqa: E402
from anyokp.grouping import LAYOUT_TOL  # noqa: E402
from anyokp.imageio import load_rgb  # noqa: E402
from anyokp.metrics import SCORES, image_metrics, mean_metrics  # noqa: E402
from anyokp.view_select import DEFAULT_VIEWS, select_views, view_votes  # noqa: E402
from bench.sim_accuracy import REPORTED_SEED, cached_dataset, onboarded_prototypes, remap_gt  # noqa: E402


def subset(n_views: int, n: int | None) -> list[int]:
    """n of n_views indices evenly spaced, view 0 first (None or n >= n_views: all)."""
    if n is None or n >= n_views:
        return list(range(n_views))
    return sorted({int(round(x)) for x in np.linspace(0, n_views - 1, n)})


def merged_instances(pred: list[dict], gt: list[dict], width: int, radius_frac: float = 0.05) -> int:
    """Predicted instances holding true-positive keypoints (same identity, within the TP radius) of two or more GT
    instances, each GT keypoint counted for the nearest of its instance's matches."""
    r = radius_frac * width
    n = 0
    for inst in pred:
        owners = set()
        for k, uv in inst.items():
            best, who = r, None
            for g, gi in enumerate(gt):
                if k in gi:
                    d = float(np.hypot(uv[0] - gi[k][0], uv[1] - gi[k][1]))
                    if d < best:
                        best, who = d, g
            if who is not None:
                owners.add(who)
        n += len(owners) >= 2
    return n


class FeatureMemo:
    """One frame's backbone features shared by every detect() on it; the time it took, kept."""

    def __init__(self, okp: AnyOKP) -> None:
        self.key, self.value, self.seconds, self.cpu_seconds = None, None, 0.0, 0.0
        compute = okp._features

        def features(rgb, timings=None, with_coarse=False):
            key = (rgb.ctypes.data, rgb.shape, with_coarse)
            if key != self.key:
                t0, c0 = time.perf_counter(), time.process_time()
                self.value = compute(rgb, timings, with_coarse=with_coarse)
                self.seconds, self.key = time.perf_counter() - t0, key
                self.cpu_seconds = time.process_time() - c0
            elif timings is not None:
                timings.update(letterbox=0.0, backbone=0.0, objectness=0.0)
            return self.value

        okp._features = features


def run(args) -> dict:
    from sim_scenes.dataset import load_dataset

    data = Path(args.data) if args.data else cached_dataset(args.seed, args.frames, None)
    ds = load_dataset(data)
    objects = [o for o in ds.categories if not args.objects or o in args.objects.split(",")]
    sets = [None if s.strip() == "all" else int(s) for s in args.sets.split(",")]
    recall_k = [int(s) for s in args.recall_k.split(",")]
    okp = AnyOKP("effnet_lite0", tau_ins=args.tau_ins, views="all", layout_tol=args.layout_tol)
    memo = FeatureMemo(okp)
    modes = (["full"] if not args.no_full else []) + ["selected"]
    rows: dict = {}
    recall: dict = {k: [0, 0] for k in recall_k}
    recall["selected"] = [0, 0]  # in the set select_views searches (the top k and the identities' own views)
    for name in objects:
        cat = ds.categories[name]
        protos, kept = onboarded_prototypes(okp, Path(args.onboarded), cat)
        for n in sets:
            sub = protos.select_views(subset(protos.n_views, n))
            label = "all" if n is None else str(n)
            for mode in modes:
                rows.setdefault((label, mode), {"per_cat": {}, "ms": [], "merged": 0, "instances": 0, "stages": [],
                                                "searched": []})
                rows[(label, mode)]["per_cat"][name] = []
            for f, frame in enumerate(cat.frames[:args.frames]):
                q = load_rgb(frame.image)
                W = q.shape[1]
                gt = remap_gt(frame.instances, kept)
                for mode in modes:
                    okp.views = None if mode == "full" else args.k
                    c0 = time.process_time()
                    det = okp.detect(q, sub)
                    cpu = time.process_time() - c0
                    r = rows[(label, mode)]
                    r["ms"].append(1000 * (det.timings["total"] + memo.seconds))
                    r.setdefault("cpu_ms", []).append(1000 * (cpu + memo.cpu_seconds))
                    r["stages"].append({k: 1000 * v for k, v in det.timings.items() if k not in ("letterbox", "backbone",
                                                                                                 "objectness", "total")})
                    r["stages"][-1]["features"] = 1000 * memo.seconds
                    r["searched"].append(sub.n_views if det.views is None else len(det.views))
                    pred = [i.keypoints for i in det.instances]
                    r["per_cat"][name].append(image_metrics(pred, gt, len(kept), W, covisible=protos.max_covisible()))
                    r["merged"] += merged_instances(pred, gt, W)
                    r["instances"] += len(pred)
                    if mode == "full" and n is None and det.candidate_views is not None:
                        _ranking_recall(okp, memo, q, sub, det, recall, args.k)
                print(f"{name} views {label} frame {f}", file=sys.stderr, flush=True)
        if args.json_out:  # what is done so far, after each object
            atomic_write_json(args.json_out, json.loads(json.dumps(_summary(args, ds, data, objects, rows, recall),
                                                                    default=float)))
    return _summary(args, ds, data, objects, rows, recall)


def _summary(args, ds, data, objects, rows, recall) -> dict:
    out = {"dataset": str(data), "seed": ds.seed, "k": args.k, "objects": objects, "frames": args.frames,
           "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load "
                      f"{os.getloadavg()[0]:.2f} at the end", "rows": [], "recall": {}}
    for (label, mode), r in rows.items():
        per_cat = [mean_metrics(v) for v in r["per_cat"].values()]
        m = {k: v for k, v in mean_metrics(per_cat).items() if k in SCORES}
        out["rows"].append({"views": label, "mode": mode, "ms_median": float(np.median(r["ms"])),
                            "cpu_ms_median": float(np.median(r["cpu_ms"])),
                            "ms_mean": float(np.mean(r["ms"])), "merged": r["merged"], "instances": r["instances"],
                            "views_searched_mean": float(np.mean(r["searched"])),
                            "stage_ms_median": {k: float(np.median([st.get(k, 0.0) for st in r["stages"]]))
                                                for k in r["stages"][0]},
                            **m, "per_category": {c: {k: mean_metrics(v)[k] for k in SCORES}
                                                  for c, v in r["per_cat"].items()}})
    out["recall"] = {str(k): (h / t if t else float("nan")) for k, (h, t) in recall.items()}
    out["recall_counts"] = {str(k): v for k, v in recall.items()}
    return out


def _ranking_recall(okp: AnyOKP, memo: FeatureMemo, q: np.ndarray, protos, det, recall: dict, k_sel: int) -> None:
    """Add this frame's grouped candidates: is the full search's best view of each among the top k ranked, and
    among the views select_views(k_sel) searches?"""
    z, o, _, _ = memo.value
    votes = view_votes(z, o, protos, okp.nms_radius)
    searched = set(select_views(z, o, protos, k_sel, okp.nms_radius))
    order = np.lexsort((np.arange(len(votes)), -votes))
    rank = np.empty(len(order), int)
    rank[order] = np.arange(len(order))
    used = set()
    cands = det.candidates
    for inst in det.instances:
        for k, (u, v) in inst.keypoints.items():
            hit = np.flatnonzero((cands[:, 0] == k) & (cands[:, 1] == u) & (cands[:, 2] == v))
            used.update(int(h) for h in hit[:1])
    for c in used:
        v = int(det.candidate_views[c])
        for k in recall:
            recall[k][0] += int(v in searched) if k == "selected" else int(rank[v] < k)
            recall[k][1] += 1


def table(res: dict) -> str:
    lines = [f"views x search, onboarded cards, dataset seed {res['seed']}, {res['frames']} frames per object, "
             f"selected k = {res['k']}; {res['machine']}", "",
             "| support views | search | views searched (mean) | detect ms (median) | CPU ms (median) | features / select / "
             "bpp / recheck ms | R_KP | P_KP | R_INS | P_INS | merged / instances |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        st = r["stage_ms_median"]
        lines.append(f"| {r['views']} | {r['mode']} | {r['views_searched_mean']:.1f} | {r['ms_median']:.0f} | "
                     f"{r['cpu_ms_median']:.0f} | "
                     f"{st['features']:.0f} / {st.get('select', 0.0):.0f} / {st['bpp']:.0f} / {st.get('recheck', 0.0):.0f} | {r['R_KP']:.3f} | {r['P_KP']:.3f} | "
                     f"{r['R_INS']:.3f} | {r['P_INS']:.3f} | {r['merged']} / {r['instances']} |")
    if res["recall"]:
        lines += ["", "ranking recall (full search's best view of a grouped keypoint in the top k): " + ", ".join(
            f"k={k} {v:.3f}" for k, v in res["recall"].items())]
    return "\n".join(lines)


def stream_bench(args) -> dict:
    """fps and latency of the stream on the OBJECT sequence as a video file, full search against k views."""
    import tempfile

    import cv2

    from anyokp import matching, pipeline, view_select
    from anyokp.stream import SequentialSource, run_stream
    from anyokp.track import TrackerConfig
    from robot.tasks.sim_setup import learn_cached
    from sim_scenes.dataset import load_dataset

    data = Path(args.data) if args.data else cached_dataset(args.seed, args.frames, None)
    cat = load_dataset(data).categories[args.stream]
    okp = AnyOKP("effnet_lite0", views="all", layout_tol=args.layout_tol)
    protos, _ = learn_cached(okp, args.stream, log=lambda *a: None)
    frames = [load_rgb(f.image) for f in cat.frames[:args.frames]]
    kept = np.array([cat.keypoint_names.index(n) for n in protos.names])
    gts = [remap_gt(f.instances, kept) for f in cat.frames[:args.frames]]
    dets: list = []
    detect = okp.detect

    def kept_detect(rgb, p, **kw):  # each frame's detection, for the scores (the stream runs every frame in order)
        dets.append(detect(rgb, p, **kw))
        return dets[-1]

    out: dict = {"object": args.stream, "views": protos.n_views, "k": args.k, "frames": len(frames),
                 "size": f"{frames[0].shape[1]}x{frames[0].shape[0]}", "runs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "seq.mp4")
        vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (frames[0].shape[1], frames[0].shape[0]))
        for f in frames:
            vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        vw.release()
        detect(frames[0], protos)  # warm-up (compiled kernels, buffers)
        okp.detect = kept_detect
        rerank, search_padding, cache_size = view_select.RERANK_EVERY, pipeline.SEARCH_PADDING, matching._BLOCKS.size
        for _ in range(3):
            for label in args.stream_views.split(","):
                n, _, how = label.partition("/")  # "8/rank": every frame ranked, no track prior
                okp.views = None if n == "all" else int(n)
                view_select.RERANK_EVERY = 1 if "rank" in how.split("+") else rerank
                # "8/pad": the letterbox padding searched too; "8/main": that, and the support blocks built every
                # frame (anyokp.matching's BlockCache off): the search as it was before 2026-12-24's stream pass
                pipeline.SEARCH_PADDING = bool({"pad", "main"} & set(how.split("+")))
                matching._BLOCKS.size = 0 if "main" in how.split("+") else cache_size
                matching._BLOCKS.clear()
                cap = cv2.VideoCapture(path)
                dets.clear()
                c0 = time.process_time()
                try:
                    summ = run_stream(SequentialSource(cap, path), okp, protos, status_every=0,
                                      track=TrackerConfig(), log=open(os.devnull, "w"))
                finally:
                    cap.release()
                    pipeline.SEARCH_PADDING, matching._BLOCKS.size = search_padding, cache_size
                cpu_ms = 1000.0 * (time.process_time() - c0) / max(1, summ.processed)
                r = out["runs"].setdefault(label, {"fps": [], "latency_ms": [], "scores": [], "merged": 0,
                                                   "instances": 0, "views_searched": [], "stages": [], "cpu_ms": []})
                r["fps"].append(summ.fps)
                r["cpu_ms"].append(cpu_ms)
                r["latency_ms"] += summ.latencies_ms
                W = frames[0].shape[1]
                for d, gt in zip(dets, gts):
                    pred = [i.keypoints for i in d.instances]
                    r["scores"].append(image_metrics(pred, gt, len(kept), W, covisible=protos.max_covisible()))
                    r["merged"] += merged_instances(pred, gt, W)
                    r["instances"] += len(pred)
                    r["views_searched"].append(protos.n_views if d.views is None else len(d.views))
                    r["stages"].append({k: 1000.0 * d.timings.get(k, 0.0) for k in STREAM_STAGES})
    for r in out["runs"].values():
        lat = np.asarray(r.pop("latency_ms"))
        m = mean_metrics(r.pop("scores"))
        st = r.pop("stages")
        r["stage_median_ms"] = {k: float(np.median([t[k] for t in st])) for k in STREAM_STAGES}
        r.update(fps_median=float(np.median(r["fps"])), cpu_ms_median=float(np.median(r["cpu_ms"])), latency_median_ms=float(np.median(lat)),
                 latency_p95_ms=float(np.percentile(lat, 95)), views_mean=float(np.mean(r.pop("views_searched"))),
                 **{k: m[k] for k in SCORES})
    out["load"] = os.getloadavg()[0]
    return out


#: detect()'s stages whose per-frame medians the stream table lists (AnyOKP.detect's timings; "backbone" includes no
#: letterbox or objectness, "total" is the whole detect()).
STREAM_STAGES = ("backbone", "select", "bpp", "nms", "recheck", "edges", "grouping", "total")


def stream_table(res: dict) -> str:
    lines = [f"stream --track, {res['object']} sequence ({res['frames']} frames, {res['size']}), the sim pick's "
             f"prototypes ({res['views']} views); load {res['load']:.2f} at the end", "",
             "| --views | views searched (mean) | fps (median of 3) | latency median ms | latency p95 ms | CPU ms / frame | "
             "R_KP | P_KP | R_INS | P_INS | merged / instances |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for label, r in res["runs"].items():
        lines.append(f"| {label} | {r['views_mean']:.1f} | {r['fps_median']:.2f} | {r['latency_median_ms']:.0f} | "
                     f"{r['latency_p95_ms']:.0f} | {r['cpu_ms_median']:.0f} | "
                     f"{r['R_KP']:.3f} | {r['P_KP']:.3f} | {r['R_INS']:.3f} | {r['P_INS']:.3f} | "
                     f"{r['merged']} / {r['instances']} |")
    lines += ["", "detect() stages per frame, medians (ms):", "",
              "| --views | " + " | ".join(STREAM_STAGES) + " |", "|---|" + "---:|" * len(STREAM_STAGES)]
    for label, r in res["runs"].items():
        lines.append(f"| {label} | " + " | ".join(f"{r['stage_median_ms'][k]:.0f}" for k in STREAM_STAGES) + " |")
    return "\n".join(lines)


def _layout_tol(text: str) -> float | None:
    if text == "off":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a tolerance: give a number (e.g. 0.4) or off") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/view_selection.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--onboarded", default=None, metavar="DIR")
    ap.add_argument("--stream", default=None, metavar="OBJECT", help="the stream's fps and latency instead (see above)")
    ap.add_argument("--data", default=None)
    ap.add_argument("--seed", type=int, default=REPORTED_SEED)
    ap.add_argument("--frames", type=int, default=25)
    ap.add_argument("--objects", default=None)
    ap.add_argument("--sets", default="1,8,64,all")
    ap.add_argument("--k", type=int, default=DEFAULT_VIEWS)
    ap.add_argument("--recall-k", default="1,2,4,8,16,32")
    ap.add_argument("--tau-ins", type=float, default=0.55)
    ap.add_argument("--layout-tol", type=_layout_tol, default=LAYOUT_TOL, metavar="TOL|off",
                    help=f"the grouping's layout check (default anyokp.grouping.LAYOUT_TOL = {LAYOUT_TOL}, as AnyOKP()); "
                         "off: without it")
    ap.add_argument("--stream-views", default="all,8/rank,8,4", help="with --stream: the --views settings compared")
    ap.add_argument("--no-full", action="store_true", help="selected views only (no full-search rows)")
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args(argv)
    try:
        if args.frames < 1 or args.k < 1:
            raise AnyOKPError("--frames and --k must be at least 1")
        if args.stream:
            res = stream_bench(args)
        elif not args.onboarded:
            raise AnyOKPError("give --onboarded DIR (bench/onboarding.py --out DIR) or --stream OBJECT")
        else:
            res = run(args)
    except AnyOKPError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(stream_table(res) if args.stream else table(res))
    if args.json_out:
        atomic_write_json(args.json_out, json.loads(json.dumps(res, default=float)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
