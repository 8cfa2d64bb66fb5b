"""AnyOKP accuracy on sim query sequences, in the paper's Table I / Table II form, with a SIFT baseline.

python bench/sim_accuracy.py --backbone effnet_lite0 [--data DIR] [--frames N] [--objects a,b] [--seed S]
                             [--no-baseline] [--json-out FILE] [--tau-e X] [--tau-ins X] [--nms-radius R] [--tau-kp X]
                             [--objectness on|off] [--rotations A,B,..] [--scales 1,0.75] [--support-scale S] [--viz-dir DIR]

Without --data the dataset of --seed (50 frames per category, or --frames if more) is generated once into a
cache folder and reused. Support keypoints hidden in the support image are not clicked, so they are left out
of the keypoint set (N_KP) and of the GT. Table I scores the candidates after BPP + NMS, before grouping, with
and without neighbourhood binning; Table II scores the grouped instances per category, and the SIFT baseline.
"""
from __future__ import annotations

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # the dataset renderer needs it before the first `import mujoco`

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import timm  # noqa: F401  (must load before any MuJoCo EGL context: triton's LLVM clashes with Mesa's otherwise)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyokp import AnyOKP  # noqa: E402
from anyokp.errors import AnyOKPError  # noqa: E402
from anyokp.fileio import atomic_write_image, atomic_write_json  # noqa: E402
from anyokp.imageio import load_rgb  # noqa: E402
from anyokp.metrics import SCORES, candidate_metrics, image_metrics, mean_metrics  # noqa: E402

#: The seed of the reported numbers; parameters were tuned on TUNING_SEED only (and the test uses its own).
REPORTED_SEED = 2026
TUNING_SEED = 101
DEFAULT_FRAMES = 50


def cache_root() -> Path:
    """Where generated benchmark datasets are kept ($ANYOKP_BENCH_CACHE, else ~/.cache/anyokp-servo/sim_accuracy)."""
    env = os.environ.get("ANYOKP_BENCH_CACHE")
    base = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME", "~/.cache")).expanduser() / "anyokp-servo"
    return (base / "sim_accuracy") if not env else base


def cached_dataset(seed: int, frames: int, objects: list[str] | None, root: Path | None = None,
                   progress: bool = True) -> Path:
    """The dataset of `seed` with at least max(frames, 50) frames per category, generated on first use.

    An all-objects cache serves any --objects subset; otherwise a cache of just those objects is made.
    """
    from sim_scenes.dataset import FORMAT_VERSION, write_dataset
    from sim_scenes.objects import OBJECTS

    root = root or cache_root()
    n = max(int(frames), DEFAULT_FRAMES)
    full = root / f"v{FORMAT_VERSION}_seed{seed}_frames{n}"
    if (full / "dataset.json").is_file():
        return full
    names = sorted(objects) if objects else sorted(OBJECTS)
    path = full if names == sorted(OBJECTS) else root / f"v{FORMAT_VERSION}_seed{seed}_frames{n}_{'-'.join(names)}"
    if not (path / "dataset.json").is_file():
        root.mkdir(parents=True, exist_ok=True)
        print(f"generating the seed {seed} dataset ({len(names)} categories x {n} frames) into {path}", file=sys.stderr)
        write_dataset(path, seed=seed, objects=names, frames=n, overwrite=path.exists(), progress=progress)
    return path


@dataclass
class Support:
    """One category's support as a user would click it: only the keypoints visible in the support image."""

    rgb: np.ndarray
    keypoints: np.ndarray
    names: list[str]
    mask: np.ndarray | None
    kept: np.ndarray  # dataset keypoint index of each learned identity


def load_support(cat) -> Support:
    """Support image, its visible keypoints (remapped to 0..N_KP-1) and foreground mask of a GTCategory."""
    raw = json.loads(Path(cat.support_json).read_text())
    vis = np.asarray(raw.get("visible", [True] * len(cat.support_keypoints)), bool)
    kept = np.flatnonzero(vis)
    if len(kept) < 2:
        raise AnyOKPError(f"'{cat.name}': only {len(kept)} keypoint visible in its support image: regenerate the dataset")
    mask = None
    if raw.get("mask"):
        m = load_rgb(Path(cat.support_json).parent / raw["mask"])
        mask = m[..., 0] > 127
    return Support(load_rgb(cat.support_image), np.asarray(cat.support_keypoints)[kept],
                   [cat.keypoint_names[i] for i in kept], mask, kept)


def rescale_support(sup: Support, scale: float) -> Support:
    """The support image shrunk (or grown) by `scale` about its centre, same size (edges replicated), with its
    keypoints and mask: learns prototypes at another object scale than the one rendered."""
    import cv2

    if not 0.1 <= scale <= 4.0:
        raise AnyOKPError(f"--support-scale {scale}: give a factor between 0.1 and 4")
    if scale == 1.0:
        return sup
    H, W = sup.rgb.shape[:2]
    A = np.array([[scale, 0.0, (1 - scale) * (W - 1) / 2], [0.0, scale, (1 - scale) * (H - 1) / 2]])
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    rgb = cv2.warpAffine(sup.rgb, A, (W, H), flags=interp, borderMode=cv2.BORDER_REPLICATE)
    mask = None if sup.mask is None else cv2.warpAffine(sup.mask.astype(np.uint8), A, (W, H), flags=cv2.INTER_NEAREST) > 0
    kps = sup.keypoints @ A[:, :2].T + A[:, 2]
    inside = (kps[:, 0] >= 0) & (kps[:, 0] <= W - 1) & (kps[:, 1] >= 0) & (kps[:, 1] <= H - 1)
    if not inside.all():
        raise AnyOKPError(f"--support-scale {scale} pushes support keypoint '{sup.names[int(np.argmin(inside))]}' "
                          "out of the image: use a factor nearer 1")
    return Support(rgb, kps, sup.names, mask, sup.kept)


def remap_gt(instances: list[dict[int, tuple[float, float]]], kept: np.ndarray) -> list[dict[int, tuple[float, float]]]:
    """GT instances restricted to the learned keypoints, renumbered to their identities."""
    new = {int(old): k for k, old in enumerate(kept)}
    return [{new[k]: uv for k, uv in inst.items() if k in new} for inst in instances]


class _FeatureMemo:
    """Shares one frame's backbone features between the binning on/off models (same backbone and objectness)."""

    def __init__(self) -> None:
        self.rgb: np.ndarray | None = None
        self.value = None

    def wrap(self, okp: AnyOKP):
        compute = okp.features

        def features(rgb, timings=None):
            if self.rgb is not None and self.rgb.shape == rgb.shape and np.array_equal(self.rgb, rgb):
                if timings is not None:
                    timings.update(backbone=0.0, objectness=0.0)
                return self.value
            self.value = compute(rgb, timings)
            self.rgb = np.array(rgb, copy=True)
            return self.value

        okp.features = features
        return okp


def build_models(backbone: str, device: str | None, params: dict) -> tuple[AnyOKP, AnyOKP]:
    """The AnyOKP under test (binning on) and its binning-off twin for Table I, sharing features per frame."""
    memo = _FeatureMemo()
    kw = {k: v for k, v in params.items() if v is not None}
    on = memo.wrap(AnyOKP(backbone, device=device, binning=True, **kw))
    off = memo.wrap(AnyOKP(backbone, device=device, binning=False, **kw))
    return on, off


def run_benchmark(data: str | os.PathLike, backbone: str = "effnet_lite0", frames: int | None = None,
                  objects: list[str] | None = None, baseline: bool = True, device: str | None = None,
                  params: dict | None = None, viz_dir: str | os.PathLike | None = None, progress: bool = True,
                  support_scale: float = 1.0, views_dir: Path | None = None, views_truth: bool = False) -> dict:
    """Run AnyOKP (and the SIFT baseline) over every sequence of a dataset folder; returns the numbers as a dict."""
    from sim_scenes.dataset import load_dataset

    ds = load_dataset(data)
    names = list(ds.categories)
    if objects:
        missing = [o for o in objects if o not in ds.categories]
        if missing:
            raise AnyOKPError(f"'{missing[0]}' is not in the dataset {data} (it has {', '.join(names)}): check --objects")
        names = [o for o in names if o in objects]
    if frames is not None and frames < 1:
        raise AnyOKPError(f"--frames {frames}: give at least 1 frame")
    on, off = build_models(backbone, device, params or {})
    sift = None
    if baseline:
        from bench.sift_baseline import SiftBaseline

        sift = SiftBaseline()
    viz = Path(viz_dir) if viz_dir else None
    if viz is not None:
        viz.mkdir(parents=True, exist_ok=True)
    cats: dict[str, dict] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        total = sum(len(ds.categories[n].frames[:frames]) for n in names)
        bar = tqdm(total=total, desc=f"anyokp {backbone}", unit="frame", file=sys.stderr)
    try:
        for name in names:
            cats[name] = _run_category(ds.categories[name], frames, on, off, sift, viz, bar, support_scale,
                                       views_dir, views_truth)
    finally:
        if bar is not None:
            bar.close()
    res = {
        "backbone": on.backbone.name, "dataset": str(Path(data)), "seed": ds.seed, "frames_per_category":
        {n: cats[n]["frames"] for n in names},
        "settings": {"objectness": on.objectness, "binning": True, "tau_e": on.edge_threshold(len(on.rotations) * len(on.scales)),
                     "tau_kp": on.tau_kp, "tau_ins": on.tau_ins,
                     "rotations": list(on.rotations), "scales": list(on.scales),
                     "nms_radius": on.nms_radius, "alpha": on.alpha, "n_seg": on.n_seg, "support_scale": support_scale},
        "categories": cats,
        "table1": {v: _mean_of(cats, "table1", v) for v in ("binning", "no_binning")},
        "table2": {m: _mean_of(cats, "table2", m) for m in (["anyokp", "sift"] if sift else ["anyokp"])},
        "table2_strict": {k: v for k, v in mean_metrics([c["table2_strict"] for c in cats.values()]).items()
                          if k in SCORES},
        "seconds_per_frame": {m: float(np.mean([cats[n]["seconds_per_frame"][m] for n in names]))
                              for m in (["anyokp", "sift"] if sift else ["anyokp"])},
    }
    return res


def _mean_of(cats: dict, table: str, key: str) -> dict:
    """The paper's mean row: the per-category means averaged over categories."""
    return {k: v for k, v in mean_metrics([c[table][key] for c in cats.values()]).items() if k in SCORES}


def onboarded_prototypes(on: AnyOKP, folder: Path, cat, truth: bool = False):
    """(prototypes, kept) from a robot.onboard folder of this category: its multi-view .okp, or the same view images
    relearned by `on`: with `truth` from the simulator's true keypoints of the onboarded names (the upper bound),
    else from the onboarding's own keypoints when `on` has another backbone or other rotations than the .okp."""
    from anyokp import Prototypes

    d = Path(folder) / cat.name
    if not (d / "prototypes.okp").is_file():
        raise AnyOKPError(f"no onboarded prototypes for '{cat.name}' in '{folder}': run bench/onboarding.py --out {folder}")
    protos = Prototypes.load(d / "prototypes.okp")
    rotated = _rotations_asked(on) and set(on.rotations) != set(protos.rotations)
    if truth or protos.backbone != on.backbone.name or rotated:
        protos = relearn_onboarded(on, d, protos, truth)
    kept = np.array([cat.keypoint_names.index(n) for n in protos.names])
    return protos, kept


def _rotations_asked(on: AnyOKP) -> bool:
    """Whether the model was given rotations (--rotations) beyond the view as taken."""
    return tuple(on.rotations) != (0.0,)


def relearn_onboarded(on: AnyOKP, d: Path, protos, truth: bool):
    """The onboarded views learned again by `on`, at the .okp's scales (and rotations, unless `on` has its own), with
    their camera poses and unlabelled spots: their keypoints are the onboarding's (or with `truth` the simulator's
    true ones, views with >= 2 of them)."""
    from anyokp.views import SupportView, normalise_rotations, normalise_scales

    poses = {m["source"]: T for m, T in zip(protos.meta["views"], protos.meta.get("view_poses") or [None] * protos.n_views)}
    views = []
    for i, j in enumerate(sorted((d / "views").glob("view_*.json"))):
        raw = json.loads(j.read_text())
        kps = ({n: uv for n, uv in (raw.get("ground_truth_sim_only") or {}).items() if n in protos.names} if truth
               else dict(zip(raw["names"], raw["keypoints"])))
        if len(kps) >= 2:
            views.append(SupportView(load_rgb(j.with_suffix(".png")), kps, T_object_camera=poses.get(i),
                                     unlabelled=None if truth else raw.get("unlabelled")))
    as_given = on.scales, on.rotations
    on.scales = normalise_scales(protos.scales)
    if not _rotations_asked(on):  # the .okp's own
        on.rotations = normalise_rotations(protos.rotations)
    try:
        return on.learn_views(views)
    finally:
        on.scales, on.rotations = as_given


def _run_category(cat, frames: int | None, on: AnyOKP, off: AnyOKP, sift, viz: Path | None, bar,
                  support_scale: float = 1.0, views_dir: Path | None = None, views_truth: bool = False) -> dict:
    """Per-frame scores of one sequence, averaged over its frames."""
    sup = rescale_support(load_support(cat), support_scale)
    p_on = on.learn(sup.rgb, sup.keypoints, sup.names, sup.mask)
    p_off = off.learn(sup.rgb, sup.keypoints, sup.names, sup.mask)
    if views_dir is not None:  # Table II with the onboarding's multi-view support (Table I stays the dataset's)
        p_on, kept_on = onboarded_prototypes(on, views_dir, cat, views_truth)
    else:
        kept_on = sup.kept
    if sift is not None:
        sift.learn(sup.rgb, sup.keypoints, sup.mask)
    n_kp = len(sup.names)
    rows: dict[str, list[dict]] = {"t1_on": [], "t1_off": [], "anyokp": [], "anyokp_strict": [], "sift": []}
    secs: dict[str, list[float]] = {"anyokp": [], "sift": []}
    seq = cat.frames[:frames]
    for f, frame in enumerate(seq):
        q = load_rgb(frame.image)
        W = q.shape[1]
        gt = remap_gt(frame.instances, sup.kept)
        det = on.detect(q, p_on)
        secs["anyokp"].append(det.timings["total"])
        gt_on = remap_gt(frame.instances, kept_on)
        rows["t1_on"].append(candidate_metrics(det.candidates, gt_on, W))
        pred_on = [i.keypoints for i in det.instances]
        rows["anyokp"].append(image_metrics(pred_on, gt_on, len(kept_on), W, covisible=p_on.max_covisible()))
        rows["anyokp_strict"].append(image_metrics(pred_on, gt_on, len(kept_on), W))
        rows["t1_off"].append(candidate_metrics(off.detect(q, p_off).candidates, gt, W))
        if sift is not None:
            pred = sift.detect(q)
            secs["sift"].append(sift.timings["total"])
            rows["sift"].append(image_metrics(pred, gt, n_kp, W))
        if viz is not None and _imperfect(rows["anyokp"][-1], rows["t1_on"][-1]):
            atomic_write_image(viz / f"{cat.name}_{f:03d}.png", failure_panel(q, det, gt, rows["anyokp"][-1]))
        if bar is not None:
            bar.update(1)
    n_ins = len(seq[0].instances) if seq else 0
    out = {
        "n_kp": n_kp, "n_ins": n_ins, "frames": len(seq), "keypoints": sup.names,
        "table1": {"binning": mean_metrics(rows["t1_on"]), "no_binning": mean_metrics(rows["t1_off"])},
        "table2": {"anyokp": mean_metrics(rows["anyokp"])},
        "card_kp": len(kept_on), "covisible": p_on.max_covisible(), "table2_strict": mean_metrics(rows["anyokp_strict"]),
        "support_views": p_on.n_views, "support_rotations": sorted(set(p_on.rotations)),
        "seconds_per_frame": {"anyokp": float(np.mean(secs["anyokp"]))},
        "per_frame": {"anyokp": [{k: r[k] for k in SCORES} for r in rows["anyokp"]]},
    }
    if sift is not None:
        out["table2"]["sift"] = mean_metrics(rows["sift"])
        out["seconds_per_frame"]["sift"] = float(np.mean(secs["sift"]))
    return out


def _imperfect(m: dict, cand: dict) -> bool:
    return any(np.isfinite(m[k]) and m[k] < 1.0 for k in SCORES) or (np.isfinite(cand["R_KP"]) and cand["R_KP"] < 1.0)


def failure_panel(q: np.ndarray, det, gt: list[dict[int, tuple[float, float]]], scores: dict) -> np.ndarray:
    """Candidates (left) and grouped instances with GT crosses (right), with the frame's four scores."""
    import cv2

    from anyokp.viz import draw_candidates, draw_detection, identity_color

    left = draw_candidates(q, det.candidates)
    right = draw_detection(q, det)
    r = max(1, round(0.05 * q.shape[1]))
    for inst in gt:
        for k, (u, v) in inst.items():
            c = (int(round(u)), int(round(v)))
            cv2.drawMarker(right, c, identity_color(k), cv2.MARKER_CROSS, 14, 2)
            cv2.circle(right, c, r, (255, 255, 255), 1, cv2.LINE_AA)
    txt = "  ".join(f"{k} {scores[k]:.2f}" for k in SCORES)
    panel = np.concatenate([left, np.full((q.shape[0], 6, 3), 255, np.uint8), right], axis=1)
    cv2.putText(panel, txt, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(panel, txt, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return panel


def _f(x: float) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.3f}"


def _n_kp(c: dict) -> str:
    """A category's N_KP: the keypoints AnyOKP scores (an onboarded card's), and the support image's where they differ."""
    n = c.get("card_kp", c["n_kp"])
    return str(n) if n == c["n_kp"] else f"{n} (support image {c['n_kp']})"


def format_tables(res: dict) -> str:
    """Table I and Table II in Markdown, in the paper's form, with the settings, seed and seconds per frame."""
    cats = res["categories"]
    s = res["settings"]
    lines = [f"## AnyOKP on sim sequences: backbone {res['backbone']}, dataset seed {res['seed']}, "
             f"{sum(res['frames_per_category'].values())} frames over {len(cats)} categories",
             "",
             f"settings: objectness {'on' if s['objectness'] else 'off'}, tau_E {s['tau_e']:g}, tau_KP {s['tau_kp']:g}, "
             f"tau_INS {s.get('tau_ins', 0.0):g}, "
             f"NMS radius {s['nms_radius']} cells, support views rotated by "
             f"{', '.join(f'{a:g}' for a in s.get('rotations', [0.0]))} deg, TP radius 5 % of the image width"
             + (f", scaled copies x{', x'.join(f'{a:g}' for a in s['scales'][1:])}" if len(s.get("scales", [1.0])) > 1 else "")
             + (f", support image rescaled x{s['support_scale']:g}" if s.get("support_scale", 1.0) != 1.0 else ""),
             "", "### Table I: candidate keypoints after BPP + NMS, before grouping", "",
             "| Feature extractor | Feature enhance | Mean R_KP | Mean P_KP |", "|---|---|---:|---:|"]
    oa = "+OA" if s["objectness"] else ""
    for key, label in (("no_binning", "×" if not oa else "OA"), ("binning", "NB" + oa)):
        m = res["table1"][key]
        name = f" {res['backbone']} " if key == "no_binning" else " "
        lines.append(f"|{name}| {label} | {_f(m['R_KP'])} | {_f(m['P_KP'])} |")
    methods = list(res["table2"])
    label = {"anyokp": f"AnyOKP ({res['backbone']})", "sift": "SIFT + RANSAC"}
    lines += ["", "### Table II: one-shot, instance-aware keypoint extraction", "",
              "| Object category | N_KP | N_INS | Method | R_KP | P_KP | R_INS | P_INS | s/frame |",
              "|---|---:|---:|---|---:|---:|---:|---:|---:|"]
    for name, c in cats.items():
        for i, m in enumerate(methods):
            t = c["table2"][m]
            head = f"| {name.replace('_', ' ')} | {_n_kp(c)} | {c['n_ins']} |" if i == 0 else "| | | |"
            lines.append(f"{head} {label[m]} | {_f(t['R_KP'])} | {_f(t['P_KP'])} | {_f(t['R_INS'])} | "
                         f"{_f(t['P_INS'])} | {c['seconds_per_frame'][m]:.2f} |")
    for i, m in enumerate(methods):
        t = res["table2"][m]
        head = "| *Mean* | / | / |" if i == 0 else "| | | |"
        lines.append(f"{head} {label[m]} | *{_f(t['R_KP'])}* | *{_f(t['P_KP'])}* | *{_f(t['R_INS'])}* | "
                     f"*{_f(t['P_INS'])}* | {res['seconds_per_frame'][m]:.2f} |")
    if any(c.get("support_views", 1) > len(s.get("rotations", [0.0])) * len(s.get("scales", [1.0])) for c in cats.values()):
        lines += ["", "Support views per category (real views x rotations x scales, as learned): " + ", ".join(
            f"{n.replace('_', ' ')} {c['support_views']}" for n, c in cats.items()) + "; rotations " + ", ".join(
            f"{a:g}" for a in sorted({a for c in cats.values() for a in c.get("support_rotations", [0.0])})) + " deg"]
    fewer = [n for n, c in cats.items() if c.get("covisible", c["n_kp"]) < c.get("card_kp", c["n_kp"])]
    if fewer and "table2_strict" in res:  # support views of several sides: tau from what one view can show
        t = res["table2_strict"]
        lines += ["", f"Support views of several sides ({', '.join(fewer)}: no one view shows all N_KP): an instance "
                  "needs max(2, N-1) up to 4 keypoints of the N one view shows at most; with N = N_KP instead (the "
                  f"paper's rule for one view): R_KP {_f(t['R_KP'])}, P_KP {_f(t['P_KP'])}, R_INS {_f(t['R_INS'])}, "
                  f"P_INS {_f(t['P_INS'])}"]
    lines += ["", "seconds per frame: " + ", ".join(f"{label[m]} {v:.2f} s" for m, v in res["seconds_per_frame"].items())
              + " (wall clock on this machine, whole detect())"]
    return "\n".join(lines)


def _json_safe(obj):
    """NaN -> None so the JSON file is standard JSON."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python bench/sim_accuracy.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--backbone", default="effnet_lite0", help="feature extractor (default effnet_lite0)")
    ap.add_argument("--data", default=None, help="dataset folder from `python -m sim_scenes.dataset` (default: generate)")
    ap.add_argument("--seed", type=int, default=REPORTED_SEED, help=f"dataset seed when generating (default {REPORTED_SEED})")
    ap.add_argument("--frames", type=int, default=None, help="use the first N frames of each sequence")
    ap.add_argument("--objects", default=None, help="comma-separated categories (default: all)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the SIFT baseline")
    ap.add_argument("--json-out", default=None, help="write the numbers to this JSON file")
    ap.add_argument("--device", default=None, help="torch device (default: CUDA when available)")
    ap.add_argument("--tau-e", type=float, default=None, help="edge threshold tau_E (default: the backbone's, +0.05 with several support views)")
    ap.add_argument("--tau-ins", type=float, default=None, help="instance score threshold: drop weaker sub-graphs (default 0 keeps all; 0.5 measured best for effnet_lite0 in sim)")
    ap.add_argument("--tau-kp", type=float, default=None, help="candidate threshold tau_KP (default 0.0)")
    ap.add_argument("--nms-radius", type=int, default=None, help="NMS radius in 64x64 grid cells (default 3)")
    ap.add_argument("--objectness", choices=("on", "off"), default=None, help="objectness attention (default: the backbone's)")
    ap.add_argument("--rotations", default=None,
                    help="support rotations in degrees learned as extra views, e.g. 0 or 0,-45,45 (default: the backbone's)")
    ap.add_argument("--scales", default=None,
                    help="support scales learned as extra copies of each view, e.g. 1,0.75 (default: 1 only)")
    ap.add_argument("--support-scale", type=float, default=1.0,
                    help="shrink (<1) or grow the support image before learning, to study object scale (default 1)")
    ap.add_argument("--viz-dir", default=None, help="write a candidates | instances + GT picture of every imperfect frame here")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--onboarded", default=None, metavar="DIR",
                    help="Table II with each category's multi-view prototypes from robot.onboard (DIR/<object>/, as "
                         "bench/onboarding.py --out DIR writes them)")
    ap.add_argument("--onboarded-truth", action="store_true",
                    help="with --onboarded: relearn the same views from the simulator's true keypoints (upper bound)")
    return ap


def main(argv: list[str] | None = None) -> int:
    """CLI entry point: prints the tables; bad input prints one line to stderr and exits 2."""
    args = build_parser().parse_args(argv)
    try:
        objects = [o.strip() for o in args.objects.split(",") if o.strip()] if args.objects else None
        if args.frames is not None and args.frames < 1:
            raise AnyOKPError(f"--frames {args.frames}: give at least 1 frame")
        if args.json_out:
            from anyokp.fileio import check_output_path

            check_output_path(args.json_out)
        if args.data:
            if not Path(args.data).is_dir():
                raise AnyOKPError(f"--data '{args.data}' is not a folder: give a dataset written by `python -m sim_scenes.dataset`")
            data = Path(args.data)
        else:
            if objects:
                from sim_scenes.objects import OBJECTS

                bad = [o for o in objects if o not in OBJECTS]
                if bad:
                    raise AnyOKPError(f"unknown object '{bad[0]}': choose from {', '.join(sorted(OBJECTS))}")
            data = cached_dataset(args.seed, args.frames or DEFAULT_FRAMES, objects, progress=not args.quiet)
        from anyokp.views import parse_rotations, parse_scales

        params = {"tau_e": args.tau_e, "tau_ins": args.tau_ins, "tau_kp": args.tau_kp, "nms_radius": args.nms_radius,
                  "objectness": None if args.objectness is None else args.objectness == "on",
                  "rotations": None if args.rotations is None else parse_rotations(args.rotations),
                  "scales": None if args.scales is None else parse_scales(args.scales)}
        t0 = time.perf_counter()
        res = run_benchmark(data, args.backbone, args.frames, objects, not args.no_baseline, args.device, params,
                            args.viz_dir, progress=not args.quiet, support_scale=args.support_scale,
                            views_dir=Path(args.onboarded) if args.onboarded else None, views_truth=args.onboarded_truth)
        res["wall_seconds"] = time.perf_counter() - t0
        print(format_tables(res))
        if args.json_out:
            atomic_write_json(args.json_out, _json_safe(res))
    except AnyOKPError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
