"""Far views: keypoint recall and precision by the angle between the query camera and the canonical support view,
and why each missed keypoint was missed (issue 36).

    python bench/far_views.py [--seed S] [--objects a,b] [--per-bin N] [--configs one,card,...] [--onboarded DIR]
                              [--json-out F]

Per object: the canonical support view (sim_scenes.far_views.render_supports, at the dataset's support scale) and
table-scene frames of two instances standing at one yaw, the camera 0, 15, 30, 45, 60 deg from the support view
(azimuth and elevation both, `--per-bin` directions each). Scored on the keypoints the canonical view shows (so
every configuration has the same keypoint set): R_KP / P_KP / R_INS / P_INS per frame (anyokp.metrics, the paper's
Section IV), averaged per object and bin, then over objects. Per visible keypoint missed: the surface under it
turned away from every support view that labels it ("other face", normals > 45 deg apart), seen at a slant
(incidence > 60 deg and 15 deg more than in that support), at another scale (depth ratio outside 0.75-1.33), the
view ray at the keypoint more than 30 deg from the nearest labelling support's. Configurations:
  one   the canonical view alone
  card  the canonical view and the sim pick's side views (robot.tasks.sim_setup.SIDE_VIEWS), no turns
  one+N / card+N  the same, learned at scales 1 and N (e.g. one+0.75)
  one@F / card@F  each real view with two foreshortened copies beside it (anyokp.views.tilted_views): across by
                  F and down by F (e.g. one@0.7); one#F also stretched by 1/F both ways (four copies)
  onboarded  with --onboarded DIR: the object's robot.onboard card in DIR (both placements, 120-180 views, as
             bench/sim_accuracy.onboarded_prototypes loads it), detected with the default view selection (8 views);
             its keypoints matched to the canonical view's by name; no miss causes (its views have no render truth)
"""
from __future__ import annotations

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import timm  # noqa: F401  (must load before any MuJoCo EGL context)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anyokp import AnyOKP  # noqa: E402
from anyokp.errors import AnyOKPError  # noqa: E402
from anyokp.fileio import atomic_write_json  # noqa: E402
from anyokp.metrics import SCORES, _match_points, image_metrics, mean_metrics  # noqa: E402
from anyokp.views import SupportView, tilted_views  # noqa: E402

TUNING_SEED = 7
BINS = (0, 15, 30, 45, 60)
FLAGS = ("other face", "slant", "scale", "view ray > 30", "none of these")
OTHER_FACE_DEG, SLANT_DEG, SLANT_MORE_DEG, SCALE_RANGE, RAY_DEG = 45.0, 60.0, 15.0, (0.75, 1.0 / 0.75), 30.0


def side_views() -> tuple:
    from robot.tasks.sim_setup import SIDE_VIEWS

    return SIDE_VIEWS


def parse_config(name: str) -> tuple[str, tuple[float, ...], tuple[tuple[float, float], ...]]:
    """'card+0.75' -> ('card', (1.0, 0.75), ()); 'one@0.7' -> ('one', (1.0,), ((0.7, 1), (1, 0.7)))."""
    from anyokp.views import normalise_tilts

    if name == "onboarded":
        return "onboarded", (1.0,), ()

    text, tilts = name, ()
    for mark in ("@", "#"):
        if mark in text:
            text, f = text.split(mark, 1)
            try:
                f = float(f)
            except ValueError:
                raise AnyOKPError(f"configuration '{name}': the part after {mark} is a factor, e.g. one{mark}0.7") from None
            tilts = ((f, 1.0), (1.0, f)) + (((1 / f, 1.0), (1.0, 1 / f)) if mark == "#" else ())
            tilts = normalise_tilts(tilts)
    base, *rest = text.split("+")
    if base not in ("one", "card"):
        raise AnyOKPError(f"configuration '{name}': use one or card, then +SCALE and/or @TILT")
    try:
        scales = (1.0, *(float(s) for s in rest))
    except ValueError:
        raise AnyOKPError(f"configuration '{name}': the part after + is a scale factor, e.g. one+0.75") from None
    return base, scales, tilts


def miss_flags(k: int, q, supports: list, labelled: list[np.ndarray]) -> dict[str, bool]:
    """Why visible keypoint k of query truth `q` may be missed, against the supports that label it."""
    lab = [s.truth for s, L in zip(supports, labelled) if L[k]]
    nq, rq = q.normal_object[k], q.ray_object[k]
    face = min(float(np.degrees(np.arccos(np.clip(nq @ t.normal_object[k], -1, 1)))) for t in lab)
    ray = [float(np.degrees(np.arccos(np.clip(rq @ t.ray_object[k], -1, 1)))) for t in lab]
    near = lab[int(np.argmin(ray))]
    ratio = near.depth[k] / max(q.depth[k], 1e-6)
    f = {"other face": face > OTHER_FACE_DEG,
         "slant": q.incidence_deg[k] > SLANT_DEG and q.incidence_deg[k] > near.incidence_deg[k] + SLANT_MORE_DEG,
         "scale": not SCALE_RANGE[0] <= ratio <= SCALE_RANGE[1],
         "view ray > 30": min(ray) > RAY_DEG}
    f["none of these"] = not any(f.values())
    return f


def score_frame(det, frame, ids: np.ndarray, W: int, n_kp: int, radius: float):
    """The frame's four scores, and per target instance which of its visible keypoints (of `ids`) a prediction
    of the same identity reaches (one-to-one), plus the false predictions lying on a hidden keypoint."""
    pred = [{int(k): uv for k, uv in i.keypoints.items()} for i in det.instances]
    gt = [{j: tuple(t.uv[k]) for j, k in enumerate(ids) if t.visible[k]} for t in frame.instances]
    m = image_metrics(pred, gt, n_kp, W)
    hits = [np.zeros(len(ids), bool) for _ in frame.instances]
    fp_hidden, fp_other = 0, 0
    for j in range(n_kp):
        p = np.array([i[j] for i in pred if j in i]).reshape(-1, 2)
        own = [(n, t.uv[ids[j]]) for n, t in enumerate(frame.instances) if t.visible[ids[j]]]
        g = np.array([uv for _, uv in own]).reshape(-1, 2)
        used = set()
        for a, b, _ in _match_points(p, g, radius):
            hits[own[b][0]][j] = True
            used.add(a)
        hidden = np.array([t.uv[ids[j]] for t in frame.instances if not t.visible[ids[j]]]).reshape(-1, 2)
        others = np.array([t.uv[k] for t in frame.instances for i, k in enumerate(ids) if i != j and t.visible[k]]
                          ).reshape(-1, 2)
        for a in set(range(len(p))) - used:
            if len(hidden) and np.linalg.norm(hidden - p[a], axis=1).min() < radius:
                fp_hidden += 1
            elif len(others) and np.linalg.norm(others - p[a], axis=1).min() < radius:
                fp_other += 1
    return m, hits, (fp_hidden, fp_other)


def onboarded(okp: AnyOKP, folder: Path, name: str, ids: np.ndarray) -> tuple:
    """(prototypes, identity -> canonical index) of the object's onboarded card in folder."""
    from types import SimpleNamespace

    from bench.sim_accuracy import onboarded_prototypes
    from sim_scenes.objects import OBJECTS

    kp_names = list(OBJECTS[name].keypoint_names)
    protos, _ = onboarded_prototypes(okp, folder, SimpleNamespace(name=name, keypoint_names=kp_names))
    return protos, {protos.names.index(kp_names[k]): j for j, k in enumerate(ids) if kp_names[k] in protos.names}


def run(seed: int, objects: list[str], configs: list[str], per_bin: int, progress: bool = True,
        onboarded_dir: Path | None = None) -> dict:
    """Every configuration on every object's frames of `seed`: scores per bin, miss causes, timings."""
    from sim_scenes.far_views import render_queries, render_supports

    okps: dict[tuple[float, ...], AnyOKP] = {}
    res: dict = {"seed": seed, "objects": objects, "per_bin": per_bin, "configs": {}}
    acc = {c: {"rows": {b: [] for b in BINS}, "flags": {b: {f: [0, 0] for f in FLAGS} for b in BINS},
               "unlabelled_visible": {b: 0 for b in BINS}, "fp_hidden": {b: 0 for b in BINS},
               "fp_other": {b: 0 for b in BINS},
               "angles": {b: [] for b in BINS}, "own": {b: [0, 0] for b in BINS}, "ms": []} for c in configs}
    for name in objects:
        t0 = time.perf_counter()
        sups = render_supports(name, [(0.0, None), *side_views()])
        frames = render_queries(name, seed, BINS, per_bin)
        canon = sups[0].truth
        ids = np.flatnonzero(canon.visible)
        names = [f"kp{k}" for k in range(len(canon.visible))]
        if progress:
            print(f"{name}: {len(frames)} frames, {len(ids)} keypoints in the canonical view, rendered in "
                  f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
        for cfg in configs:
            base, scales, tilts = parse_config(cfg)
            okp = okps.setdefault(scales, AnyOKP("effnet_lite0", scales=scales))
            used = sups[:1] if base in ("one", "onboarded") else [s for s in sups if s.truth.visible.sum() >= 2]
            if base == "onboarded":
                protos, remap = onboarded(okp, onboarded_dir, name, ids)
            else:
                views = [SupportView(s.rgb, {names[k]: s.truth.uv[k] for k in np.flatnonzero(s.truth.visible)},
                                     mask=s.mask, T_object_camera=s.truth.T_object_camera) for s in used]
                views += [t for v in views for t in tilted_views(v, tilts)]
                protos = okp.learn_views(views)
                # identity of each canonical keypoint in these prototypes; other identities are not scored
                remap = {protos.names.index(names[k]): j for j, k in enumerate(ids)}
            labelled = [s.truth.visible for s in used]
            a = acc[cfg]
            W = frames[0].rgb.shape[1]
            radius = 0.05 * W
            for fr in frames:
                det = okp.detect(fr.rgb, protos)
                a["ms"].append(1000 * det.timings["total"])
                for inst in det.instances:
                    inst.keypoints = {remap[k]: uv for k, uv in inst.keypoints.items() if k in remap}
                det.instances = [i for i in det.instances if i.keypoints]
                m, hits, (fp_hidden, fp_other) = score_frame(det, fr, ids, W, len(ids), radius)
                b = int(fr.bin_deg)
                a["rows"][b].append({**m, "object": name})
                a["fp_hidden"][b] += fp_hidden
                a["fp_other"][b] += fp_other
                a["angles"][b] += [t.view_angle_deg for t in fr.instances]
                for t, h in zip(fr.instances, hits):
                    own = min(BINS, key=lambda x: abs(x - t.view_angle_deg))  # the instance's own angle, binned
                    a["own"][own][0] += int(t.visible[ids].sum())
                    a["own"][own][1] += int(h[t.visible[ids]].sum())
                    a["unlabelled_visible"][b] += int(sum(t.visible[k] and not any(L[k] for L in labelled)
                                                          for k in range(len(t.visible))))
                    for j, k in enumerate(ids):
                        if not t.visible[k] or base == "onboarded":
                            continue
                        for f, on in miss_flags(k, t, used, labelled).items():
                            if on:
                                a["flags"][b][f][0] += 1
                                a["flags"][b][f][1] += int(not h[j])
        if progress:
            print(f"{name}: done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    for cfg in configs:
        a = acc[cfg]
        per_bin_scores = {}
        for b in BINS:
            by_obj = [mean_metrics([r for r in a["rows"][b] if r["object"] == o]) for o in objects
                      if any(r["object"] == o for r in a["rows"][b])]
            per_bin_scores[b] = {**{s: mean_metrics(by_obj)[s] for s in SCORES},
                                 "frames": len(a["rows"][b]), "mean_angle": float(np.mean(a["angles"][b])),
                                 "unlabelled_visible": a["unlabelled_visible"][b], "fp_hidden": a["fp_hidden"][b],
                                 "fp_other": a["fp_other"][b], "n_pred_kp": sum(r["n_pred_kp"] for r in a["rows"][b]),
                                 "tp_kp": sum(r["tp_kp"] for r in a["rows"][b]),
                                 "own_recall": a["own"][b][1] / a["own"][b][0] if a["own"][b][0] else math.nan,
                                 "own_n": a["own"][b][0]}
        res["configs"][cfg] = {"bins": per_bin_scores, "flags": a["flags"],
                               "median_ms": float(np.median(a["ms"])) if a["ms"] else math.nan}
    return res


def print_tables(res: dict) -> None:
    """Markdown tables: angle bin x scores per configuration; miss causes at 30-60 deg."""
    cfgs = list(res["configs"])
    print(f"seed {res['seed']}, objects {', '.join(res['objects'])}, {res['per_bin']} directions per bin\n")
    head = " | ".join(f"{c} R_KP | {c} P_KP | {c} R_KP own" for c in cfgs)
    print(f"| bin (deg) | mean angle | frames | {head} |")
    print("|---:|---:|---:|" + "---:|---:|---:|" * len(cfgs))
    for b in BINS:
        r0 = res["configs"][cfgs[0]]["bins"][b]
        cells = " | ".join(f"{res['configs'][c]['bins'][b]['R_KP']:.3f} | {res['configs'][c]['bins'][b]['P_KP']:.3f} | "
                           f"{res['configs'][c]['bins'][b]['own_recall']:.3f}" for c in cfgs)
        print(f"| {b} | {r0['mean_angle']:.1f} | {r0['frames']} | {cells} |")
    far = [b for b in BINS if b >= 30]
    for c in cfgs:
        bins = res["configs"][c]["bins"]
        mean = {s: float(np.nanmean([bins[b][s] for b in far])) for s in SCORES}
        print(f"\n{c}: 30-60 deg mean {' / '.join(f'{mean[s]:.3f}' for s in SCORES)} (R_KP / P_KP / R_INS / P_INS); "
              f"median detect {res['configs'][c]['median_ms']:.0f} ms; at 30-60 deg {sum(bins[b]['n_pred_kp'] for b in far)} "
              f"keypoints predicted, {sum(bins[b]['n_pred_kp'] - bins[b]['tp_kp'] for b in far)} false: "
              f"{sum(bins[b]['fp_hidden'] for b in far)} where a hidden keypoint of theirs projects, "
              f"{sum(bins[b]['fp_other'] for b in far)} on another keypoint; visible keypoints no support view labels "
              f"{sum(bins[b]['unlabelled_visible'] for b in BINS)}")
    print("\nmiss causes, 30-60 deg (visible keypoints with the flag: n, missed, miss rate)\n")
    print("| cause | " + " | ".join(f"{c} n | {c} missed | {c} rate" for c in cfgs) + " |")
    print("|---|" + "---:|---:|---:|" * len(cfgs))
    for f in FLAGS:
        cells = []
        for c in cfgs:
            n = sum(res["configs"][c]["flags"][b][f][0] for b in far)
            miss = sum(res["configs"][c]["flags"][b][f][1] for b in far)
            cells.append(f"{n} | {miss} | {miss / n:.2f}" if n else "0 | 0 | -")
        print(f"| {f} | " + " | ".join(cells) + " |")


def main(argv: list[str] | None = None) -> int:
    from sim_scenes.objects import OBJECTS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=TUNING_SEED)
    p.add_argument("--objects", default=",".join(OBJECTS))
    p.add_argument("--per-bin", type=int, default=4)
    p.add_argument("--configs", default="one,card")
    p.add_argument("--onboarded", default=None, metavar="DIR", help="robot.onboard folders per object (bench/onboarding.py "
                   "--out DIR): the 'onboarded' configuration")
    p.add_argument("--json-out")
    a = p.parse_args(argv)
    try:
        objects = [o for o in a.objects.split(",") if o]
        bad = [o for o in objects if o not in OBJECTS]
        if bad:
            raise AnyOKPError(f"unknown object '{bad[0]}': use some of {', '.join(OBJECTS)}")
        if not 1 <= a.per_bin <= 8:
            raise AnyOKPError(f"--per-bin {a.per_bin}: give 1 to 8 directions")
        configs = [c for c in a.configs.split(",") if c]
        for c in configs:
            parse_config(c)
        if "onboarded" in configs and not a.onboarded:
            raise AnyOKPError("the 'onboarded' configuration needs --onboarded DIR (robot.onboard folders per object)")
        if a.onboarded and "onboarded" not in configs:
            configs.append("onboarded")
        if a.onboarded:
            missing = [o for o in objects if not (Path(a.onboarded) / o / "prototypes.okp").is_file()]
            if missing:
                raise AnyOKPError(f"no onboarded card for '{missing[0]}' in '{a.onboarded}': run bench/onboarding.py "
                                  f"--out {a.onboarded}, or leave it out with --objects")
        res = run(a.seed, objects, configs, a.per_bin, onboarded_dir=Path(a.onboarded) if a.onboarded else None)
    except AnyOKPError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print_tables(res)
    if a.json_out:
        atomic_write_json(a.json_out, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
