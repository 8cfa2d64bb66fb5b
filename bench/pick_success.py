"""Pick success in sim over random seeds, per object: success, survey instance recall, failures by cause, times.

    python bench/pick_success.py --trials 30 [--objects drill paper_box] [--index-policy random]
                                 [--distractors 0-2] [--clutter-trials 10] [--backbone effnet_lite0]

Each trial builds a query scene with 2-4 instances (cycling) from its seed and runs the same episode as
`python -m robot.pick` (survey, choose, PBVS, grasp, lift, verify against ground truth). With `--index-policy
random` each trial asks for a random valid left-to-right index (0 .. instances - 1, drawn from the seed; an instance
another lies across is not valid), so every instance must be found; `--clutter-trials N` adds N trials per object
with the instances in a touching row, or, for an object that allows it (the hammer), 2 of them one across the
other's grip (sim_scenes.scene.SceneConfig.clutter). A
trial succeeds when the pick is verified, the right instance rose and every other one moved less than 2 cm.
Survey instance recall = target instances found with a pose / target instances present.

Robot time (the sim clock) per pick, median and p90, beside the wall time: a first pick counts the survey before it.
`--clear` runs each trial as a clear-the-table run (`--instance all --place bin+shelf`): every instance picked and put
in the sim's bin, then on its shelf once the bin is full, each pick its own row entry (first pick / further picks), with the place accuracy (sim ground truth:
at rest within 2 cm and 10 deg of the place pose, upright). `--save FILE` writes the table's numbers as JSON;
`--check FILE` compares them with such a file (the last table) and exits 1 on a regression: a robot time median
more than 15 % up, or success more than 5 points down.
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
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # runs from a checkout without `pip install -e .`

CAUSES = ("not found", "pose refused", "grasp missed", "dropped", "place", "other")
#: A wrong index between two instances standing this close across (one behind the other) is an index tie
#: (robot.tasks.pick.PickRun.TIE_M: the pick warns about it); still a failure, counted apart in the table.
TIE_M = 0.01


#: Where a clear run puts what it picks: the sim's bin, then, once it is full, its shelf.
CLEAR_PLACE = "bin+shelf"


#: Another object moving this far (m) during a pick makes it a failure, whatever the pick itself reported.
MOVED_M = 0.02


def failure_cause(s: dict) -> str | None:
    """None for a success, else one of CAUSES, from a pick summary."""
    gt = s.get("ground_truth", {})
    if s.get("success") and gt.get("others_moved_max_m", 0.0) < MOVED_M:
        return None
    reason = s.get("reason", "")
    if s.get("success"):
        return "other"  # lifted, but another instance moved 2 cm or more
    if "no instance with a valid pose" in reason or (s.get("detected", 0) and not s.get("with_pose", 0)):
        return "pose refused"
    if "found" in reason and "no instance" in reason or "out of range" in reason or "not seen again" in reason:
        return "not found"
    if "came to rest" in reason or "way down to the place" in reason or "place" in reason and "full" in reason:
        return "place"
    if "blocked" in reason and "short of the grasp" in reason:
        return "grasp missed"  # the arm met something on the way down and backed off
    if "not held" in reason or "rose only" in reason or "lift reached only" in reason:
        return "grasp missed" if gt.get("chosen_lift_m", 0.0) < 0.01 else "dropped"
    return "other"


def trial_args(obj: str, t: int, seed: int, distractors: tuple[int, int], clutter: bool,
               card: str | None = None) -> SimpleNamespace:
    lo, hi = distractors
    return SimpleNamespace(object=obj, scene_object=None, card=card, instances=(2 + t % 2) if clutter else 2 + t % 3,
                           seed=seed, distractors=lo + t % (hi - lo + 1), clutter=clutter, camera_file=None,
                           handeye_file=None, dry_run=False)


def run_trials(okp, obj: str, trials: int, seed0: int, policy: str, distractors: tuple[int, int], clutter: bool,
               log, card: str | None = None, first: int = 0, clear: bool = False) -> list[dict]:
    """One summary dict per trial (robot.pick's JSON summary, plus the policy asked for and the failure cause);
    trials first .. first + trials - 1, so a run can be extended with the very trials a longer run would add."""
    from anyokp.cli_io import progress
    from robot.errors import RobotError
    from robot.tasks.pick import PickRun, setup_sim
    from robot.tasks.place import parse_place

    out = []
    for t in progress(range(first, first + trials), desc=f"{obj}{' clutter' if clutter else ''}", unit="trial"):
        seed = seed0 + t + (50000 if clutter else 0)
        args = trial_args(obj, t, seed, distractors, clutter, card)
        pol = policy
        try:
            setup = setup_sim(args, okp, lambda s: None)
        except RobotError as e:
            out.append({"success": False, "reason": f"setup: {e}", "cause": "other", "policy_asked": pol})
            continue
        if policy == "random":
            valid = valid_indices(setup.truth(), setup.card.size)
            pol = str(valid[int(np.random.default_rng(seed).integers(len(valid)))])
        place = parse_place(CLEAR_PLACE, setup.places) if clear else None
        targets0 = [T for T, is_t in setup.truth() if is_t]  # the true poses before the pick (frame-consistent errors)
        try:
            s = PickRun(setup, "all" if clear else pol, 3, lambda s: None, place=place).run()
        finally:
            for close in setup.closers:
                close()
        s["cause"], s["policy_asked"] = failure_cause(s), "all" if clear else pol
        s["seed"] = seed
        s["truth_targets_base"] = [np.asarray(T).tolist() for T in targets0]
        out.append(s)
        if clear:
            for pk in s.get("picks", []):
                pk["cause"] = failure_cause(pk)
                pl = pk.get("place", {}).get("ground_truth", {})
                log(f"{obj} seed {seed} pick {pk['pick'] + 1}/{len(s['picks'])}: "
                    f"{'ok ' if pk['cause'] is None else 'FAIL'} {pk['robot_time_s']:.1f} s robot"
                    + (f" ({pk['with_survey_s']:.1f} s with the survey)" if "with_survey_s" in pk else "")
                    + (f", placed {pl['error_mm']:.0f} mm {pl['yaw_error_deg']:.0f} deg" if pl else "")
                    + ("" if pk["cause"] is None else f" ({pk['cause']}: {failure_text(pk)})"))
            continue
        gt = s.get("ground_truth", {})
        log(f"{obj}{' clutter' if clutter else ''} seed {seed} ({args.instances} inst, {args.distractors} distr, "
            f"policy {pol}): {'ok ' if s['cause'] is None else 'FAIL'} found {gt.get('survey_found', '?')}/"
            f"{gt.get('targets', '?')} (+{gt.get('survey_false', 0)} false), err {gt.get('pose_error_mm', float('nan')):.1f} mm, "
            f"{s.get('survey', {}).get('views', 0)} views {s.get('survey', {}).get('relooks', 0)} re-looks "
            f"({s.get('survey', {}).get('blocked', 0)} blocked on the way down), "
            f"{s.get('survey', {}).get('posed_by_views', 0)} posed by the views together, "
            f"{s.get('wall_time_s', 0):.1f} s wall"
            + ("" if s["cause"] is None else f" ({s['cause']}: {failure_text(s)})"))
    return out


def valid_indices(truth: list[tuple[np.ndarray, bool]], size: np.ndarray) -> list[int]:
    """The left-to-right indices (ground truth, base frame -y) of the target instances that nothing lies across: an
    instance under another one (whose origin stands over 1 cm higher, footprints overlapping) is no valid pick; the
    pick refuses it. Without such a pile, every index 0 .. targets - 1."""
    from robot.geometry.footprint import footprint_overlap

    poses = [T for T, _ in truth]
    targets = sorted((i for i, (_, is_t) in enumerate(truth) if is_t), key=lambda i: -float(poses[i][1, 3]))
    return [k for k, i in enumerate(targets)
            if not any(j != i and poses[j][2, 3] > poses[i][2, 3] + 0.01
                       and footprint_overlap(poses[j], poses[i], size) > 0.02 for j in range(len(poses)))]


def failure_text(s: dict) -> str:
    """The failed trial's reason for the log: the pick's own, or the knocked neighbour the pick could not see."""
    moved = s.get("ground_truth", {}).get("others_moved_max_m", 0.0)
    if s.get("success") and moved >= MOVED_M:
        return f"the chosen instance was lifted, but another object moved {100 * moved:.1f} cm"
    return s.get("reason", "")


def pct(values: list[float], q: float) -> float:
    """The q-th percentile (numpy's linear one), nan for no values."""
    return float(np.percentile(values, q)) if values else float("nan")


def timing_rows(results: dict[tuple[str, str], list[dict]]) -> dict:
    """Per object and set: picks, success, robot time per pick (first: with the survey; further: in a clear run),
    median and p90, median wall time per trial, place accuracy; the numbers `--save` writes and `--check` reads."""
    out = {}
    for (obj, kind), rs in results.items():
        picks = [(pk, k == 0) for r in rs for k, pk in enumerate(r.get("picks", []))] or [(r, True) for r in rs]
        first = [pk.get("with_survey_s", pk.get("sim_time_s")) for pk, f in picks if f and pk.get("cause") is None]
        further = [pk["robot_time_s"] for pk, f in picks if not f and pk.get("cause") is None]
        places = [pk["place"]["ground_truth"] for pk, _ in picks if pk.get("place", {}).get("ground_truth")]
        wall = [r["wall_time_s"] for r in rs if "wall_time_s" in r]
        ok = sum(pk.get("cause") is None for pk, _ in picks)
        # a clear run that never found an instance left it on the table: a failed pick too
        n = sum(max(len(r["picks"]), r.get("ground_truth", {}).get("targets", 0)) if "picks" in r else 1 for r in rs)
        out[f"{obj} / {kind}"] = {
            "picks": n, "success": round(ok / max(n, 1), 4),
            "first_median_s": round(float(np.median(first)), 2) if first else None,
            "first_p90_s": round(pct(first, 90), 2) if first else None,
            "further_median_s": round(float(np.median(further)), 2) if further else None,
            "further_p90_s": round(pct(further, 90), 2) if further else None,
            "wall_median_s": round(float(np.median(wall)), 1) if wall else None,
            "place_ok": round(sum(p["ok"] for p in places) / len(places), 4) if places else None,
            "place_error_mm_median": round(float(np.median([p["error_mm"] for p in places])), 1) if places else None,
            "place_yaw_deg_median": round(float(np.median([p["yaw_error_deg"] for p in places])), 1) if places else None,
            "seeds": sorted({r.get("seed") for r in rs if r.get("seed") is not None})}
    return out


def timing_table(rows: dict) -> str:
    """The Markdown table of `timing_rows`."""
    def f(v, fmt="{:.1f}"):
        return "-" if v is None else fmt.format(v)

    lines = ["| object / set | picks | success | robot s first (median / p90) | robot s further (median / p90) "
             "| wall s per trial (median) | placed ok | place error mm / deg (median) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['picks']} | {100 * r['success']:.0f} % | {f(r['first_median_s'])} / "
                     f"{f(r['first_p90_s'])} | {f(r['further_median_s'])} / {f(r['further_p90_s'])} | "
                     f"{f(r['wall_median_s'])} | " + ("-" if r["place_ok"] is None else f"{100 * r['place_ok']:.0f} %")
                     + f" | {f(r['place_error_mm_median'], '{:.0f}')} / {f(r['place_yaw_deg_median'])} |")
    return "\n".join(lines)


def check_against(rows: dict, last: dict, time_tol: float = 0.15, success_tol: float = 0.05) -> list[str]:
    """Regressions of `rows` against the last table's: a robot time median more than time_tol up, or success more
    than success_tol down, per object and set both have."""
    out = []
    for name, r in rows.items():
        old = last.get(name)
        if old is None:
            continue
        for key in ("first_median_s", "further_median_s"):
            if r.get(key) is not None and old.get(key) and r[key] > (1 + time_tol) * old[key]:
                out.append(f"{name}: {key} {r[key]:.2f} s, was {old[key]:.2f} s (+{100 * (r[key] / old[key] - 1):.0f} %)")
        if r["success"] < old.get("success", 0.0) - success_tol:
            out.append(f"{name}: success {100 * r['success']:.0f} %, was {100 * old['success']:.0f} %")
    return out


def table(results: dict[tuple[str, str], list[dict]]) -> str:
    """The Markdown table: per object and set, success, survey recall, failures by cause, pose error, wall time."""
    rows = ["| object | set | trials | success | survey recall | false instances | not found | pose refused "
            "| grasp missed | dropped | place | other | of them index ties | pose error mm (mean / max) | median wall s |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for (obj, kind), rs in results.items():
        ok = [r for r in rs if r.get("cause") is None]
        gts = [r.get("ground_truth", {}) for r in rs]
        present = sum(g.get("targets", 0) for g in gts)
        found = sum(g.get("survey_found", 0) for g in gts)
        false = sum(g.get("survey_false", 0) for g in gts)
        err = [g["pose_error_mm"] for r, g in zip(rs, gts) if "pose_error_mm" in g and r.get("cause") is None]
        wall = [r["wall_time_s"] for r in rs if "wall_time_s" in r]
        causes = [sum(r.get("cause") == c for r in rs) for c in CAUSES]
        ties = sum(r.get("cause") == "other" and g.get("index_gap_m", 1.0) < TIE_M for r, g in zip(rs, gts))
        e = f"{np.mean(err):.1f} / {np.max(err):.1f}" if err else "-"
        rows.append(f"| {obj} | {kind} | {len(rs)} | {100 * len(ok) / max(len(rs), 1):.0f} % | "
                    f"{found / max(present, 1):.3f} | {false} | " + " | ".join(map(str, causes))
                    + f" | {ties} | {e} | " + (f"{np.median(wall):.1f} |" if wall else "- |"))
    return "\n".join(rows)


def parse_range(text: str) -> tuple[int, int]:
    """'0-2' -> (0, 2); '1' -> (1, 1)."""
    a, _, b = text.partition("-")
    lo, hi = int(a), int(b or a)
    if lo < 0 or hi < lo:
        raise ValueError(text)
    return lo, hi


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=20, help="trials per object (2-4 instances, cycling)")
    p.add_argument("--objects", nargs="+", default=None, help="default: every sim object")
    p.add_argument("--backbone", default="effnet_lite0")
    p.add_argument("--seed0", type=int, default=1000, help="first seed (trials use seed0, seed0 + 1, ...)")
    p.add_argument("--instance", default="nearest", help="the pick's policy when --index-policy is not random")
    p.add_argument("--index-policy", choices=("fixed", "random"), default="fixed",
                   help="random: each trial picks a random valid left-to-right index")
    p.add_argument("--distractors", default="0", help="distractors per scene, N or LO-HI (cycling), e.g. 0-2")
    p.add_argument("--clutter-trials", type=int, default=0, help="extra trials per object with touching instances")
    p.add_argument("--first-trial", type=int, default=0,
                   help="start at this trial (seed0 + N), e.g. to extend a --trials 10 run to 30 with --trials 20 "
                        "--first-trial 10")
    p.add_argument("--first-clutter-trial", type=int, default=0, help="the same for the clutter trials")
    p.add_argument("--clear", action="store_true", help="clear-the-table trials: every instance picked and put in "
                   "the sim's bin, then its shelf (--instance all --place bin+shelf); per-pick times, first and "
                   "further")
    p.add_argument("--save", metavar="FILE", help="write the timing table's numbers (JSON) to FILE")
    p.add_argument("--check", metavar="FILE", help="compare with a --save file (the last table): exit 1 on a timing "
                   "or success regression")
    p.add_argument("--quiet", action="store_true", help="only the table")
    args = p.parse_args(argv)
    from anyokp import AnyOKP
    from anyokp.errors import AnyOKPError
    from robot.errors import RobotError
    from sim_scenes.objects import OBJECTS

    objects = args.objects or list(OBJECTS)
    unknown = [o for o in objects if o not in OBJECTS]
    try:
        distractors = parse_range(args.distractors)
    except ValueError:
        print(f"error: --distractors '{args.distractors}': give N or LO-HI, e.g. 0-2", file=sys.stderr)
        return 2
    if unknown or args.trials < 1 or args.clutter_trials < 0 or min(args.first_trial, args.first_clutter_trial) < 0:
        print(f"error: unknown object(s) {unknown}: choose from {', '.join(OBJECTS)}" if unknown
              else "error: --trials must be at least 1, --clutter-trials and the first trials at least 0",
              file=sys.stderr)
        return 2
    from anyokp.cli_io import log as stderr_log

    log = (lambda s: None) if args.quiet else stderr_log  # above the trials' progress bar
    policy = "random" if args.index_policy == "random" else args.instance
    try:
        okp = AnyOKP(backbone=args.backbone)
        t0 = time.perf_counter()
        results: dict[tuple[str, str], list[dict]] = {}
        for o in objects:
            results[(o, "clear" if args.clear else "2-4 inst")] = run_trials(
                okp, o, args.trials, args.seed0, policy, distractors, False, log, first=args.first_trial,
                clear=args.clear)
            if args.clutter_trials:
                results[(o, "clutter")] = run_trials(okp, o, args.clutter_trials, args.seed0, policy, distractors,
                                                     True, log, first=args.first_clutter_trial)
            log(table(results))  # the table so far: a long run that is stopped still leaves its numbers
    except (AnyOKPError, RobotError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    s0 = args.seed0 + args.first_trial
    print(f"Pick success in sim, backbone {args.backbone}, policy {policy}, {args.trials} trial(s) per object "
          f"(seeds {s0}..{s0 + args.trials - 1}, 2-4 instances, {args.distractors} distractors)"
          + (f" + {args.clutter_trials} clutter trial(s) (2-3 instances in a touching row, or one across another where "
             "the object allows it)" if args.clutter_trials
             else "") + f", {time.perf_counter() - t0:.0f} s\n")
    print(table(results))
    rows = timing_rows(results)
    print("\nRobot time per pick (sim clock; first = survey + pick" + (", each put in the bin or on the shelf" if args.clear else "")
          + "), wall time per trial on this machine:\n")
    print(timing_table(rows))
    if args.save:
        from anyokp.fileio import atomic_write_json

        atomic_write_json(args.save, rows)
    if args.check:
        import json

        try:
            last = json.loads(open(args.check, encoding="utf-8").read())
        except (OSError, ValueError) as e:
            print(f"error: --check '{args.check}' cannot be read ({type(e).__name__}): give a --save file", file=sys.stderr)
            return 2
        bad = check_against(rows, last)
        for line in bad:
            print(f"REGRESSION: {line}")
        if bad:
            return 1
        print(f"\nno regression against {args.check}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
