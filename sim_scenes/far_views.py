"""Far-view renders: an object's support views and table-scene query frames seen a chosen angle away from the
canonical support view, with per-keypoint ground truth (visibility, the surface normal under the keypoint, the
depth) for bench/far_views.py's miss analysis.

The query scenes stand their instances at one yaw (`SceneConfig.yaw_range_deg = 0`), so one camera sees each of
them from about the same direction in its own object frame; each instance's own angle is reported.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from anyokp.errors import AnyOKPError

from . import scene as S
from .render import Renderer, incidence_deg, project_keypoints, surface_normals

#: Query camera elevations kept (deg above the table): below it the table hides the object, above it look_at
#: has no "up" to hold.
MIN_ELEVATION_DEG, MAX_ELEVATION_DEG = 12.0, 86.0
#: Directions (deg, 0 = growing azimuth, 90 = growing elevation) the query camera leaves the support view in.
OFFSET_DIRECTIONS_DEG: tuple[float, ...] = (0.0, 180.0, 90.0, 270.0, 45.0, 135.0, 225.0, 315.0)


def direction(az_deg: float, el_deg: float) -> np.ndarray:
    """Unit vector from an object towards a camera at azimuth `az_deg` and elevation `el_deg` (object frame)."""
    a, e = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def offset_direction(d0: np.ndarray, theta_deg: float, phi_deg: float) -> np.ndarray:
    """The unit direction `theta_deg` away from `d0` along a great circle leaving it towards `phi_deg` (0: growing
    azimuth, 90: growing elevation)."""
    d0 = np.asarray(d0, float) / np.linalg.norm(d0)
    east = np.cross([0.0, 0.0, 1.0], d0)
    if np.linalg.norm(east) < 1e-9:
        raise AnyOKPError("offset_direction: the support view looks straight down; give a tilted one")
    east /= np.linalg.norm(east)
    north = np.cross(d0, east)
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    d = math.cos(t) * d0 + math.sin(t) * (math.cos(p) * east + math.sin(p) * north)
    return d / np.linalg.norm(d)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (deg) between unit vectors a (..., 3) and b (..., 3)."""
    return np.degrees(np.arccos(np.clip((np.asarray(a) * np.asarray(b)).sum(-1), -1.0, 1.0)))


@dataclass
class KeypointTruth:
    """One instance's keypoints in one render: pixels, visibility, depth, the surface normal under each keypoint
    (object frame; meaningful where visible), the angle between that normal and the view ray (deg)."""

    uv: np.ndarray  # (K, 2)
    visible: np.ndarray  # (K,) bool
    depth: np.ndarray  # (K,) m along the optical axis
    normal_object: np.ndarray  # (K, 3)
    incidence_deg: np.ndarray  # (K,)
    ray_object: np.ndarray  # (K, 3) unit, from each keypoint towards the camera (object frame)
    T_object_camera: np.ndarray
    view_angle_deg: float  # the camera's direction from the object against the canonical support view's


@dataclass
class FarSupport:
    """A support view: image, foreground mask, the keypoints' truth (one instance)."""

    rgb: np.ndarray
    mask: np.ndarray
    truth: KeypointTruth
    azimuth_deg: float
    elevation_deg: float


@dataclass
class FarFrame:
    """A query frame: image, intrinsics, each target instance's truth, the angle bin it was rendered for."""

    rgb: np.ndarray
    K: np.ndarray
    instances: list[KeypointTruth]
    bin_deg: float
    phi_deg: float


def _truth(scene: S.Scene, r: Renderer, width: int, height: int, d_support: np.ndarray, strict: bool = True
           ) -> list[KeypointTruth]:
    depth = r.depth("survey")
    K = scene.camera_K("survey", width, height)
    T_wc = scene.camera_pose("survey")
    out = []
    for kp in project_keypoints(scene, "survey", width, height, renderer=r, strict=strict):
        i = kp["instance"]
        T_wo = scene.instance_pose(i)
        R_oc = T_wo[:3, :3].T @ T_wc[:3, :3]
        n_obj = surface_normals(kp["uv"], depth, K) @ R_oc.T
        kw = np.asarray(scene.keypoints_world(i), float)
        ray_w = T_wc[:3, 3] - kw
        ray_o = (ray_w / np.linalg.norm(ray_w, axis=1, keepdims=True)) @ T_wo[:3, :3]
        centre = T_wo[:3, 3] + T_wo[:3, :3] @ np.array([0.0, 0.0, 0.5 * float(np.asarray(scene.object_model.size)[2])])
        dc = T_wo[:3, :3].T @ (T_wc[:3, 3] - centre)
        out.append(KeypointTruth(np.asarray(kp["uv"], float), np.asarray(kp["visible"], bool),
                                 np.asarray(kp["depth"], float), n_obj, incidence_deg(kp["uv"], depth, K), ray_o,
                                 np.linalg.inv(T_wo) @ T_wc, float(angle_deg(dc / np.linalg.norm(dc), d_support))))
    return out


def render_supports(obj: Any, views: Sequence[tuple[float, float | None]] = ((0.0, None),), fill: float = 0.5,
                    width: int = 640, height: int = 480) -> list[FarSupport]:
    """Support views of `obj` (clean scene, as sim_scenes.dataset renders its support): one per (azimuth offset from
    the canonical support view, elevation; None: the canonical one's), deg, at `fill` of the image height."""
    sc = S.build_scene(S.SceneConfig(object=obj, n_instances=1, support=True, with_robot=False))
    sc.settle()
    az0, el0 = S.support_view(sc.object_model)
    d0 = direction(az0, el0)
    out = []
    with Renderer(sc, width, height) as r:
        for daz, el in views:
            az, el = az0 + float(daz), el0 if el is None else float(el)
            sc.set_survey_camera(S.support_pose(sc, az, el, fill))
            rgb = r.rgb("survey")
            mask = r.segmentation("survey") == 0
            out.append(FarSupport(rgb, mask, _truth(sc, r, width, height, d0)[0], az, el))
    return out


def query_directions(az_deg: float, el_deg: float, theta_deg: float, per_bin: int) -> list[tuple[float, np.ndarray]]:
    """Up to `per_bin` (phi, direction) pairs `theta_deg` from the view (az, el), in OFFSET_DIRECTIONS_DEG order,
    elevations kept within MIN/MAX_ELEVATION_DEG (theta 0: the support direction once)."""
    d0 = direction(az_deg, el_deg)
    if theta_deg == 0:
        return [(0.0, d0)]
    out = []
    for phi in OFFSET_DIRECTIONS_DEG:
        d = offset_direction(d0, theta_deg, phi)
        if MIN_ELEVATION_DEG <= math.degrees(math.asin(d[2])) <= MAX_ELEVATION_DEG:
            out.append((phi, d))
        if len(out) == per_bin:
            break
    return out


def render_queries(obj: Any, seed: int, bins_deg: Sequence[float] = (0, 15, 30, 45, 60), per_bin: int = 4,
                   n_instances: int = 2, zero_frames: int = 2, width: int = 640, height: int = 480) -> list[FarFrame]:
    """Table-scene frames of `n_instances` instances standing at one yaw, the camera `bin` deg away from the
    canonical support view in each of up to `per_bin` directions (`zero_frames` at 0 deg, distances differing),
    at 0.35-0.6 m like sim_scenes.dataset's queries (fitted to the instances, +-10 % per frame)."""
    rng = np.random.default_rng(seed)
    sc = S.build_scene(S.SceneConfig(object=obj, n_instances=n_instances, seed=seed, yaw_range_deg=0.0))
    sc.set_arm_qpos(S.PARK_Q)
    sc.settle()
    az0, el0 = S.support_view(sc.object_model)
    d0 = direction(az0, el0)
    targets = sc.target_indices()
    R0 = sc.instance_pose(targets[0])[:3, :3]
    pts = np.concatenate([sc.keypoints_world(i) for i in targets])
    centre = pts.mean(axis=0)
    radius = float(np.linalg.norm(pts - centre, axis=1).max())
    d_fit = radius / (0.75 * math.tan(math.radians(S.WRIST_FOVY_DEG) / 2))
    frames = []
    with Renderer(sc, width, height) as r:
        for theta in bins_deg:
            dirs = query_directions(az0, el0, float(theta), per_bin)
            if float(theta) == 0:
                dirs = dirs * zero_frames
            for phi, d in dirs:
                dist = float(np.clip(d_fit * rng.uniform(0.9, 1.1), 0.35, 0.6))
                eye = centre + dist * (R0 @ d)
                sc.set_survey_camera(S.look_at(eye, centre))
                frames.append(FarFrame(r.rgb("survey"), sc.camera_K("survey", width, height),
                                       _truth(sc, r, width, height, d0), float(theta), float(phi)))
    return frames
