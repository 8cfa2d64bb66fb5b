"""Sim evaluation datasets in the paper's style: per object, one support image in a clean scene (other lighting
and background) and a 50-frame query sequence from a camera moving around a cluttered table, with ground truth.

Layout: DIR/dataset.json, DIR/<object>/{support.png, support.json, support_mask.png, <object>.yaml, seq/NNN.png,
seq/NNN.json}. The query camera is the scene's free "survey" camera: the wrist camera's intrinsics moving like a
wrist camera would (0.35-0.6 m from the objects, varied elevation and azimuth) while the arm is parked out of view.

    python -m sim_scenes.dataset --out DIR --seed N [--objects drill,hammer] [--frames 50] [--instances 2-4] [--overwrite]
"""
from __future__ import annotations

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; must precede the first `import mujoco`

import argparse
import json
import math
import shutil
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from anyokp.cli_io import add_json_argument, check_json_argument, emit_result, log, run_cli
from anyokp.errors import AnyOKPError
from anyokp.fileio import atomic_write_image, atomic_write_json, swap_dir_into_place

from . import scene as S
from .render import Renderer, project_keypoints

#: 2: support rendered at SUPPORT_FILL (the query scale) instead of 75 % of the image; 3: a keypoint is visible only
#: where a pixel sees it (render.visibility), not up to 3 cm behind its own object's surface (the back of a box)
FORMAT_VERSION = 3
MIN_DISTANCE, MAX_DISTANCE = 0.35, 0.6


def pose_to_dict(T: np.ndarray) -> dict:
    """A 4x4 pose as {"position": [x, y, z], "quaternion": [x, y, z, w]} (the files' convention)."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(T[:3, :3], float).ravel())
    return {"position": [float(v) for v in T[:3, 3]], "quaternion": [float(q[1]), float(q[2]), float(q[3]), float(q[0])]}


def pose_from_dict(d: dict) -> np.ndarray:
    """Inverse of `pose_to_dict`."""
    import mujoco

    x, y, z, w = (float(v) for v in d["quaternion"])
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.array([w, x, y, z]) / math.sqrt(w * w + x * x + y * y + z * z))
    return S.make_pose(R.reshape(3, 3), d["position"])


def category_seed(seed: int, name: str) -> int:
    """A per-category scene seed that depends only on the dataset seed and the object name."""
    return int(np.random.SeedSequence([int(seed), zlib.crc32(name.encode())]).generate_state(1)[0])


def query_trajectory(rng: np.random.Generator, centre: np.ndarray, cluster_radius: float, n_frames: int,
                     azimuth_deg: float, sweep_deg: float = 35.0) -> list[np.ndarray]:
    """Smooth camera path around a cluster: azimuth sweeping +-sweep around `azimuth_deg`, elevation 32-72 deg,
    distance 0.35-0.6 m (far enough to keep the cluster in view), a wandering look-at point and a little roll."""
    t = np.linspace(0.0, 1.0, n_frames)
    ph = rng.uniform(0, 2 * np.pi, 5)
    direction = 1.0 if rng.random() < 0.5 else -1.0
    az = azimuth_deg + direction * sweep_deg * (2 * t - 1) + 8.0 * np.sin(2 * np.pi * t + ph[0])
    el = 52.0 + 20.0 * np.sin(2 * np.pi * rng.uniform(0.8, 1.6) * t + ph[1])
    vfov_half = math.radians(S.WRIST_FOVY_DEG) / 2
    d_fit = cluster_radius / (0.75 * math.tan(vfov_half))
    d0 = float(np.clip(d_fit, MIN_DISTANCE + 0.04, MAX_DISTANCE - 0.04))
    dist = np.clip(d0 + 0.04 * np.sin(2 * np.pi * 2 * t + ph[2]), MIN_DISTANCE, MAX_DISTANCE)
    look = centre[None, :] + 0.025 * np.stack([np.sin(2 * np.pi * t + ph[3]), np.cos(2 * np.pi * t + ph[4]),
                                                np.zeros_like(t)], axis=1)
    roll = 8.0 * np.sin(2 * np.pi * 1.3 * t + ph[2] + ph[3])
    return [S.orbit_pose(look[i], float(az[i]), float(el[i]), float(dist[i]), float(roll[i])) for i in range(n_frames)]


def _frame_json(scene: S.Scene, camera: str, kps: list[dict], image: str, width: int, height: int) -> dict:
    T_wc = scene.camera_pose(camera)
    T_cw = np.linalg.inv(T_wc)
    insts = []
    for kp in kps:
        i = kp["instance"]
        insts.append({
            "instance": int(i), "name": scene.instances[i].name,
            "keypoints": np.round(kp["uv"], 3).tolist(),
            "visible": [bool(v) for v in kp["visible"]],
            "depth": np.round(kp["depth"], 5).tolist(),
            "pose_camera": pose_to_dict(T_cw @ scene.instance_pose(i)),
        })
    return {"image": image, "width": width, "height": height,
            "K": scene.camera_K(camera, width, height).tolist(),
            "camera_pose": pose_to_dict(T_wc), "T_world_base": pose_to_dict(scene.T_world_base),
            "instances": insts,
            "distractors": [inst.object for inst in scene.instances if not inst.is_target]}


#: Support object size as a fraction of the image height. The query views (0.35-0.6 m, several instances) show
#: objects at about half the size of a 75 % support; a support at the query scale is what a user would take.
SUPPORT_FILL = 0.5


def write_support(obj, folder: Path, seed: int, width: int = 640, height: int = 480, fill: float = SUPPORT_FILL,
                  strict: bool = True) -> dict:
    """Render the clean support scene of one object: support.png, support.json, support_mask.png, the card
    (`strict`: which keypoints are visible, as `render.project_keypoints`)."""
    from .objects import write_card

    sc = S.build_scene(S.SceneConfig(object=obj, n_instances=1, seed=seed, support=True, with_robot=False))
    sc.settle()
    sc.set_survey_camera(S.support_camera_pose(sc, fill))
    with Renderer(sc, width, height) as r:
        rgb = r.rgb("survey")
        mask = (r.segmentation("survey") == 0).astype(np.uint8) * 255
        kp = project_keypoints(sc, "survey", width, height, renderer=r, strict=strict)[0]
    atomic_write_image(folder / "support.png", rgb)
    atomic_write_image(folder / "support_mask.png", np.repeat(mask[..., None], 3, axis=2))
    atomic_write_json(folder / "support.json", {
        "names": list(obj.keypoint_names), "keypoints": np.round(kp["uv"], 3).tolist(),
        "visible": [bool(v) for v in kp["visible"]], "mask": "support_mask.png",
        "K": sc.camera_K("survey", width, height).tolist(), "camera_pose": pose_to_dict(sc.camera_pose("survey")),
        "pose_camera": pose_to_dict(np.linalg.inv(sc.camera_pose("survey")) @ sc.instance_pose(0))})
    write_card(obj, folder / f"{obj.name}.yaml", None, "support.png", "support.json")
    return {"visible_keypoints": int(kp["visible"].sum()), "keypoints": len(kp["visible"])}


def write_sequence(obj, folder: Path, seed: int, frames: int, n_instances: int, distractors: int,
                   width: int = 640, height: int = 480, progress=None) -> dict:
    """Render one query sequence (seq/NNN.png + NNN.json) of `frames` views of a seeded cluttered scene."""
    rng = np.random.default_rng(seed)
    sc = S.build_scene(S.SceneConfig(object=obj, n_instances=n_instances, seed=seed, distractors=distractors))
    sc.set_arm_qpos(S.PARK_Q)
    sc.settle()
    targets = sc.target_indices()
    pts = np.concatenate([sc.keypoints_world(i) for i in targets])
    centre = pts.mean(axis=0)
    radius = float(np.linalg.norm(pts[:, :2] - centre[:2], axis=1).max())
    az_robot = math.degrees(math.atan2(-centre[1], -centre[0]))
    poses = query_trajectory(rng, centre, radius, frames, az_robot)
    seq = folder / "seq"
    seq.mkdir()
    visible_total, kp_total = 0, 0
    with Renderer(sc, width, height) as r:
        for f, T in enumerate(poses):
            sc.set_survey_camera(T)
            rgb = r.rgb("survey")
            kps = project_keypoints(sc, "survey", width, height, renderer=r)
            name = f"{f:03d}.png"
            atomic_write_image(seq / name, rgb)
            atomic_write_json(seq / f"{f:03d}.json", _frame_json(sc, "survey", kps, name, width, height))
            visible_total += int(sum(k["visible"].sum() for k in kps))
            kp_total += int(sum(k["visible"].size for k in kps))
            if progress is not None:
                progress.update(1)
    return {"frames": frames, "instances": n_instances, "distractors": distractors,
            "visible_fraction": visible_total / max(kp_total, 1)}


def parse_instances(text: str) -> tuple[int, int]:
    """'3' -> (3, 3); '2-4' -> (2, 4); within 1..4."""
    try:
        parts = [int(p) for p in str(text).split("-")]
    except ValueError:
        raise AnyOKPError(f"--instances '{text}' is not a number or a range like 2-4") from None
    lo, hi = (parts[0], parts[0]) if len(parts) == 1 else (parts[0], parts[1]) if len(parts) == 2 else (0, -1)
    if not 1 <= lo <= hi <= 4:
        raise AnyOKPError(f"--instances '{text}': give a number or range within 1-4, like 2-4")
    return lo, hi


def write_dataset(out: str | os.PathLike, seed: int = 0, objects: list[str] | None = None, frames: int = 50,
                  instances: tuple[int, int] = (2, 4), distractors: int = 1, overwrite: bool = False,
                  width: int = 640, height: int = 480, progress: bool = True) -> Path:
    """Write a whole dataset into `out` (built in a sibling temp folder, then moved into place, so an existing
    dataset is only replaced, whole, with overwrite=True). Returns the dataset folder."""
    from .objects import OBJECTS, get_object

    out = Path(out)
    if not out.parent.is_dir():
        raise AnyOKPError(f"output folder '{out.parent}' does not exist: create it first or choose another --out")
    if out.exists() and not out.is_dir():
        raise AnyOKPError(f"'{out}' is a file: choose a folder path for --out")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise AnyOKPError(f"'{out}' already exists and is not empty: choose another --out or pass --overwrite")
    if frames < 1:
        raise AnyOKPError(f"--frames {frames}: give at least 1 frame")
    names = list(objects) if objects else sorted(OBJECTS)
    models = [get_object(n) for n in names]
    lo, hi = instances
    n_dis = distractors if len(OBJECTS) > 1 else 0

    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    bar = None
    if progress:
        from anyokp.cli_io import progress as progress_bar

        bar = progress_bar(total=len(models) * frames, desc="rendering", unit="frame")
    try:
        meta = {"format": FORMAT_VERSION, "seed": int(seed), "objects": names, "width": width, "height": height,
                "camera": "survey (wrist-camera intrinsics, arm parked)", "support_fill": SUPPORT_FILL, "categories": {}}
        for obj in models:
            cseed = category_seed(seed, obj.name)
            n_inst = int(np.random.default_rng(cseed).integers(lo, hi + 1))
            folder = tmp / obj.name
            folder.mkdir()
            if bar is not None:
                bar.set_postfix_str(obj.name)
            sup = write_support(obj, folder, cseed + 1, width, height)
            info = write_sequence(obj, folder, cseed, frames, n_inst, n_dis, width, height, bar)
            meta["categories"][obj.name] = {**info, "scene_seed": cseed, "support": sup}
        meta["frame_counts"] = {k: v["frames"] for k, v in meta["categories"].items()}
        atomic_write_json(tmp / "dataset.json", meta)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    return swap_dir_into_place(tmp, out)


@dataclass
class GTFrame:
    """One query frame: its image, intrinsics, camera pose, and per target instance its visible keypoints
    {k: (u, v)} and its pose in the camera frame."""

    image: Path
    K: np.ndarray
    T_world_camera: np.ndarray
    instances: list[dict[int, tuple[float, float]]]
    poses: list[np.ndarray]
    raw: dict = field(repr=False, default_factory=dict)


@dataclass
class GTCategory:
    """One object's support (image, keypoint file, (K, 2) keypoints, names, card) and its query frames."""

    name: str
    support_image: Path
    support_json: Path
    support_keypoints: np.ndarray
    keypoint_names: list[str]
    card: Path
    frames: list[GTFrame]


@dataclass
class GTDataset:
    """A dataset written by `write_dataset`: iterate it for its categories."""

    root: Path
    seed: int
    categories: dict[str, GTCategory]

    def __iter__(self):
        return iter(self.categories.values())

    def __len__(self) -> int:
        return len(self.categories)


def _read_json(p: Path) -> dict:
    if not p.is_file():
        raise AnyOKPError(f"'{p}' not found: is this a folder written by `python -m sim_scenes.dataset`?")
    try:
        data = json.loads(p.read_bytes().decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise AnyOKPError(f"'{p}' is not valid JSON ({getattr(e, 'msg', type(e).__name__)}): regenerate the "
                          "dataset") from None
    if not isinstance(data, dict):
        raise AnyOKPError(f"'{p}' must hold a JSON object: regenerate the dataset")
    return data


def load_dataset(root: str | os.PathLike) -> GTDataset:
    """Read a dataset folder into GTDataset (categories in the order written, frames in order); a malformed file
    is one AnyOKPError naming it."""
    root = Path(root)
    where = root / "dataset.json"
    try:
        return _load_dataset(root)
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, OverflowError, ZeroDivisionError) as e:
        if isinstance(e, AnyOKPError):
            raise
        detail = (str(e).strip().splitlines() or [""])[0][:120]
        raise AnyOKPError(f"dataset '{root}' has a malformed file ({type(e).__name__}: {detail}): regenerate it "
                          f"with python -m sim_scenes.dataset (see {where.name})") from None


def _load_dataset(root: Path) -> GTDataset:
    meta = _read_json(root / "dataset.json")
    objects = meta.get("objects", [])
    if not isinstance(objects, list) or not all(isinstance(n, str) and n and Path(n).name == n for n in objects):
        raise AnyOKPError(f"'{root / 'dataset.json'}': 'objects' must list the category folder names")
    cats = {}
    for name in objects:
        folder = root / name
        sup = _read_json(folder / "support.json")
        frames = []
        for jp in sorted((folder / "seq").glob("*.json")):
            fj = _read_json(jp)
            insts, poses = [], []
            for inst in fj["instances"]:
                insts.append({k: (float(uv[0]), float(uv[1]))
                              for k, (uv, vis) in enumerate(zip(inst["keypoints"], inst["visible"])) if vis})
                poses.append(pose_from_dict(inst["pose_camera"]))
            frames.append(GTFrame(jp.parent / fj["image"], np.asarray(fj["K"], float),
                                  pose_from_dict(fj["camera_pose"]), insts, poses, fj))
        expected = meta.get("frame_counts", {}).get(name)
        if expected is not None and expected != len(frames):
            raise AnyOKPError(f"'{folder}' has {len(frames)} frames but dataset.json lists {expected}: regenerate it")
        cats[name] = GTCategory(name, folder / "support.png", folder / "support.json",
                                np.asarray(sup["keypoints"], float), list(sup["names"]), folder / f"{name}.yaml", frames)
    return GTDataset(root, int(meta.get("seed", 0)), cats)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; errors print one line and exit 2."""
    ap = argparse.ArgumentParser(prog="python -m sim_scenes.dataset", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="dataset folder to create")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objects", default=None, help="comma-separated object names (default: all)")
    ap.add_argument("--frames", type=int, default=50, help="query frames per object")
    ap.add_argument("--instances", default="2-4", help="target instances per scene: N or LO-HI (1-4), drawn by seed")
    ap.add_argument("--distractors", type=int, default=1, help="objects of other categories per query scene")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
    add_json_argument(ap, "the summary")
    args = ap.parse_args(argv)

    def body() -> int:
        check_json_argument(args)
        objs = [o.strip() for o in args.objects.split(",") if o.strip()] if args.objects else None
        out = write_dataset(args.out, args.seed, objs, args.frames, parse_instances(args.instances),
                            args.distractors, args.overwrite)
        log(f"wrote {out}")
        meta = json.loads((out / "dataset.json").read_text())
        emit_result({"dataset": str(out), "seed": meta["seed"], "format": meta["format"],
                     "frame_counts": meta["frame_counts"]}, args.json)
        return 0

    return run_cli(body)


if __name__ == "__main__":
    sys.exit(main())
