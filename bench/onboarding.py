"""CAD-free onboarding in sim, per object: keypoints_3d error against the true 3D keypoints after a rigid alignment,
and pick success with the onboarded card + prototypes next to the exact card, on the same seeds.

    python bench/onboarding.py [--objects drill hammer] [--views 6] [--placements 2] [--scales 1,0.75] [--rotations 0,-45,45] [--working-views 6] [--trials 20] [--seed0 1000]
                               [--out DIR] [--scene-seeds 0 23 41] [--no-picks] [--cards both|exact|onboarded] [--reuse] [--own-grasp]

Each --scene-seeds value onboards the object once more in that scene (its yaw and appearance); picks use the first.

Onboarding uses only the first view's projected keypoints (the stand-in for a user's clicks), with
--drop-unconfirmed (a keypoint no second view confirms is left out, as a user told so would rerun); the grasp handed to
the onboarded card is the exact card's grasp expressed in the onboarded frame (through the same rigid alignment),
so the pick columns compare keypoints and prototypes, not a different choice of grasp point (`--own-grasp`: the
onboarded card's own grasp). The picks' pose errors are measured in the object's true frame: the onboarded card's
frame is mapped to it by the rigid alignment of its keypoints to the true ones, so both cards' errors compare.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import timm  # noqa: F401  (before any MuJoCo EGL context)

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

OBJECTS = ("drill", "watering_can", "paper_box", "screwdriver", "extinguisher", "hammer")


def true_alignment(card: dict, obj: str) -> tuple[np.ndarray, object]:
    """T_true_card (the card's keypoints rigidly aligned to the object's true ones, Kabsch) and the object model."""
    from robot.tasks.onboard import rigid_alignment
    from robot.tasks.sim_setup import object_model

    model = object_model(obj)
    idx = [list(model.keypoint_names).index(n) for n in card["keypoint_names"]]
    return rigid_alignment(np.asarray(card["keypoints_3d"], float), np.asarray(model.keypoints_3d)[idx]), model


def pose_matrix(p: dict) -> np.ndarray:
    """A card / summary pose {position, quaternion} as 4x4."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_quat(p["quaternion"]).as_matrix(), p["position"]
    return T


def pick_errors(summaries: list[dict], T_true_card: np.ndarray, grasp_card: np.ndarray) -> list[dict]:
    """Per pick with an estimate, its frame-consistent errors (robot.tasks.onboard.frame_consistent_error) against
    the target instance nearest the mapped estimate."""
    from robot.tasks.onboard import frame_consistent_error

    out = []
    for s in summaries:
        if not s.get("estimate_base") or not s.get("truth_targets_base"):
            continue
        T_est = pose_matrix(s["estimate_base"])
        origin = (T_est @ np.linalg.inv(T_true_card))[:3, 3]
        truths = [np.asarray(T) for T in s["truth_targets_base"]]
        T_true = min(truths, key=lambda T: np.linalg.norm(T[:3, 3] - origin))
        out.append(frame_consistent_error(T_est, T_true, T_true_card, grasp_card))
    return out


def gt_row(summary: dict) -> tuple[float, float]:
    """(mean, max) mm of the onboarded keypoints_3d against the truth after a rigid alignment."""
    gt = summary["ground_truth"]
    return gt["mean_mm"], gt["max_mm"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", nargs="+", default=list(OBJECTS))
    ap.add_argument("--views", type=int, default=9)
    ap.add_argument("--placements", type=int, default=1,
                    help="robot.onboard --placements: show the object this many times, turned ~180 deg between")
    ap.add_argument("--working-views", type=int, default=None,
                    help="robot.onboard --working-views: support views more at 1.35x the cap's distance, lower")
    ap.add_argument("--scales", default=None,
                    help="robot.onboard --scales: also learn every view scaled by these factors, e.g. 1,0.75")
    ap.add_argument("--rotations", default=None,
                    help="robot.onboard --rotations: also learn every view turned in-plane, e.g. 0,-45,45")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed0", type=int, default=1000)
    ap.add_argument("--scene-seeds", type=int, nargs="+", default=[0],
                    help="onboard each object in these scene seeds (picks use the first one's card)")
    ap.add_argument("--max-turn", type=float, default=None,
                    help="robot.onboard --max-turn: the stand-in user's largest turn of the object (default: its own)")
    ap.add_argument("--out", default=None, help="keep the onboarded folders here (default: a temp folder)")
    ap.add_argument("--backbone", default="effnet_lite0")
    ap.add_argument("--no-picks", action="store_true", help="onboard and score keypoints_3d only")
    ap.add_argument("--cards", choices=("both", "exact", "onboarded"), default="both",
                    help="which cards pick (default both; one of them to rerun just that column)")
    ap.add_argument("--reuse", action="store_true", help="keep objects already onboarded in --out (their summary JSON)")
    ap.add_argument("--own-grasp", action="store_true",
                    help="pick with the onboarded card's own grasp (default: the exact card's, mapped into its frame)")
    args = ap.parse_args()
    from anyokp import AnyOKP
    from anyokp.cli_io import log
    from pick_success import run_trials
    from robot.tasks.onboard_cli import main as onboard

    okp = AnyOKP(backbone=args.backbone)
    root = Path(args.out or tempfile.mkdtemp(prefix="onboard_bench_"))
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    for k, scene_seed in enumerate(args.scene_seeds):  # seed by seed: a run stopped early covers every object
        for obj in args.objects:
            rows.append(bench_one(args, okp, root, obj, scene_seed, picks=not args.no_picks and k == 0,
                                  onboard=onboard, run_trials=run_trials, log=log))
            log(f"bench row: {json.dumps({k: v for k, v in rows[-1].items() if not k.endswith('_errors')})}")
    print(f"\nOnboarding ({args.backbone}, {args.views} views asked x {args.placements} placement(s), picks on seeds {args.seed0}.."
          f"{args.seed0 + args.trials - 1}, nearest policy)\n")
    print("| object | scene seed | keypoints | second click | added off the line | left out | views used | kp3d mean mm "
          "| kp3d max mm | written > 5 mm off | pick exact card | pick onboarded | onboard s |")
    print("|---|---:|---:|---|---|---|---:|---:|---:|---|---:|---:|---:|")
    met = 0
    for r in rows:
        if "error" in r:
            print(f"| {r['object']} | {r['seed']} | exit {r['rc']}: {r['error']} | | | | | | | | | | |")
            continue
        met += r["mean_mm"] <= 2.0 and r["max_mm"] <= 5.0
        pct = lambda v: "" if np.isnan(v) else f"{100 * v:.0f} %"  # noqa: E731
        print(f"| {r['object']} | {r['seed']} | {r['keypoints']} | {', '.join(r['second']) or '-'} "
              f"| {', '.join(r['added']) or '-'} | {', '.join(r['dropped']) or '-'} | {r['views']} | {r['mean_mm']:.2f} | {r['max_mm']:.2f} "
              f"| {', '.join(r['off']) or '-'} "
              f"| {pct(r['exact'])} | {pct(r['onboarded'])} | {r['seconds']:.0f} |")
    print(f"\nwithin mean <= 2 mm and max <= 5 mm: {met} of {len(rows)} onboardings")
    picked = [r for r in rows if r.get("exact_errors") or r.get("onboarded_errors")]
    if picked:
        print("\nPose error of the picks' final estimates in the object's true frame (the onboarded card's frame "
              "mapped by the rigid alignment of its keypoints), mean / max over the picks with an estimate:\n")
        print("| object | card | picks | position mm | rotation deg | grasp point mm |")
        print("|---|---|---:|---:|---:|---:|")
        for r in picked:
            for col in ("exact", "onboarded"):
                e = r.get(f"{col}_errors") or []
                if e:
                    f = lambda k: f"{np.mean([x[k] for x in e]):.1f} / {np.max([x[k] for x in e]):.1f}"  # noqa: E731
                    print(f"| {r['object']} | {col} | {len(e)} | {f('position_mm')} | {f('rotation_deg')} "
                          f"| {f('grasp_mm')} |")
    return 0


def bench_one(args, okp, root: Path, obj: str, scene_seed: int, picks: bool, onboard, run_trials, log) -> dict:
    """Onboard `obj` in scene `scene_seed` (and with `picks`, pick with the exact and the onboarded card): a row."""
    d = root / (obj if scene_seed == 0 else f"{obj}_s{scene_seed}")
    js = d.with_suffix(".json")
    t0 = time.perf_counter()
    rc = 0
    if not (args.reuse and js.is_file() and (d / "card.yaml").is_file()):
        err = d.with_suffix(".err")
        import contextlib
        import io

        buf = io.StringIO()
        with contextlib.redirect_stderr(buf):
            rc = onboard(["--object", obj, "--out", str(d), "--views", str(args.views), "--overwrite", "--json",
                          str(js), "--drop-unconfirmed", "--seed", str(scene_seed), "--placements", str(args.placements),
                          *([] if args.max_turn is None else ["--max-turn", str(args.max_turn)]),
                          *([] if args.scales is None else ["--scales", args.scales]),
                          *([] if args.rotations is None else ["--rotations", args.rotations]),
                          *([] if args.working_views is None else ["--working-views", str(args.working_views)])])
        sys.stderr.write(buf.getvalue())
        err.write_text(buf.getvalue())
        if rc != 0:
            lines = [ln for ln in buf.getvalue().splitlines() if ln.startswith("error:")]
            return {"object": obj, "seed": scene_seed, "rc": rc, "error": lines[-1][7:] if lines else "see log"}
    t_on = time.perf_counter() - t0
    summ = json.loads(js.read_text())
    row = {"object": obj, "seed": scene_seed, "keypoints": len(summ["keypoints"]), "views": summ["views"],
           "mean_mm": gt_row(summ)[0], "max_mm": gt_row(summ)[1], "exact": float("nan"), "onboarded": float("nan"),
           "seconds": t_on, "second": summ.get("second_click", []), "added": summ.get("added_off_line", []),
           "dropped": summ.get("dropped", []),
           "off": [n for n, e in summ["ground_truth"]["per_keypoint_mm"].items() if e > 5.0]}
    if picks:
        # the exact card's grasp mapped into the onboarded frame (the pick compares perception, not grasps), unless
        # --own-grasp: then the onboarded card's own grasp
        import yaml

        card = yaml.safe_load((d / "card.yaml").read_text())
        T_true_card, model = true_alignment(card, obj)
        exact_grasp = np.asarray(model.grasp_pose, float)
        if not args.own_grasp:
            card["grasp"]["position"] = np.round((np.linalg.inv(T_true_card) @ exact_grasp)[:3, 3], 5).tolist()
        bench_card = d / "card_bench_grasp.yaml"  # beside card.yaml: its paths are relative to the card
        bench_card.write_text(yaml.safe_dump(card, sort_keys=False))
        cols = (("exact", None, np.eye(4), exact_grasp[:3, 3]),
                ("onboarded", str(bench_card), T_true_card, pose_matrix(card["grasp"])[:3, 3]))
        for col, path, T_tc, g in cols:
            if args.cards in ("both", col):
                rs = run_trials(okp, obj, args.trials, args.seed0, "nearest", (0, 0), False, log, card=path)
                row[col] = float(np.mean([s["cause"] is None for s in rs]))
                row[f"{col}_errors"] = pick_errors(rs, T_tc, g)
    return row


if __name__ == "__main__":
    sys.exit(main())
