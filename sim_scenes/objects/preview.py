"""Look at the object library: one object on a floor, rendered offscreen from a 50-degree view with its keypoints.

`python -m sim_scenes.objects.preview --out /tmp/objects_preview` writes one PNG per object (and per azimuth).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import mujoco
import numpy as np

from anyokp.errors import AnyOKPError
from anyokp.fileio import atomic_write_image

from .model import ObjectModel


def floor_spec(obj: ObjectModel, asset_dir: Path, pose: np.ndarray | None = None) -> mujoco.MjSpec:
    """A minimal world: a grey floor plane at z = 0, two lights and one instance `obj0` of the object."""
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.002
    spec.visual.quality.offsamples = 0
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.4, 0.4, 0.4]
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.05],
                            rgba=[0.55, 0.57, 0.6, 1])
    spec.worldbody.add_light(name="sun", pos=[0.3, -0.3, 1.5], dir=[-0.2, 0.2, -1], castshadow=False,
                             diffuse=[0.5, 0.5, 0.5])
    obj.add_to(spec, spec.worldbody, "obj0", asset_dir, np.eye(4) if pose is None else pose)
    return spec


def look_at(eye, target) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo camera quaternion (w, x, y, z) at `eye` looking at `target` with world z up, and the OpenCV rotation."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    back = eye - target
    back /= np.linalg.norm(back)
    up_hint = [0.0, 0.0, 1.0] if abs(back[2]) < 0.999 else [0.0, 1.0, 0.0]  # looking straight down: +y is up
    right = np.cross(up_hint, back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    R_mj = np.stack([right, up, back], axis=1)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R_mj.ravel())
    return q, R_mj @ np.diag([1.0, -1.0, -1.0])


def project(points: np.ndarray, eye, R_cv: np.ndarray, fovy_deg: float, width: int, height: int) -> np.ndarray:
    """Pixel (u, v) of world points through a pinhole camera with MuJoCo's vertical field of view."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    pc = (np.asarray(points, float) - np.asarray(eye, float)) @ R_cv
    return np.stack([f * pc[:, 0] / pc[:, 2] + width / 2, f * pc[:, 1] / pc[:, 2] + height / 2], axis=1)


def render_view(obj: ObjectModel, asset_dir: Path, azimuth_deg: float = 30.0, elevation_deg: float = 50.0,
                distance: float = 0.5, width: int = 480, height: int = 360, fovy_deg: float = 45.0,
                draw_keypoints: bool = True) -> np.ndarray:
    """RGB image of the object resting at the origin, seen from (azimuth, elevation) at `distance` from its centre."""
    spec = floor_spec(obj, asset_dir)
    target = np.array([0.0, 0.0, obj.size[2] / 2])
    a, e = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    eye = target + distance * np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
    q, R_cv = look_at(eye, target)
    spec.worldbody.add_camera(name="view", pos=eye.tolist(), quat=q.tolist(), fovy=fovy_deg)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, height, width) as r:
        r.update_scene(data, "view")
        img = r.render().copy()
    if draw_keypoints:
        for name, uv in zip(obj.keypoint_names, project(obj.keypoints_3d, eye, R_cv, fovy_deg, width, height)):
            p = tuple(int(round(c)) for c in uv)
            cv2.circle(img, p, 4, (255, 0, 255), 1, cv2.LINE_AA)
            cv2.putText(img, name, (p[0] + 5, p[1] - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 0, 255), 1, cv2.LINE_AA)
    return img


def main(argv: list[str] | None = None) -> int:
    """CLI: write preview PNGs of every object (or the named ones) into --out."""
    from . import OBJECTS, get_object

    ap = argparse.ArgumentParser(prog="python -m sim_scenes.objects.preview", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for the PNGs (created if missing)")
    ap.add_argument("--object", action="append", help="object name (repeatable); default: all")
    ap.add_argument("--azimuth", type=float, action="append", help="view azimuth in degrees (repeatable)")
    ap.add_argument("--elevation", type=float, default=50.0)
    ap.add_argument("--no-keypoints", action="store_true", help="do not mark the keypoints")
    args = ap.parse_args(argv)
    try:
        objs = [get_object(n) for n in args.object] if args.object else list(OBJECTS.values())
        args.out.mkdir(parents=True, exist_ok=True)
        assets = args.out / "assets"
        assets.mkdir(exist_ok=True)
        for obj in objs:
            for az in args.azimuth or [30.0]:
                img = render_view(obj, assets, az, args.elevation, distance=0.25 + 1.6 * float(obj.size.max()),
                                  draw_keypoints=not args.no_keypoints)
                atomic_write_image(args.out / f"{obj.name}_az{int(az)}.png", img)
    except (AnyOKPError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
