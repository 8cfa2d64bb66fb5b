"""Pick success in sim over random seeds, per object: success rate, pose error at grasp, servo iterations, times.

    python bench/pick_success.py --trials 20 [--objects drill paper_box] [--backbone effnet_lite0]

Each trial builds a query scene with 2-4 instances (cycling) from its seed and runs the same episode as
`python -m robot.pick` (survey, choose nearest, PBVS, grasp, lift, verify against ground truth).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from types import SimpleNamespace

import numpy as np
import timm  # noqa: F401  (must load before any MuJoCo EGL context: triton's LLVM clashes with Mesa's otherwise)

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")


def run_trials(okp, obj: str, trials: int, seed0: int, policy: str, log) -> list[dict]:
    """One summary dict per trial (robot.pick's JSON summary)."""
    from robot.errors import RobotError
    from robot.pick import PickRun, setup_sim

    out = []
    for t in range(trials):
        args = SimpleNamespace(object=obj, scene_object=None, instances=2 + t % 3, seed=seed0 + t, distractors=0,
                               camera_file=None, handeye_file=None, dry_run=False)
        try:
            setup = setup_sim(args, okp, lambda s: None)
        except RobotError as e:
            out.append({"success": False, "reason": f"setup: {e}"})
            continue
        try:
            s = PickRun(setup, policy, 3, lambda s: None).run()
        finally:
            for close in setup.closers:
                close()
        out.append(s)
        gt = s.get("ground_truth", {})
        log(f"{obj} seed {args.seed} ({args.instances} inst): {'ok ' if s['success'] else 'FAIL'} "
            f"err {gt.get('pose_error_mm', float('nan')):.1f} mm {gt.get('pose_error_deg', float('nan')):.1f} deg, "
            f"{s.get('servo_iterations', 0)} servo, {s.get('sim_time_s', 0):.1f} s sim, {s['wall_time_s']:.1f} s wall"
            + ("" if s["success"] else f" ({s.get('reason', '')})"))
    return out


def table(results: dict[str, list[dict]]) -> str:
    """The Markdown table of the per-object aggregates (means over successful trials for the error columns)."""
    rows = ["| object | trials | success | pose error mm (mean / max) | pose error deg (mean / max) | servo iters "
            "| sim s | wall s |", "|---|---|---|---|---|---|---|---|"]
    for obj, rs in results.items():
        ok = [r for r in rs if r.get("success")]
        err = [r["ground_truth"]["pose_error_mm"] for r in rs if "pose_error_mm" in r.get("ground_truth", {})]
        deg = [r["ground_truth"]["pose_error_deg"] for r in rs if "pose_error_deg" in r.get("ground_truth", {})]
        it = [r.get("servo_iterations", 0) for r in rs if "servo_iterations" in r]
        sim = [r.get("sim_time_s", 0.0) for r in rs if "sim_time_s" in r]
        wall = [r.get("wall_time_s", 0.0) for r in rs if "wall_time_s" in r]
        f = lambda v: f"{np.mean(v):.1f} / {np.max(v):.1f}" if v else "-"  # noqa: E731
        m = lambda v: f"{np.mean(v):.1f}" if v else "-"  # noqa: E731
        rows.append(f"| {obj} | {len(rs)} | {100 * len(ok) / max(len(rs), 1):.0f} % | {f(err)} | {f(deg)} | {m(it)} "
                    f"| {m(sim)} | {m(wall)} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--objects", nargs="+", default=None, help="default: every sim object")
    p.add_argument("--backbone", default="effnet_lite0")
    p.add_argument("--seed0", type=int, default=1000, help="first seed (trials use seed0, seed0 + 1, ...)")
    p.add_argument("--instance", default="nearest")
    p.add_argument("--quiet", action="store_true", help="only the table")
    args = p.parse_args(argv)
    from anyokp import AnyOKP
    from anyokp.errors import AnyOKPError
    from robot.errors import RobotError
    from sim_scenes.objects import OBJECTS

    objects = args.objects or list(OBJECTS)
    unknown = [o for o in objects if o not in OBJECTS]
    if unknown or args.trials < 1:
        print(f"error: unknown object(s) {unknown}: choose from {', '.join(OBJECTS)}" if unknown
              else "error: --trials must be at least 1", file=sys.stderr)
        return 2
    log = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    try:
        okp = AnyOKP(backbone=args.backbone)
        t0 = time.perf_counter()
        results = {o: run_trials(okp, o, args.trials, args.seed0, args.instance, log) for o in objects}
    except (AnyOKPError, RobotError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"Pick success in sim, backbone {args.backbone}, policy {args.instance}, {args.trials} trial(s) per object "
          f"(seeds {args.seed0}..{args.seed0 + args.trials - 1}, 2-4 instances), {time.perf_counter() - t0:.0f} s\n")
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
