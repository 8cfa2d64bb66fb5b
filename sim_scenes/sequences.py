"""Moving sim sequences for tracking: 2-4 duplicates of one object slide on the table while the camera moves.

The instances stand in rows across the line of sight (row 0 in the middle, row -1 behind it, +1 in front of it,
-2 furthest): the one behind slides across the whole view, passing behind row 0's instance (occluded in the
image, untouched on the table), the one in front crosses in front of it the other way, the others drift; every
instance also turns a little. The camera orbits and bobs around the cluster. Rows are spaced by the instances'
footprints over their whole turn, so nothing collides. Ground truth per frame as in `sim_scenes.dataset` (same
layout, readable with `load_dataset`), plus each instance's GT identity ("instance", the same in every frame).

    python -m sim_scenes.sequences --out DIR --seed N [--objects screwdriver,hammer] [--frames 60] [--instances 2-4]
"""
from __future__ import annotations

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; must precede the first `import mujoco`

import argparse
import math
import shutil
import sys
from pathlib import Path

import mujoco
import numpy as np

from anyokp.errors import AnyOKPError
from anyokp.fileio import atomic_write_image, atomic_write_json, swap_dir_into_place

from . import scene as S
from .dataset import category_seed, parse_instances, pose_to_dict, write_support
from .render import Renderer, project_keypoints

#: The sequences' own format: 2, the ground truth of dataset format 2 (render.lenient_visibility) for their support
#: and frames, so the tracker's measured numbers stand; the accuracy dataset (format 3) uses the strict rule.
FORMAT_VERSION = 2
TURN_DEG = 10.0  # each instance turns by up to this much either way over a sequence
ROW_GAP = 0.06  # metres between the footprints of neighbouring rows (default; smaller: more overlap in the image)
PASS_HALF_M = 0.15  # the instance behind slides from -this to +this across the line of sight


def _extent(rect: np.ndarray, yaw0: float, axis: np.ndarray, turn: float) -> float:
    """Largest distance along `axis` (world xy) from the body origin to its footprint's corners, over yaw0 +- turn."""
    (x0, y0), (x1, y1) = rect
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    out = 0.0
    for yaw in np.linspace(yaw0 - turn, yaw0 + turn, 9):
        c, s = math.cos(yaw), math.sin(yaw)
        w = corners @ np.array([[c, s], [-s, c]])
        out = max(out, float(np.abs(w @ axis).max()))
    return out


class Motion:
    """Per-instance table motion: lateral position s(t) along `lateral`, a fixed row offset along `toward`, a turn."""

    def __init__(self, scene: S.Scene, rng: np.random.Generator, camera_azimuth_deg: float,
                 row_gap: float = ROW_GAP) -> None:
        m = scene.model
        self.scene = scene
        self.targets = scene.target_indices()
        a = math.radians(camera_azimuth_deg)
        self.toward = np.array([math.cos(a), math.sin(a)])  # from the cluster towards the camera, on the table
        self.lateral = np.array([-math.sin(a), math.cos(a)])
        self.qadr = [int(m.jnt_qposadr[m.body_jntadr[scene.instances[i].body_id]]) for i in self.targets]
        q0 = [scene.data.qpos[a_: a_ + 7].copy() for a_ in self.qadr]
        yaws = [math.atan2(scene.instance_pose(i)[1, 0], scene.instance_pose(i)[0, 0]) for i in self.targets]
        rect = S.footprint_rect(scene.object_model)
        n = len(self.targets)
        turn = math.radians(TURN_DEG)
        ext = [_extent(rect, y, self.toward, turn) for y in yaws]
        rows = [0, -1, 1, -2][:n]
        offs = {0: 0.0}
        offs[-1] = -(ext[0] + ext[1] + row_gap) if n > 1 else 0.0
        if n > 2:
            offs[1] = ext[0] + ext[2] + ROW_GAP
        if n > 3:
            offs[-2] = offs[-1] - (ext[1] + ext[3] + row_gap)
        self.centre = np.mean([q[:2] for q in q0], axis=0)
        self.z = [float(q[2]) for q in q0]
        self.quat0 = [q[3:7].copy() for q in q0]
        self.row = [offs[r] for r in rows]
        sgn = 1.0 if rng.random() < 0.5 else -1.0
        # lateral paths s(t), t in [0, 1]: behind: across the view; front: across the other way; the rest drift
        self.paths = [(sgn * -0.03, sgn * 0.03), (sgn * -PASS_HALF_M, sgn * PASS_HALF_M),
                      (sgn * 0.11, sgn * -0.11), (sgn * 0.08, sgn * -0.02)][:n]
        self.turns = [rng.uniform(-turn, turn) for _ in range(n)]
        self.radius = PASS_HALF_M + max(ext) + abs(min(self.row + [0.0]))

    def apply(self, t: float) -> None:
        """Put every instance where it is at time t in [0, 1] (a kinematic teleport, no physics)."""
        d = self.scene.data
        for j, a in enumerate(self.qadr):
            s0, s1 = self.paths[j]
            xy = self.centre + self.toward * self.row[j] + self.lateral * (s0 + (s1 - s0) * t)
            dq = np.zeros(4)
            mujoco.mju_axisAngle2Quat(dq, np.array([0.0, 0.0, 1.0]), self.turns[j] * (2 * t - 1))
            q = np.zeros(4)
            mujoco.mju_mulQuat(q, dq, self.quat0[j])
            d.qpos[a: a + 7] = [xy[0], xy[1], self.z[j], *q]
        mujoco.mj_forward(self.scene.model, d)

    def overlaps(self) -> bool:
        """True when two instances' geoms touch (the layout's check: never expected)."""
        return bool(self.scene.penetrations())


def camera_path(rng: np.random.Generator, centre: np.ndarray, radius: float, n: int, az_deg: float) -> list[np.ndarray]:
    """A camera orbiting +-15 deg around `az_deg`, elevation 38-52 deg, framing a cluster of `radius` (m)."""
    t = np.linspace(0.0, 1.0, n)
    ph = rng.uniform(0, 2 * np.pi, 3)
    sgn = 1.0 if rng.random() < 0.5 else -1.0
    az = az_deg + sgn * 15.0 * (2 * t - 1)
    el = 45.0 + 7.0 * np.sin(2 * np.pi * t + ph[0])
    hfov_half = math.atan(math.tan(math.radians(S.WRIST_FOVY_DEG) / 2) * S.CAMERA_WIDTH / S.CAMERA_HEIGHT)
    d = np.clip(radius / (0.8 * math.tan(hfov_half)) + 0.02 * np.sin(2 * np.pi * 1.5 * t + ph[1]), 0.35, 0.9)
    roll = 5.0 * np.sin(2 * np.pi * t + ph[2])
    return [S.orbit_pose(centre, float(az[i]), float(el[i]), float(d[i]), float(roll[i])) for i in range(n)]


def _frame_json(scene: S.Scene, kps: list[dict], image: str, width: int, height: int) -> dict:
    T_wc = scene.camera_pose("survey")
    T_cw = np.linalg.inv(T_wc)
    insts = [{"instance": int(kp["instance"]), "name": scene.instances[kp["instance"]].name,
              "keypoints": np.round(kp["uv"], 3).tolist(), "visible": [bool(v) for v in kp["visible"]],
              "depth": np.round(kp["depth"], 5).tolist(),
              "pose_camera": pose_to_dict(T_cw @ scene.instance_pose(kp["instance"]))} for kp in kps]
    return {"image": image, "width": width, "height": height, "K": scene.camera_K("survey", width, height).tolist(),
            "camera_pose": pose_to_dict(T_wc), "T_world_base": pose_to_dict(scene.T_world_base), "instances": insts,
            "distractors": [inst.object for inst in scene.instances if not inst.is_target]}


def render_moving(obj, seed: int, frames: int, n_instances: int, width: int = 640, height: int = 480,
                  distractors: int = 0, row_gap: float = ROW_GAP):
    """Yield (rgb, frame JSON) of one moving sequence (the scene seeded by `seed`)."""
    rng = np.random.default_rng(seed)
    sc = S.build_scene(S.SceneConfig(object=obj, n_instances=n_instances, seed=seed, distractors=distractors,
                                     yaw_range_deg=20.0, with_robot=False))
    sc.settle()
    centre3 = np.mean([sc.instance_pose(i)[:3, 3] for i in sc.target_indices()], axis=0)
    az = math.degrees(math.atan2(-centre3[1], -centre3[0]))  # the side the robot and the support view face
    motion = Motion(sc, rng, az, row_gap)
    look = np.array([*motion.centre, 0.04])
    poses = camera_path(rng, look, motion.radius, frames, az)
    with Renderer(sc, width, height) as r:
        for f, T in enumerate(poses):
            motion.apply(f / max(frames - 1, 1))
            if motion.overlaps():
                raise AnyOKPError(f"seed {seed}: instances of '{sc.object_model.name}' collide in frame {f}: "
                                  "this layout is a bug, report it with the seed")
            sc.set_survey_camera(T)
            rgb = r.rgb("survey")
            kps = project_keypoints(sc, "survey", width, height, renderer=r, strict=False)
            yield rgb, _frame_json(sc, kps, f"{f:03d}.png", width, height)


def write_moving_dataset(out: str | os.PathLike, seed: int = 0, objects: list[str] | None = None, frames: int = 60,
                         instances: tuple[int, int] = (2, 4), overwrite: bool = False, width: int = 640,
                         height: int = 480, progress: bool = True, row_gap: float = ROW_GAP) -> Path:
    """Write moving sequences in the `sim_scenes.dataset` layout (temp folder, then renamed into place)."""
    from .objects import OBJECTS, get_object

    out = Path(out)
    if not out.parent.is_dir():
        raise AnyOKPError(f"output folder '{out.parent}' does not exist: create it first or choose another --out")
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not overwrite)):
        raise AnyOKPError(f"'{out}' already exists: choose another --out or pass --overwrite")
    if frames < 2:
        raise AnyOKPError(f"--frames {frames}: a moving sequence needs at least 2 frames")
    if not 0.005 <= row_gap <= 0.3:
        raise AnyOKPError(f"--row-gap {row_gap}: give 0.005-0.3 m between the rows' footprints")
    names = list(objects) if objects else sorted(OBJECTS)
    models = [get_object(n) for n in names]
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(models) * frames, desc="rendering", unit="frame")
    try:
        meta = {"format": FORMAT_VERSION, "kind": "moving", "seed": int(seed), "objects": names, "width": width,
                "height": height, "camera": "survey (wrist-camera intrinsics, moving)", "row_gap": row_gap, "categories": {}}
        lo, hi = instances
        for obj in models:
            cseed = category_seed(seed, obj.name)
            n_inst = int(np.random.default_rng(cseed).integers(lo, hi + 1))
            folder = tmp / obj.name
            (folder / "seq").mkdir(parents=True)
            sup = write_support(obj, folder, cseed + 1, width, height, strict=False)
            for f, (rgb, fj) in enumerate(render_moving(obj, cseed, frames, n_inst, width, height, row_gap=row_gap)):
                atomic_write_image(folder / "seq" / fj["image"], rgb)
                atomic_write_json(folder / "seq" / f"{f:03d}.json", fj)
                if bar is not None:
                    bar.update(1)
            meta["categories"][obj.name] = {"frames": frames, "instances": n_inst, "scene_seed": cseed, "support": sup}
        meta["frame_counts"] = {k: v["frames"] for k, v in meta["categories"].items()}
        atomic_write_json(tmp / "dataset.json", meta)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    return swap_dir_into_place(tmp, out)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; errors print one line and exit 2."""
    ap = argparse.ArgumentParser(prog="python -m sim_scenes.sequences", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder to create")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objects", default=None, help="comma-separated object names (default: all)")
    ap.add_argument("--frames", type=int, default=60, help="frames per object")
    ap.add_argument("--instances", default="2-4", help="duplicates per scene: N or LO-HI (2-4), drawn by seed")
    ap.add_argument("--row-gap", type=float, default=ROW_GAP, help=f"metres between rows' footprints (default {ROW_GAP})")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing folder")
    args = ap.parse_args(argv)
    try:
        lo, hi = parse_instances(args.instances)
        if lo < 2:
            raise AnyOKPError(f"--instances '{args.instances}': a tracking sequence needs 2-4 duplicates")
        objs = [o.strip() for o in args.objects.split(",") if o.strip()] if args.objects else None
        out = write_moving_dataset(args.out, args.seed, objs, args.frames, (lo, hi), args.overwrite, row_gap=args.row_gap)
    except AnyOKPError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
