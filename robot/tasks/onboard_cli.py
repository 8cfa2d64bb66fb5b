"""`python -m robot.onboard --object NAME --out DIR`: a new object without CAD, from views the robot takes itself.

The command around robot.tasks.onboard's Onboarder: parse, check the output folder, set up sim or rtde
(robot.tasks.onboard_setups), run, write card.yaml, prototypes.okp, views/ and report.json atomically.
"""
from __future__ import annotations

import argparse
import os

import numpy as np
from pathlib import Path

from robot.errors import RobotError
from robot.io.preflight import add_check_arg, check_check_arg
from robot.tasks.onboard import OnboardConfig, Onboarder, card_dict, parse_grasp, rigid_alignment_error, write_outputs
from robot.tasks.onboard_posability import ROTATION_SIGMA_PX, SIGMA_PX, card_posability
from robot.tasks.onboard_setups import setup_rtde, setup_sim


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m robot.onboard", description=__doc__.splitlines()[0])
    p.add_argument("--object", required=True, help="the object's name (sim: one of the sim objects)")
    p.add_argument("--out", required=True, help="folder to write card.yaml, prototypes.okp, views/, report.json")
    p.add_argument("--backend", choices=("sim", "rtde"), default="sim")
    p.add_argument("--views", type=int, default=OnboardConfig.views, help="support views in all (default 9)")
    p.add_argument("--working-views", type=int, default=OnboardConfig.working_views,
                   help="support views more, taken once the keypoints are placed, 1.35x farther than the cap and "
                        "lower (elevation 45 deg, some 70), as the pick and a fixed camera see the object (default "
                        f"{OnboardConfig.working_views}; each view costs detect time)")
    p.add_argument("--grasp", default=None, help="suction grasp: x,y,z (object frame, m) or keypoint names joined "
                                                 "by + (straight down onto them); default: the flat patches of the "
                                                 "object's top measured from the views, nearest its centre-of-mass "
                                                 "estimate first (else over the keypoints' centroid, with a warning)")
    p.add_argument("--mass", type=float, default=None, help="the object's mass in kg (for the card)")
    p.add_argument("--max-lean-deg", type=float, default=0.0,
                   help="the card's max_lean_deg: > 0 when the object may lie across another of its kind (the pick "
                        "then also fits leaning poses; default 0)")
    p.add_argument("--rotations", default=None,
                   help="also learn every view turned in-plane by these angles, e.g. 0,-45,45 (the final prototypes "
                        "only; each copy costs detect time)")
    p.add_argument("--scales", default=None,
                   help="also learn every view scaled by these factors, e.g. 1,0.75 for a camera that will see the "
                        "object from ~1.3x farther than the onboarding views (each copy costs detect time)")
    p.add_argument("--seed", type=int, default=0, help="sim: scene seed (the object's yaw and appearance)")
    p.add_argument("--turn", type=float, default=None,
                   help="sim: turn the object by this many degrees about the vertical before the first view (default: "
                        "the stand-in user turns it, in 30 deg steps, to show the most keypoints face-on)")
    p.add_argument("--max-turn", type=float, default=180.0,
                   help="sim: the stand-in user's largest turn either way, in degrees (default 180)")
    p.add_argument("--support", action="append", help="rtde: support.json of the image taken at the first pose "
                   "(once per placement); when the file does not exist, the browser annotator opens on that image "
                   "and saves it there (default OUT_support.json, OUT_support_2.json, ...)")
    p.add_argument("--placements", type=int, default=OnboardConfig.placements,
                   help="show the object this many times, turned on the table in between (about 180 deg: its other "
                        "side), each with its own clicks and views; 2 keypoints clicked in every placement register "
                        "them (default 1)")
    p.add_argument("--annotate-port", type=int, default=8080, help="rtde: port of the annotator page (127.0.0.1)")
    p.add_argument("--click-timeout", type=float, default=900.0,
                   help="rtde: seconds the annotator page waits for a click it asks for (the first view's keypoints, "
                        "a second click) before the run ends with exit 2 naming it (default 900)")
    p.add_argument("--no-interactive", action="store_true",
                   help="rtde: never open the annotator page (a scripted run): a click that no file gives ends the run "
                        "with exit 2, naming the keypoint and the file to write")
    p.add_argument("--robot-ip")
    p.add_argument("--robot-config")
    p.add_argument("--camera")
    p.add_argument("--camera-file")
    p.add_argument("--handeye-file")
    p.add_argument("--table-z", type=float, default=None, help="rtde: table top height in the base frame (m)")
    p.add_argument("--backbone", default="effnet_lite0")
    from robot.arms.ur_models import add_robot_model_arg

    add_robot_model_arg(p)
    add_check_arg(p)
    p.add_argument("--dry-run", action="store_true", help="print the planned views, move nothing, write nothing")
    p.add_argument("--overwrite", action="store_true", help="replace an existing, non-empty --out folder")
    p.add_argument("--second-click-views", type=int, default=OnboardConfig.second_click_views,
                   help="where one view cannot fix a keypoint's depth, ask for its position in up to this many other "
                        "views (sim: the stand-in user answers; rtde: OUT_second_NAME_vNN.json or the annotator page) "
                        f"and place it by the two rays (default {OnboardConfig.second_click_views}; 0: never ask)")
    p.add_argument("--drop-unconfirmed", action="store_true",
                   help="leave out a clicked keypoint no second view confirms (default: stop with exit 2)")
    from anyokp.cli_io import add_json_argument
    from anyokp.recording.cli import add_record_args

    add_json_argument(p, "the onboarding summary")
    add_record_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    from anyokp.cli_io import check_json_argument, emit_result, log, run_cli
    from anyokp.errors import AnyOKPError

    args = build_parser().parse_args(argv)
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    from anyokp.recording.cli import check_record_args, close_recording, open_recorder
    from robot.io.recording import RobotRecording

    setup = rec = recording = None

    def body() -> int:
        nonlocal setup, rec, recording
        check_json_argument(args)
        check_record_args(args)
        if args.views < 2:
            raise RobotError("--views must be at least 2 (a keypoint needs 2 views to be triangulated)")
        check_check_arg(args)
        if args.placements < 1:
            raise RobotError(f"--placements {args.placements}: give 1 or more")
        if not 0 < args.click_timeout < 1e6:
            raise RobotError(f"--click-timeout {args.click_timeout}: give a number of seconds above 0")
        if args.support and len(args.support) > args.placements:
            raise RobotError(f"{len(args.support)} --support files for {args.placements} placement(s): give one per "
                             "placement (--placements)")
        out = Path(args.out)
        if not args.dry_run:
            if out.exists() and any(out.iterdir()) and not args.overwrite:
                raise RobotError(f"output folder '{out}' exists and is not empty: choose another --out or pass "
                                 "--overwrite")
            if not out.parent.is_dir():
                raise RobotError(f"the folder '{out.parent}' for --out does not exist: create it first")
        from anyokp import AnyOKP
        from anyokp.views import parse_rotations, parse_scales

        okp = AnyOKP(backbone=args.backbone)  # timm before any GL context (DESIGN.md sim facts)
        rotations = parse_rotations(args.rotations) if args.rotations else ()
        scales = parse_scales(args.scales) if args.scales else (1.0,)
        rec = open_recorder(args, log, {"command": "robot.onboard", "object": args.object, "backend": args.backend})
        recording = RobotRecording(rec) if rec is not None else None
        setup = (setup_sim(args, log, recording.frame if recording else None) if args.backend == "sim"
                 else setup_rtde(args, log))
        if not 0.0 <= args.max_lean_deg <= 45.0:
            raise RobotError(f"--max-lean-deg {args.max_lean_deg}: give 0 (always upright) to 45 degrees")
        if args.second_click_views < 0:
            raise RobotError(f"--second-click-views {args.second_click_views}: give 0 or more")
        if args.working_views < 0:
            raise RobotError(f"--working-views {args.working_views}: give 0 or more")
        cfg = OnboardConfig(views=args.views, drop_unconfirmed=args.drop_unconfirmed, placements=args.placements,
                            scales=scales, rotations=rotations, working_views=args.working_views,
                            second_click_views=args.second_click_views)
        result = Onboarder(setup, okp, cfg, log, args.dry_run, recording).run()
        if args.dry_run:
            emit_result({"object": args.object, **result}, args.json)
            return 0
        alternatives, surface = [], []
        if args.grasp is None:  # suction grasps on the object's own flat top, nearest its centre of mass first
            from robot.tasks.onboard_grasp import grasps_from_views

            surface = grasps_from_views(result, setup.camera, setup.table_z)
        if surface:
            poses = [parse_grasp(",".join(f"{v:.6f}" for v in g.point), result["names"], result["keypoints_3d"])[0]
                     for g in surface]
            grasp, alternatives = poses[0], poses[1:]
            how = (f"on the measured top surface: a flat patch ({surface[0].flat_mm:.1f} mm) "
                   f"{1000 * surface[0].com_m:.0f} mm from the centre-of-mass estimate, {len(alternatives)} "
                   "alternative(s)")
        else:
            grasp, how = parse_grasp(args.grasp, result["names"], result["keypoints_3d"])
            if args.grasp is None:
                log("warning: no flat patch as large as the suction pad was measured on the object's top: the grasp "
                    "falls back to the keypoints' centroid, which may not hold; give --grasp")
        log(f"grasp: {how}")
        card = card_dict(args.object, result, grasp, args.mass)
        if alternatives:
            card["grasp_alternatives"] = [card_dict(args.object, result, T, None)["grasp"] for T in alternatives]
        result["surface_grasps"] = [{"position": np.round(g.point, 5).tolist(), "flat_mm": round(g.flat_mm, 2),
                                     "from_com_mm": round(1000 * g.com_m, 1), "patch_points": g.n_points}
                                    for g in surface]
        if args.max_lean_deg > 0:
            card["max_lean_deg"] = float(args.max_lean_deg)
        pos = card_posability(card, setup.camera)
        log(f"posability: upright fit {pos.upright_mm:.1f} mm / {pos.upright_deg:.1f} deg at the grasp (1 sigma at "
            f"{SIGMA_PX:.0f} px), rotation {pos.rotation_deg:.1f} deg (at {ROTATION_SIGMA_PX:.0f} px; the servo's "
            "distance, worst view)")
        if not pos.ok:
            raise RobotError(f"{pos.problem}; nothing written")
        result["posability"] = pos.to_json()
        summary = {"object": args.object, "out": str(out), "views": len(result["views"]),
                   "keypoints": {n: result["report"][n] for n in result["names"]}, "grasp": how,
                   "placements": result["placements"], "posability": pos.to_json(),
                   "surface_grasps": result["surface_grasps"],
                   "second_click": [n for n in result["names"] if result["report"][n]["method"] == "second click"],
                   "added_off_line": [n for n in result["names"]
                                      if result["report"][n]["method"] == "added off the line"],
                   "dropped": result["dropped"], "refused": result.get("refused", {})}
        if setup.truth_keypoints is not None:
            true = setup.truth_keypoints()
            from robot.tasks.sim_setup import object_model

            names = list(object_model(args.object).keypoint_names)
            idx = [names.index(n) for n in result["names"]]
            err = rigid_alignment_error(result["keypoints_3d"], true[idx])
            result["truth"] = summary["ground_truth"] = {
                "mean_mm": round(1000 * float(err.mean()), 3), "max_mm": round(1000 * float(err.max()), 3),
                "per_keypoint_mm": {n: round(1000 * float(e), 3) for n, e in zip(result["names"], err)}}
            log(f"ground truth: keypoints_3d after rigid alignment: mean {1000 * err.mean():.2f} mm, "
                f"max {1000 * err.max():.2f} mm")
        write_outputs(out, card, result, args.overwrite)
        log(f"onboarded '{args.object}': {len(result['names'])} keypoints from {len(result['views'])} views -> {out}")
        if rec is not None:
            summary.update(close_recording(rec, recording, summary, log))
            rec = None
        emit_result(summary, args.json)
        return 0

    def stop() -> None:
        if setup is not None:
            setup.backend.stop()

    try:
        from robot.errors import RobotFault

        return run_cli(body, (RobotError, AnyOKPError), on_interrupt=stop, cell_errors=(RobotFault,))
    finally:
        if rec is not None:  # a run that stopped early: kept when the robot was recorded, else discarded
            rec.close(keep=recording is not None and recording.backend is not None)
        for close in (setup.closers if setup else []):
            try:
                close()
            except Exception:  # closing a dead connection must not hide the result
                pass
