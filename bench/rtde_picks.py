"""Picks through the hardware path (robot.pick --backend rtde -> ur_rtde -> the virtual UR controller) against the sim
backend's pick on the same scene: success and pose error of each, the rtde path's judged by the controller's ground
truth (its control endpoint, never seen by the pick).

`python -m bench.rtde_picks [--scenes drill:3:0:0,hammer:2:1:1] [--camera-quality Q] [--out results.json]`:
OBJECT:INSTANCES:SEED:INDEX. The virtual controller's wrist camera streams lossless JPEG by default (the pixels the
sim backend sees); with `--camera-quality 1-100` it streams lossy JPEG, as an IP camera would, and each scene is
also picked by the sim backend with its frames through the same JPEG (`robot.pick --camera-jpeg`), so that the
codec's share of a difference shows apart from the hardware path's.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SCENES = ["drill:3:0:0", "drill:2:1:1", "watering_can:3:0:0", "watering_can:4:2:2", "paper_box:2:0:1",
          "paper_box:3:1:0", "screwdriver:3:0:1", "screwdriver:4:1:0", "extinguisher:2:0:0", "extinguisher:3:1:2",
          "hammer:3:0:0", "hammer:2:1:1"]
PICK_TIMEOUT_S = 1200


def parse_scene(text: str) -> tuple[str, int, int, int]:
    """'OBJECT:INSTANCES:SEED:INDEX' -> its parts."""
    obj, n, seed, idx = text.split(":")
    return obj, int(n), int(seed), int(idx)


def judge(truth0: dict, truth1: dict, summary: dict, index: int) -> dict:
    """robot.pick's ground-truth rules on the controller's truth: the target nearest the estimate, its pose error,
    its lift, and whether it is the index-th target from the left."""
    from robot.motion.controller import pose_error

    est = summary.get("estimate_base") or (summary.get("chosen") or {}).get("pose_base")
    targets = [i for i, d in enumerate(truth0["instances"]) if d["is_target"]]
    out = {"success": bool(summary.get("success")), "reason": summary.get("reason")}
    if est is None or not targets:
        out["success"] = False
        return out
    from scipy.spatial.transform import Rotation

    T_est = np.eye(4)
    T_est[:3, :3] = Rotation.from_quat(est["quaternion"]).as_matrix()
    T_est[:3, 3] = est["position"]
    T0 = {i: np.asarray(truth0["instances"][i]["T_base"]) for i in targets}
    i = min(targets, key=lambda j: np.linalg.norm(T0[j][:3, 3] - T_est[:3, 3]))
    dm, dr = pose_error(T0[i], T_est)
    lift = float(np.asarray(truth1["instances"][i]["T_base"])[2, 3] - T0[i][2, 3])
    rank = sorted(targets, key=lambda j: -T0[j][1, 3]).index(i)
    out.update({"pose_error_mm": round(1000 * dm, 2), "pose_error_deg": round(float(np.degrees(dr)), 2),
                "chosen_lift_m": round(lift, 4), "chosen_left_to_right": rank})
    if out["success"] and (lift < 0.10 or rank != index):
        out["success"] = False
        out["reason"] = "ground truth: " + ("lifted too little" if lift < 0.10 else f"picked index {rank}")
    return out


def sim_pick(obj: str, n: int, seed: int, idx: int, folder: Path, jpeg: int | None = None) -> dict:
    """The sim backend's pick on the scene (its own ground truth); with `jpeg`, its frames through JPEG at that
    quality as the virtual controller's camera stream sends them (robot.pick --camera-jpeg)."""
    tag = "sim" if jpeg is None else "sim_jpeg"
    out = folder / f"{tag}.json"
    subprocess.run([sys.executable, "-m", "robot.pick", "--object", obj, "--instances", str(n), "--seed", str(seed),
                    "--instance", str(idx), "--json", str(out)] + ([] if jpeg is None else ["--camera-jpeg", str(jpeg)]),
                   stdout=subprocess.DEVNULL, stderr=open(folder / f"{tag}.err", "w"), timeout=PICK_TIMEOUT_S,
                   check=False)
    s = json.loads(out.read_text()) if out.is_file() else {}
    gt = s.get("ground_truth", {})
    return {"success": bool(s.get("success")), "pose_error_mm": gt.get("pose_error_mm"),
            "pose_error_deg": gt.get("pose_error_deg"), "reason": s.get("reason"), "time_s": s.get("sim_time_s")}


def rtde_pick(obj: str, n: int, seed: int, idx: int, folder: Path, host: str, quality: int | str) -> dict:
    """Start the virtual controller on `host` (its camera at JPEG `quality`), pick through ur_rtde, judge by the
    controller's truth."""
    from robot.virtual_ur.control import send

    vc = subprocess.Popen([sys.executable, "-m", "robot.virtual_ur", "--host", host, "--out", str(folder), "--card",
                           "--object", obj, "--instances", str(n), "--seed", str(seed),
                           "--camera-quality", str(quality)],
                          stdout=subprocess.PIPE, stderr=open(folder / "vc.err", "w"), text=True)
    try:
        ready = json.loads(vc.stdout.readline())
        port = ready["ports"]["control"]
        truth0 = send(host, port, "truth")
        t0 = time.monotonic()
        out = folder / "rtde.json"
        subprocess.run([sys.executable, "-m", "robot.pick", "--backend", "rtde", "--object", obj, "--robot-ip", host,
                        "--camera", ready["camera_url"], "--camera-file", ready["camera_file"],
                        "--handeye-file", ready["handeye_file"], "--card", ready["card"],
                        "--robot-config", ready["robot_config"], f"--workspace={ready['workspace']}",
                        "--instance", str(idx), "--json", str(out)], stdout=subprocess.DEVNULL,
                       stderr=open(folder / "rtde.err", "w"), timeout=PICK_TIMEOUT_S, check=False)
        truth1 = send(host, port, "truth")
        s = json.loads(out.read_text()) if out.is_file() else {"success": False, "reason": "no summary"}
        res = judge(truth0, truth1, s, idx)
        res["time_s"] = round(time.monotonic() - t0, 1)
        return res
    finally:
        vc.terminate()
        vc.wait(timeout=30)


def main(argv: list[str] | None = None) -> int:
    """Run the scenes; print a table and write the JSON."""
    p = argparse.ArgumentParser(prog="python -m bench.rtde_picks", description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default=",".join(SCENES), help="OBJECT:INSTANCES:SEED:INDEX,...")
    p.add_argument("--host", default="127.0.0.61", help="loopback address of the virtual controller")
    p.add_argument("--out", help="write the results JSON here (atomically)")
    p.add_argument("--camera-quality", default="lossless", metavar="Q",
                   help="the virtual camera's stream: lossless (default) or a JPEG quality 1-100 (then the sim is "
                        "also run through the same JPEG)")
    p.add_argument("--sim-results", metavar="JSON",
                   help="take the sim column from an earlier run's results of the same code (the sim pick is "
                        "deterministic: same scene, same code, same result); scenes it lacks are picked in sim")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from anyokp.errors import AnyOKPError
    from anyokp.fileio import atomic_write_json
    from anyokp.mjpeg import LOSSLESS, parse_quality

    try:
        quality = parse_quality(args.camera_quality)
    except AnyOKPError as e:
        p.error(str(e))
    lossy = quality != LOSSLESS
    earlier = {}
    if args.sim_results:
        earlier = {r["scene"]: r["sim"] for r in json.loads(Path(args.sim_results).read_text())["scenes"]}

    rows = []
    work = Path(tempfile.mkdtemp(prefix="rtde_picks_"))
    print("| scene | sim | sim pose err mm | sim, frames through JPEG: pose err mm | rtde | rtde pose err mm | "
          "diff to sim mm | diff to sim through JPEG mm |")
    print("|---|---|---:|---:|---|---:|---:|---:|")
    fmt = lambda v: "" if v is None else round(v, 2)  # noqa: E731
    for spec in args.scenes.split(","):
        obj, n, seed, idx = parse_scene(spec)
        folder = work / spec.replace(":", "_")
        folder.mkdir()
        sim = dict(earlier[spec], reused=True) if spec in earlier else sim_pick(obj, n, seed, idx, folder)
        sim_jpeg = sim_pick(obj, n, seed, idx, folder, quality) if lossy else {}
        rt = rtde_pick(obj, n, seed, idx, folder, args.host, quality)
        diff, diff_jpeg = (None if None in (rt.get("pose_error_mm"), s.get("pose_error_mm"))
                           else abs(rt["pose_error_mm"] - s["pose_error_mm"]) for s in (sim, sim_jpeg))
        rows.append({"scene": spec, "sim": sim, "sim_jpeg": sim_jpeg, "rtde": rt, "pose_error_diff_mm": diff,
                     "pose_error_diff_jpeg_mm": diff_jpeg})
        print(f"| {spec} | {'ok' if sim['success'] else 'FAIL'} | {sim.get('pose_error_mm')} | "
              f"{sim_jpeg.get('pose_error_mm', '')} | {'ok' if rt['success'] else 'FAIL'} | {rt.get('pose_error_mm')} | "
              f"{fmt(diff)} | {fmt(diff_jpeg)} |", flush=True)
    if args.out:
        atomic_write_json(args.out, {"camera_quality": quality, "scenes": rows})
    both = [r for r in rows if r["sim"]["success"]]
    within = lambda key: sum(r[key] is not None and r[key] <= 1.0 for r in both)  # noqa: E731
    print(f"rtde picked {sum(r['rtde']['success'] for r in both)}/{len(both)} of the scenes the sim picked; pose "
          f"error within 1 mm of the sim's on {within('pose_error_diff_mm')}/{len(both)}"
          + (f", of the sim's through the same JPEG on {within('pose_error_diff_jpeg_mm')}/{len(both)}" if lossy
             else "") + f" (camera stream: {'JPEG quality ' + str(quality) if lossy else 'lossless JPEG'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
