"""Seeing every instance: survey views planned over the workspace, re-looks at partial detections, the tool mask.

The survey views are chosen by coverage: a candidate view looks down at the table (steep elevation, the object at a
useful size), it covers the object positions from which a whole object lies inside the image, away from its border
and off the robot's own tool; views are picked greedily by new coverage and kept only when the arm reaches them.
The tool's pixels come from projecting its geometry (stem, suction pad) through the camera model, so sim and
hardware use the same mask. Everything here is backend-agnostic: motion and reachability arrive as callables.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from anyokp.types import Instance
from robot.backends.base import CameraInfo
from robot.errors import RobotError
from robot.geometry.footprint import (crossing, footprint_overlap, may_cross, merge_radius, on_footprint, same_instance,
                                      table_rect)
from robot.geometry.frames import look_at
from robot.geometry.multiview_pose import MultiViewPose, Sighting, fit_instances, viewpoints
from robot.geometry.pose import MIN_LEAN_DEG, MIN_POINTS, PoseEstimate, lean_deg
from robot.perception.select import Candidate

Reach = Callable[[np.ndarray], "np.ndarray | None"]  # T_base_camera -> joints that put the camera there, or None


# --- the tool in view ---------------------------------------------------------------------------------------------
@dataclass
class ToolPart:
    """A box (dims = half extents) or a z-aligned cylinder (dims = radius, half length, 0) fixed to tool0."""

    kind: str  # "box" | "cylinder"
    T_tool0_part: np.ndarray
    dims: tuple[float, float, float]

    def surface_points(self, n: int = 9) -> np.ndarray:
        """(N, 3) points on the part's surface in the tool0 frame (enough to bound its image by a convex hull)."""
        if self.kind == "box":
            g = np.linspace(-1.0, 1.0, n)
            a, b = np.meshgrid(g, g)
            a, b = a.ravel(), b.ravel()
            faces = []
            for axis in range(3):
                for s in (-1.0, 1.0):
                    p = np.zeros((a.size, 3))
                    p[:, axis] = s
                    p[:, (axis + 1) % 3], p[:, (axis + 2) % 3] = a, b
                    faces.append(p)
            local = np.concatenate(faces) * np.asarray(self.dims, float)
        elif self.kind == "cylinder":
            r, h = float(self.dims[0]), float(self.dims[1])
            ang = np.linspace(0, 2 * np.pi, 4 * n, endpoint=False)
            z = np.linspace(-h, h, n)
            A, Z = np.meshgrid(ang, z)
            local = np.stack([r * np.cos(A.ravel()), r * np.sin(A.ravel()), Z.ravel()], axis=1)
        else:
            raise RobotError(f"tool part kind '{self.kind}': use box or cylinder")
        T = np.asarray(self.T_tool0_part, float)
        return local @ T[:3, :3].T + T[:3, 3]


@dataclass
class ToolGeometry:
    """The robot's own tool (gripper, suction cup and its mount) as simple solids in the tool0 frame."""

    parts: list[ToolPart] = field(default_factory=list)

    @classmethod
    def from_tcp(cls, T_tool0_tcp: np.ndarray, radius: float = 0.02, pad_half: float = 0.02) -> "ToolGeometry":
        """A tool known only by its TCP offset (a real robot's config): a cylinder from the flange to the TCP and a
        pad of `pad_half` half width at its end; generous on purpose (masking too much only costs image area)."""
        L = float(np.linalg.norm(np.asarray(T_tool0_tcp, float)[:3, 3]))
        if L < 1e-3:
            return cls([])
        T = np.eye(4)
        T[:3, 3] = [0.0, 0.0, L / 2]
        T_pad = np.eye(4)
        T_pad[:3, 3] = [0.0, 0.0, L - pad_half / 2]
        return cls([ToolPart("cylinder", T, (radius, L / 2, 0.0)),
                    ToolPart("box", T_pad, (pad_half, pad_half, pad_half / 2))])


def tool_mask(tool: ToolGeometry, camera: CameraInfo, T_tool0_camera: np.ndarray, dilate_px: int = 6) -> np.ndarray:
    """(H, W) bool: the pixels where the tool appears in the wrist camera (constant: the camera rides on tool0)."""
    mask = np.zeros((camera.height, camera.width), np.uint8)
    T_ct = np.linalg.inv(np.asarray(T_tool0_camera, float))
    K = np.asarray(camera.K, float)
    dist = np.asarray(camera.dist, float).ravel() if camera.dist is not None else np.zeros(5)
    for part in tool.parts:
        p = part.surface_points() @ T_ct[:3, :3].T + T_ct[:3, 3]
        p = p[p[:, 2] > 1e-3]
        if len(p) < 3:
            continue
        # a lens model holds only inside the field it was calibrated on: far off-axis tool points (the stem, ~90 deg)
        # go through the pinhole, else a fitted k3 folds them back into the image and the hull covers it all
        xy = p[:, :2] / p[:, 2:3]
        corners = np.array([[0, 0, 1], [camera.width - 1, 0, 1], [0, camera.height - 1, 1],
                            [camera.width - 1, camera.height - 1, 1]], float) @ np.linalg.inv(K).T
        r_max = 1.2 * float(np.linalg.norm(corners[:, :2], axis=1).max())
        uv = xy @ K[:2, :2].T + K[:2, 2]
        near = np.linalg.norm(xy, axis=1) <= r_max
        if near.any() and np.any(dist):
            d, _ = cv2.projectPoints(p[near], np.zeros(3), np.zeros(3), K, dist)
            uv[near] = d.reshape(-1, 2)
        uv = np.clip(uv, -4 * camera.width, 5 * camera.width)
        hull = cv2.convexHull(np.round(uv).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 1)
    if dilate_px > 0 and mask.any():
        mask = cv2.dilate(mask, np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), np.uint8))
    return mask.astype(bool)


def valid_region(camera: CameraInfo, mask: np.ndarray | None, border_px: int) -> np.ndarray:
    """(H, W) bool: pixels at least border_px inside the image and off the tool."""
    ok = np.zeros((camera.height, camera.width), bool)
    b = int(border_px)
    ok[b:camera.height - b, b:camera.width - b] = True
    if mask is not None:
        ok &= ~mask
    return ok


# --- survey planning ------------------------------------------------------------------------------------------------
@dataclass
class Workspace:
    """Where objects may stand: a rectangle of the base frame's x-y plane and the table height (base z)."""

    x: tuple[float, float]
    y: tuple[float, float]
    table_z: float = 0.0
    max_height: float | None = None  # the tallest thing that may stand on it (m): joint moves keep above it


@dataclass
class SurveyPlan:
    """The chosen views (camera poses and joints, in visiting order) and how much of the workspace they cover."""

    T_base_cameras: list[np.ndarray]
    joints: list[np.ndarray]
    covered: float  # fraction of workspace positions from which a whole object is in some view
    candidates: int
    distance: float = 0.0  # the views' camera distance to the object's centre (m)


def object_samples(size: np.ndarray, n: int = 12) -> np.ndarray:
    """(4n + 2, 3) points filling an upright object of `size` at any yaw: circles of its footprint's half diagonal
    and of half that at the table and at its top, and the axis ends (so a tool covering its middle is noticed)."""
    r = 0.5 * float(np.hypot(size[0], size[1]))
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros(n)], axis=1)
    base = np.concatenate([r * ring, 0.5 * r * ring, np.zeros((1, 3))])
    return np.concatenate([base, base + np.array([0.0, 0.0, float(size[2])])])


def survey_distance(camera: CameraInfo, size: np.ndarray, fill: float) -> float:
    """Camera distance at which the object's bounding sphere spans `fill` of the image's short side."""
    short_px, f = (camera.height, camera.K[1, 1]) if camera.height <= camera.width else (camera.width, camera.K[0, 0])
    half_fov = math.atan(0.5 * short_px / float(f))
    return 0.5 * float(np.linalg.norm(size)) / math.tan(half_fov) / fill


def coverage(T_base_cameras: np.ndarray, points: np.ndarray, offsets: np.ndarray, camera: CameraInfo,
             valid: np.ndarray) -> np.ndarray:
    """(C, P) bool: from camera c, an object at table point p lies wholly inside the valid image region."""
    T = np.asarray(T_base_cameras, float)  # (C, 4, 4)
    X = points[:, None, :] + offsets[None, :, :]  # (P, S, 3)
    R, t = T[:, :3, :3], T[:, :3, 3]
    Xc = np.einsum("cji,cpsj->cpsi", R, X[None] - t[:, None, None, :])  # R^T (X - t) per camera
    z = Xc[..., 2]
    K = np.asarray(camera.K, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * Xc[..., 0] / z + K[0, 2]
        v = K[1, 1] * Xc[..., 1] / z + K[1, 2]
    inside = (z > 0.05) & (u >= 0) & (u <= camera.width - 1) & (v >= 0) & (v <= camera.height - 1)
    ui = np.clip(np.nan_to_num(u), 0, camera.width - 1).astype(int)
    vi = np.clip(np.nan_to_num(v), 0, camera.height - 1).astype(int)
    ok = inside & valid[vi, ui]
    return ok.all(axis=2)


def candidate_views(ws: Workspace, size: np.ndarray, distance: float, elevations: tuple[float, ...],
                    azimuths: tuple[float, ...] = (0.0,), n_x: int = 5, n_y: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """(C, 4, 4) camera poses looking down at a grid of workspace points at each elevation, from the robot's side
    (azimuth 0: camera between the robot base and the point, image up pointing away from the robot) or swung by
    each of `azimuths` (deg) about the point; and (C, 2) their (elevation, |azimuth|) in degrees."""
    out, tags = [], []
    for el in elevations:
        for daz in azimuths:
            for x in np.linspace(ws.x[0], ws.x[1], n_x):
                for y in np.linspace(ws.y[0], ws.y[1], n_y):
                    out.append(centred_view(np.array([x, y]), size, ws.table_z, distance, el, daz))
                    tags.append((el, abs(daz)))
    return np.stack(out), np.array(tags, float)


def centred_view(spot: np.ndarray, size: np.ndarray, table_z: float, distance: float, elevation: float,
                 swing_deg: float = 0.0) -> np.ndarray:
    """A camera pose `distance` from an object standing at table spot `spot`, looking down at its centre from
    `elevation` (deg), from the robot's side (image up pointing away from the robot) or swung by `swing_deg` about
    the spot."""
    target = np.array([float(spot[0]), float(spot[1]), float(table_z) + 0.5 * float(size[2])])
    e, a = math.radians(elevation), math.atan2(target[1], target[0]) + math.pi + math.radians(swing_deg)
    return look_at(target + distance * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)]),
                   target)


def view_preference(tags: np.ndarray, elevations: tuple[float, ...]) -> np.ndarray:
    """(C,) weight of each candidate's coverage: the first elevation and the robot's side are preferred (they see
    objects most like the support view does), steeper and swung views count a little less."""
    rank = np.array([list(elevations).index(e) for e in tags[:, 0]], float)
    return (1.0 - 0.1 * rank) * (1.0 - 0.15 * (tags[:, 1] > 0))


_PLANS: dict[tuple, SurveyPlan] = {}
#: plan_survey's view elevations above the table (deg), the preferred first
SURVEY_ELEVATIONS = (55.0, 65.0, 75.0)


def unwrap_joints(q: np.ndarray, q_near: np.ndarray, lower: np.ndarray | None = None,
                  upper: np.ndarray | None = None, margin: float = 0.05) -> np.ndarray:
    """q with each joint moved by a full turn where that brings it nearer q_near's and stays `margin` inside its
    limits (default a UR's: +-2 pi, the elbow +-pi): the same pose, a shorter joint move."""
    q = np.asarray(q, float).copy()
    if lower is None or upper is None:
        upper = np.full(len(q), 2 * math.pi)
        if len(q) > 2:
            upper[2] = math.pi  # a UR's elbow turns +-pi
        lower = -upper
    for j in range(len(q)):
        q[j] = min((q[j] + k * 2 * math.pi for k in (-1, 0, 1)
                    if lower[j] + margin <= q[j] + k * 2 * math.pi <= upper[j] - margin or k == 0),
                   key=lambda a: abs(a - float(q_near[j])))
    return q


def plan_survey(reach: Reach, camera: CameraInfo, mask: np.ndarray | None, ws: Workspace, size: np.ndarray,
                q_start: np.ndarray, elevations: tuple[float, ...] = SURVEY_ELEVATIONS, fill: float = 0.6,
                azimuths: tuple[float, ...] = (0.0, 45.0, -45.0),
                border_px: int = 12, step_m: float = 0.025, max_views: int = 12, min_gain: float = 0.01,
                log: Callable[[str], None] | None = None, context: tuple = ()) -> SurveyPlan:
    """Views that together see every object position of the workspace whole (greedy set cover over candidate views,
    each kept only when `reach` finds joints for it), ordered as a short path from q_start. Cached per setting and
    `context` (what else decides reachability: the arm model, the camera mount)."""
    size = np.asarray(size, float)
    key = context + (ws.x, ws.y, round(ws.table_z, 4), tuple(np.round(size, 4)), np.asarray(camera.K, float).round(3).tobytes(),
           camera.width, camera.height, None if mask is None else hash(np.packbits(mask).tobytes()), elevations,
           azimuths, fill,
           border_px, step_m, max_views)
    if key in _PLANS:
        return _PLANS[key]
    d = survey_distance(camera, size, fill)
    chosen, done, n_cands = _cover(reach, camera, valid_region(camera, mask, border_px), ws, size, d, elevations,
                                   azimuths, step_m, max_views, min_gain)
    if not chosen:
        raise RobotError("no survey view of the workspace is reachable: move the workspace closer to the robot or "
                         "mount the camera differently")
    order, q_now, rest = [], np.asarray(q_start, float), list(chosen)
    while rest:  # nearest neighbour in joint space: a short path through the views
        rest = [(T, unwrap_joints(q, q_now)) for T, q in rest]
        i = int(np.argmin([np.abs(q - q_now).max() for _, q in rest]))
        order.append(rest.pop(i))
        q_now = order[-1][1]
    plan = SurveyPlan([T for T, _ in order], [q for _, q in order], float(done.mean()), n_cands, d)
    if log is not None:
        log(f"survey plan: {len(order)} view(s) at {d:.2f} m, elevations {'/'.join(f'{e:.0f}' for e in elevations)} "
            f"deg, covering {100 * plan.covered:.0f} % of the workspace")
    _PLANS[key] = plan
    return plan


def _cover(reach: Reach, camera: CameraInfo, valid: np.ndarray, ws: Workspace, size: np.ndarray, d: float,
           elevations: tuple[float, ...], azimuths: tuple[float, ...], step_m: float, max_views: int,
           min_gain: float) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, int]:
    """plan_survey's greedy set cover at camera distance d: ([(camera pose, joints)] chosen, (P,) positions covered,
    number of candidate views)."""
    cands, tags = candidate_views(ws, size, d, elevations, azimuths)
    weight = view_preference(tags, elevations)
    xs = np.arange(ws.x[0], ws.x[1] + 1e-9, step_m)
    ys = np.arange(ws.y[0], ws.y[1] + 1e-9, step_m)
    P = np.array([[x, y, ws.table_z] for x in xs for y in ys])
    cov = coverage(cands, P, object_samples(size), camera, valid)
    done = np.zeros(len(P), bool)
    alive = np.ones(len(cands), bool)
    chosen: list[tuple[np.ndarray, np.ndarray]] = []
    while len(chosen) < max_views and alive.any():
        gain = (cov & ~done[None]).sum(axis=1) * alive
        c = int(np.argmax(gain * weight))
        if gain[c] < max(1, min_gain * len(P)):
            break
        alive[c] = False
        q = reach(cands[c])
        if q is None:
            continue
        chosen.append((cands[c], q))
        done |= cov[c]
    return chosen, done, len(cands)


# --- re-looks ----------------------------------------------------------------------------------------------------
def partial_reason(c: Candidate, valid: np.ndarray, card_kp3d: np.ndarray, T_base_camera: np.ndarray,
                   K: np.ndarray, size: np.ndarray) -> str:
    """Why this detection needs a closer look ('' when it is whole and posed): a keypoint at the image border or on
    the tool, too few keypoints for a pose, a refused pose, or a posed object that reaches out of the valid image."""
    H, W = valid.shape
    uv = np.array(list(c.instance.keypoints.values()), float).reshape(-1, 2)
    ui, vi = np.clip(uv[:, 0].round().astype(int), 0, W - 1), np.clip(uv[:, 1].round().astype(int), 0, H - 1)
    if len(uv) and not valid[vi, ui].all():
        return "at the image border or next to the tool"
    if len(uv) < MIN_POINTS:
        return f"only {len(uv)} keypoints"
    if not c.pose.ok or c.T_base_object is None:
        return f"pose refused ({c.pose.reason})"
    T_co = np.linalg.inv(T_base_camera) @ c.T_base_object
    hx, hy, hz = 0.5 * float(size[0]), 0.5 * float(size[1]), float(size[2])
    box = np.array([[sx * hx, sy * hy, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, hz)])
    X = box @ T_co[:3, :3].T + T_co[:3, 3]
    if (X[:, 2] <= 0.05).any():
        return "partly behind the camera"
    u = K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]
    v = K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    if not inside.all() or not valid[v.astype(int), u.astype(int)].all():
        return "partly out of view"
    return ""


def spot_on_table(c: Candidate, T_base_camera: np.ndarray, camera: CameraInfo, z: float) -> np.ndarray | None:
    """Base-frame point of a detection: its pose's origin, else where the ray through its keypoint centroid meets
    the plane at height z (None when that ray does not go down to it)."""
    if c.T_base_object is not None:
        return c.T_base_object[:3, 3].copy()
    uv = np.array(list(c.instance.keypoints.values()), float).reshape(-1, 1, 2).mean(axis=0, keepdims=True)
    dist = np.asarray(camera.dist, float).ravel() if camera.dist is not None else np.zeros(5)
    xy = cv2.undistortPoints(uv, np.asarray(camera.K, float), dist).reshape(2)
    ray = T_base_camera[:3, :3] @ np.array([xy[0], xy[1], 1.0])
    if ray[2] > -1e-3:
        return None
    s = (z - T_base_camera[2, 3]) / ray[2]
    return T_base_camera[:3, 3] + s * ray


def nearest_view(view_poses: list[np.ndarray] | None, T_object_view: np.ndarray | None,
                 T_base_object: np.ndarray | None, T_base_camera: np.ndarray) -> np.ndarray | None:
    """The support viewpoint to re-look from: with several onboarding views and a known pose, the one whose direction
    (object frame) is closest to the current camera's; else the card/support's T_object_view."""
    if not view_poses or T_base_object is None:
        return T_object_view
    d_now = (np.linalg.inv(T_base_object) @ T_base_camera)[:3, 3]
    d_now = d_now / max(np.linalg.norm(d_now), 1e-9)
    best = max(view_poses, key=lambda T: float(np.asarray(T, float)[:3, 3] @ d_now
                                                / max(np.linalg.norm(np.asarray(T, float)[:3, 3]), 1e-9)))
    return np.asarray(best, float)


def pseudo_pose(spot: np.ndarray, T_object_view: np.ndarray | None, T_base_camera: np.ndarray,
                table_z: float) -> np.ndarray:
    """An upright object pose at `spot` (on the table) turned so that its support view looks from the current
    camera's side: what a re-look at a detection without a pose servoes to."""
    az_cam = math.atan2(T_base_camera[1, 3] - spot[1], T_base_camera[0, 3] - spot[0])
    az_sup = 0.0 if T_object_view is None else math.atan2(T_object_view[1, 3], T_object_view[0, 3])
    yaw = az_cam - az_sup
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:3, 3] = [spot[0], spot[1], table_z]
    return T


# --- merging and order -------------------------------------------------------------------------------------------
@dataclass
class Found:
    """One instance as the survey knows it: its best observation, which views saw it and whether it was re-looked."""

    cand: Candidate
    views: list[int]
    partial: str
    relooked: bool = False
    multiview: bool = False  # posed by several views together (robot.geometry.multiview_pose), no single view posed it
    #: the instance lying across this one (robot.perception.survey.Surveyor._settle_crossings): this one cannot be lifted first
    covered_by: "Found | None" = None
    #: every posed observation of it merged into this one (survey views, re-looks, crossing looks): which of two
    #: crossing instances lies on the other is read from them
    observations: list[Candidate] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.observations and self.cand.T_base_object is not None:
            self.observations = [self.cand]

    def quality(self) -> tuple:
        return (self.cand.T_base_object is not None, not self.partial, len(self.cand.instance.keypoints),
                -float(self.cand.pose.reproj_error_px), float(self.cand.instance.score))


def merge(found: list[Found], new: Found, radius: float, size: np.ndarray | None = None,
          min_overlap: float = 0.5, may_cross: bool = False) -> Found:
    """Add a posed observation, or replace the estimate it duplicates when it is better; returns the kept entry.
    Duplicates: centres within `radius`, or (with `size`) footprints sharing more than `min_overlap` of their area
    (a long object's two estimates can lie farther apart than the radius along its length); with `may_cross`
    never two whose axes cross (robot.geometry.footprint.crossing: one may lie across the other)."""
    p = new.cand.T_base_object[:3, 3]
    d = np.array([np.linalg.norm(f.cand.T_base_object[:3, 3] - p) for f in found])
    if size is not None and len(d):
        ov = np.array([footprint_overlap(f.cand.T_base_object, new.cand.T_base_object, size) for f in found])
        d = np.where(ov > min_overlap, np.minimum(d, 0.0), d)
    if may_cross and len(d):
        d = np.where([crossing(f.cand.T_base_object, new.cand.T_base_object) for f in found], np.inf, d)
    if not len(d) or d.min() >= radius:
        found.append(new)
        return new
    f = found[int(np.argmin(d))]
    f.views = sorted(set(f.views + new.views))
    f.observations += new.observations
    if new.quality() > f.quality():
        f.cand, f.partial = new.cand, new.partial
    f.relooked = f.relooked or new.relooked
    return f


def drop_overlapping(found: list[Found], size: np.ndarray, max_overlap: float = 0.3,
                     log: Callable[[str], None] = lambda s: None) -> list[Found]:
    """Solid objects cannot overlap: an estimate whose footprint shares more than `max_overlap` of its area with
    the better supported ones kept before it (more views, then the lower reprojection error; the shares with each
    summed, so one wedged between two neighbours counts both) is dropped, typically a false instance made of two
    touching neighbours' keypoints (screwdriver 1029: one view's estimate 26 % over one neighbour, 28 % over the
    other, shifting every index after it). An estimate and the one seen lying across it (`Found.covered_by`) do not
    count each other."""
    ranked = sorted(found, key=lambda f: (-len(f.views), float(f.cand.pose.reproj_error_px)))
    kept: list[Found] = []
    for f in ranked:
        shares = [(footprint_overlap(k.cand.T_base_object, f.cand.T_base_object, size), k) for k in kept
                  if k.covered_by is not f and f.covered_by is not k]  # one lies across the other: both stand
        shares = [(a, k) for a, k in shares if a > 0.0]
        if sum(a for a, _ in shares) <= max_overlap:
            kept.append(f)
        else:
            p = f.cand.T_base_object[:2, 3]
            over = ", ".join(f"{100 * a:.0f} % the one at ({k.cand.T_base_object[0, 3]:.2f}, "
                             f"{k.cand.T_base_object[1, 3]:.2f}) m ({len(k.views)} view(s))" for a, k in shares)
            log(f"dropped the estimate at ({p[0]:.2f}, {p[1]:.2f}) m ({len(f.views)} view(s)): its footprint overlaps "
                f"{over}")
    return [f for f in found if any(f is k for k in kept)]


def lies_across(T_base_object: np.ndarray, table_z: float) -> bool:
    """Whether a pose leans (at least robot.geometry.pose.MIN_LEAN_DEG) with its origin above the table: it lies across
    something."""
    return lean_deg(T_base_object) >= MIN_LEAN_DEG and float(T_base_object[2, 3]) > table_z + 0.005


def order_left_to_right(found: list[Found]) -> list[Found]:
    """Left to right as seen from behind the robot looking along base +x: decreasing base y (ties by x)."""
    return sorted(found, key=lambda f: (-float(f.cand.T_base_object[1, 3]), float(f.cand.T_base_object[0, 3])))


# --- the survey itself ---------------------------------------------------------------------------------------------
@dataclass
class SurveyResult:
    """Every instance with a pose, left to right, and what the survey did to find them."""

    found: list[Found]
    detections: int
    views: int
    relooks: int
    log_lines: list[str] = field(default_factory=list)
    # base-frame (x, y, z) of spots where something was detected but never posed, re-looks included: an index
    # counted left to right is uncertain past them
    unresolved: list[np.ndarray] = field(default_factory=list)
    blocked: int = 0  # views and re-looks skipped because the guarded way down to them met something


def distinct_poses(poses: list[np.ndarray]) -> list[np.ndarray]:
    """The camera poses less those that repeat an earlier one (multiview_pose.viewpoints): a steeper re-look variant
    equals the support view when that is already as steep, and a second look from the same place sees nothing new."""
    if not poses:
        return []
    first = np.unique(viewpoints(poses), return_index=True)[1]
    return [poses[i] for i in sorted(first)]


def unexplained(candidates: list[Candidate], T_base_camera: np.ndarray, view_id: int) -> list[Sighting]:
    """One view's keypoints that no pose explains: every keypoint of an unposed detection, the keypoints a posed
    one left out of its fit (often a touching neighbour's)."""
    out = []
    for c in candidates:
        used = set(c.pose.inliers) if c.T_base_object is not None else set()
        kp = {k: uv for k, uv in c.instance.keypoints.items() if k not in used}
        if kp:
            out.append(Sighting(kp, np.asarray(T_base_camera, float), view_id, float(c.instance.score)))
    return out


def multiview_found(m: MultiViewPose, sightings: list[Sighting], relooked_from: int) -> Found:
    """A multi-view pose as a survey entry: its keypoints as the sighting that gives most of them saw them."""
    by_sighting: dict[int, dict[int, tuple[float, float]]] = {}
    for s, k in m.inliers:
        by_sighting.setdefault(s, {})[k] = sightings[s].keypoints[k]
    best = max(by_sighting, key=lambda s: len(by_sighting[s]))
    score = float(np.mean([sightings[s].score for s in by_sighting]))
    inst = Instance(keypoints=dict(sorted(by_sighting[best].items())), score=score)
    T_co = np.linalg.inv(sightings[best].T_base_camera) @ m.T_base_object
    cand = Candidate(inst, PoseEstimate(T_co, m.rms_px, m.keypoint_ids, ""), m.T_base_object)
    return Found(cand, m.views, "", any(v >= relooked_from for v in m.views), multiview=True)


class Surveyor:
    """Visit the survey views, then re-look at each spot where a detection was partial (border, tool, too few
    keypoints, refused pose) from the support viewpoint, and once more from the next reachable view when that still
    gives no pose there; merge everything in the base frame."""

    def __init__(self, observe: Callable[[], "object"], move_to: Callable[[np.ndarray], bool | None], reach: Reach,
                 relook_poses: Callable[[np.ndarray, "np.ndarray | None"], list[np.ndarray]], camera: CameraInfo,
                 mask: np.ndarray | None, card, table_z: float, T_object_view: np.ndarray | None = None,
                 view_poses: list[np.ndarray] | None = None, border_px: int = 12, max_relooks: int = 8,
                 tries_per_spot: int = 2, log: Callable[[str], None] = lambda s: None,
                 keeps_out: Callable[[np.ndarray], bool] | None = None,
                 crossing_poses: Callable[[np.ndarray, "np.ndarray | None"], list[np.ndarray]] | None = None,
                 crossing_tries: int = 2, observe_leaning: Callable[[], "object"] | None = None,
                 relook_posed: bool = True, relook_min_keypoints: int = 0, moves_keep_clear: bool = False,
                 wide_relook: Callable[[np.ndarray], "np.ndarray | None"] | None = None, max_miss: float = 0.0) -> None:
        self.observe, self.move_to, self.reach, self.relook_poses = observe, move_to, reach, relook_poses
        #: a detection no pose explains gets no re-look where the other survey views that had its spot well in view
        #: and saw nothing there that no pose explains (`empty_at`) would all have missed an object standing there
        #: with at most this probability (each as often as this survey's views missed its posed instances,
        #: `miss_rate`; 0: the rule is off): one view's false grouping of keypoints, not an instance at its edge
        self.max_miss = float(max_miss)
        #: every survey view's (view id, T_base_camera, (N, 2) distorted pixels of the keypoints no pose explains)
        self.looks: list[tuple[int, np.ndarray, np.ndarray]] = []
        #: table spot -> joints of a survey-distance view centred on it (None: not reachable): a re-look's first
        #: try, a joint move above the objects that sees whole what a survey view saw at its edge
        self.wide_relook = wide_relook
        #: the crossing looks: the views to take them from, how many per instance at most, and their observation
        #: (leaning poses preferred wherever one fits, Perception.lean: a leaning hammer's keypoints are
        #: found 5-10 px off from close, where the leaning fit is not twice as good as the upright one)
        self.crossing_poses = crossing_poses or relook_poses
        self.crossing_tries = crossing_tries
        self.observe_leaning = observe_leaning or observe
        #: joints -> whether the arm keeps out of where objects stand: re-look poses that do are tried first
        self.keeps_out = keeps_out
        self.camera, self.card, self.table_z = camera, card, float(table_z)
        self.valid = valid_region(camera, mask, border_px)
        self.T_object_view, self.view_poses = T_object_view, view_poses
        self.max_relooks, self.tries_per_spot, self.log = max_relooks, tries_per_spot, log
        #: re-look budget rules: with relook_posed False, a spot that some posed estimate explains (centre within the
        #: merge radius, or on its footprint), even a partial one, gets no re-look (the servo refines the one picked);
        #: a detection with fewer than relook_min_keypoints keypoints is no evidence of an instance there
        self.relook_posed, self.relook_min_keypoints = relook_posed, relook_min_keypoints
        #: move_to keeps the tool above the clearance height on its own (PBVSPicker.move_joints_clear): no return
        #: to a survey view between re-looks or after them (the servo's first view follows the last one directly)
        self.moves_keep_clear = moves_keep_clear
        self.size = np.asarray(card.size, float)
        self.radius = merge_radius(self.size)
        #: the object may lie across another (its card's max_lean_deg): crossing estimates are two objects
        self.may_cross = may_cross(card)
        self.sightings: list[Sighting] = []  # every view's keypoints that no pose explains, for the multi-view fit
        self._first_relook = 1 << 30

    def _look(self, view_id: int, found: list[Found], relooked: bool) -> tuple[list, int]:
        """One observation merged into `found`; returns (partial detections as (spot, candidate, T_base_camera),
        number of detections)."""
        obs = self.observe()
        partial = []
        loose = unexplained(obs.candidates, obs.T_base_camera, view_id)
        self.sightings += loose
        uv = [xy for s in loose for xy in s.keypoints.values()]
        self.looks.append((view_id, np.asarray(obs.T_base_camera, float), np.array(uv, float).reshape(-1, 2)))
        for c in obs.candidates:
            why = partial_reason(c, self.valid, self.card.keypoints_3d, obs.T_base_camera, self.camera.K, self.size)
            if c.T_base_object is not None:
                merge(found, Found(c, [view_id], why, relooked), self.radius, self.size, may_cross=self.may_cross)
            if why:
                spot = spot_on_table(c, obs.T_base_camera, self.camera, self.table_z + 0.5 * float(self.size[2]))
                if spot is not None:
                    partial.append((spot, c, obs.T_base_camera, why))
        return partial, len(obs.candidates)

    def _in_view(self, spot: np.ndarray, inset: float = 0.25, near: float = 0.5) -> list[tuple[int, np.ndarray, bool]]:
        """The survey views that had `spot` (its point at half the object's height) at least `inset` of the object's
        projected length inside the valid image: (view id, T_base_camera, whether the view saw no keypoint that no
        pose explains within `near` of that length of it)."""
        X = np.array([float(spot[0]), float(spot[1]), self.table_z + 0.5 * float(self.size[2])])
        K = np.asarray(self.camera.K, float)
        dist = np.asarray(self.camera.dist, float).ravel() if self.camera.dist is not None else np.zeros(5)
        H, W = self.valid.shape
        a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        ring = np.stack([np.cos(a), np.sin(a)], axis=1)
        out = []
        for vid, T, uv in self.looks:
            if vid >= self._first_relook:
                continue
            Xc = T[:3, :3].T @ (X - T[:3, 3])
            if Xc[2] <= 0.05:
                continue
            p = cv2.projectPoints(Xc[None], np.zeros(3), np.zeros(3), K, dist)[0].reshape(2)
            L = float(K[0, 0]) * float(max(self.size[:2])) / float(Xc[2])
            pts = np.round(np.vstack([p, p + inset * L * ring])).astype(int)
            if ((pts < 0) | (pts >= [W, H])).any() or not self.valid[pts[:, 1], pts[:, 0]].all():
                continue
            out.append((vid, T, not (len(uv) and (np.linalg.norm(uv - p, axis=1) < near * L).any())))
        return out

    def empty_at(self, spot: np.ndarray, T_base_camera: np.ndarray) -> list[int]:
        """The survey views other than the one at T_base_camera that had `spot` well in view (`_in_view`) and saw
        nothing there that no pose explains: views where an object standing there would have shown."""
        return [vid for vid, T, empty in self._in_view(spot) if empty and not np.allclose(T, T_base_camera, atol=1e-6)]

    def miss_rate(self, found: list[Found]) -> float:
        """How often this survey's views missed what stood well in them: of the (whole posed instance, survey view
        with it well in view) pairs, the share where the view neither posed it nor saw anything there that no pose
        explains, with one miss and one sighting added (a few pairs prove little)."""
        seen = missed = 0
        for f in found:
            if f.partial or f.multiview:
                continue
            for vid, _, empty in self._in_view(f.cand.T_base_object[:3, 3]):
                seen += 1
                missed += empty and vid not in f.views
        return (missed + 1) / (seen + 2)

    def _explained(self, c: Candidate, T_base_camera: np.ndarray, found: list[Found], max_px: float = 25.0) -> bool:
        """Whether some posed estimate (whole or partial) accounts for a detection: its own pose, or the detection's
        keypoints lying within `max_px` (median, at least 2 shared) of that estimate's keypoints projected into the
        view that saw it (two detections of one object, or a look-alike on it), or at least 2 of them within half
        that and all of them on the estimate's projected box (one object's detection with some keypoints misplaced:
        drill seed 0's view 4, 4 and 6 px off for two keypoints, 50 and 90 px for the other two), or every one of
        them inside the projected box of some whole posed estimate (keypoints of touching neighbours grouped as one:
        the sim's paper boxes, extinguishers)."""
        if c.T_base_object is not None:
            return True
        ids = [k for k in c.instance.keypoints if k < len(self.card.keypoints_3d)]
        if len(ids) < 2:
            return False
        uv = np.array([c.instance.keypoints[k] for k in ids], float)
        X_obj = np.asarray(self.card.keypoints_3d, float)[ids]
        hx, hy, hz = 0.5 * float(self.size[0]), 0.5 * float(self.size[1]), float(self.size[2])
        box = np.array([[sx * hx, sy * hy, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, hz)])
        T_cb = np.linalg.inv(T_base_camera)
        on_some = np.zeros(len(uv), bool)
        for f in found:
            T = T_cb @ f.cand.T_base_object
            proj = self._project(X_obj, T)
            if proj is None:
                continue
            d = np.linalg.norm(proj - uv, axis=1)
            if float(np.median(d)) < max_px:
                return True
            corners = self._project(box, T)
            if corners is None:
                continue
            if (d < 0.5 * max_px).sum() >= 2:
                lo, hi = corners.min(axis=0) - max_px, corners.max(axis=0) + max_px
                if ((uv >= lo) & (uv <= hi)).all():
                    return True
            if not f.partial:
                hull = cv2.convexHull(corners.astype(np.float32))
                on_some |= np.array([cv2.pointPolygonTest(hull, (float(u), float(v)), False) >= 0 for u, v in uv])
        # every keypoint on some whole posed instance's outline (its box's hull in this view): a detection that
        # mixes neighbours' keypoints (its refused pose tens of cm off the table), not an object of its own
        return bool(on_some.all())

    def _project(self, X_obj: np.ndarray, T_camera_object: np.ndarray) -> np.ndarray | None:
        """Pixels of object-frame points in a view (None when one lies behind or at the camera)."""
        X = X_obj @ T_camera_object[:3, :3].T + T_camera_object[:3, 3]
        if (X[:, 2] <= 0.05).any():
            return None
        K = np.asarray(self.camera.K, float)
        return np.stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]], axis=1)

    def _posed_by_views(self, found: list[Found]) -> list[Found]:
        """Instances no single view posed, posed by the views' unexplained keypoints together (multiview_pose); one
        that lands on an instance already found (centre within the merge radius or footprints overlapping) is that
        instance's leftovers, not a new one."""
        if not self.sightings:
            return []
        K, dist = np.asarray(self.camera.K, float), self.camera.dist
        out: list[Found] = []
        for m in fit_instances(self.sightings, self.card.keypoints_3d, K, dist, self.table_z):
            p = m.T_base_object[:3, 3]
            if any(np.linalg.norm(f.cand.T_base_object[:2, 3] - p[:2]) < self.radius
                   or footprint_overlap(f.cand.T_base_object, m.T_base_object, self.size) > 0.3
                   for f in found + out):
                continue
            yaw = np.degrees(np.arctan2(m.T_base_object[1, 0], m.T_base_object[0, 0]))
            self.log(f"posed from {len(m.views)} views together (no single view posed it): ({p[0]:.3f}, "
                     f"{p[1]:.3f}) m, yaw {yaw:.1f} deg, keypoints {m.keypoint_ids}, reproj {m.rms_px:.1f} px")
            out.append(multiview_found(m, self.sightings, self._first_relook))
        return out

    def _settle_crossings(self, found: list[Found], q_high: np.ndarray | None) -> tuple[int, int]:
        """For each pair of estimates that cross over each other, close looks at each from its support viewpoint
        and, until the pair is told apart, from the next reachable views (`crossing_tries` per instance; both are
        usually in view). Where one of them is seen lying across the other (leaning, robot.geometry.pose.fit_leaning, and
        raised over it, `_leaning`) in some look (survey views, re-looks, these) and the other is seen, and never so,
        the first takes its best leaning pose, the other its best upright one, and the other is `covered_by` the first;
        else the pair is left to the overlap rule (`drop_overlapping`: two crossing estimates of one object).
        Returns (looks, looks skipped because the way down was blocked)."""
        pairs = [(a, b) for i, a in enumerate(found) for b in found[i + 1:]
                 if crossing(a.cand.T_base_object, b.cand.T_base_object)
                 and footprint_overlap(a.cand.T_base_object, b.cand.T_base_object, self.size) > 0.02]
        looks = blocked = 0
        T_ov = (self.T_object_view if self.T_object_view is not None or not self.view_poses
                else np.asarray(self.view_poses[0], float))
        for a, b in pairs:
            views = {id(f): self._reachable(distinct_poses(self.crossing_poses(f.cand.T_base_object, T_ov)))
                     for f in (a, b)}
            for _ in range(self.crossing_tries):
                for f in (a, b):
                    if self._on_top(a, b) is not None:
                        break
                    T_f = f.cand.T_base_object
                    q = next(views[id(f)], None)
                    if q is None:
                        continue
                    if q_high is not None:
                        self.move_to(q_high)
                    looks += 1
                    self.log(f"crossing look {looks} at ({T_f[0, 3]:.2f}, {T_f[1, 3]:.2f}) m: which of the two "
                             "crossing there lies on the other?")
                    if self.move_to(q) is False:
                        self.log(f"crossing look {looks} skipped: the way down to it is blocked")
                        blocked += 1
                        continue
                    obs = self.observe_leaning()
                    for g in (a, b):
                        T_g = g.cand.T_base_object
                        mine = [c for c in obs.candidates if c.T_base_object is not None
                                and same_instance(c.T_base_object, T_g, self.size, may_cross=True)]
                        if mine:
                            g.observations.append(min(mine, key=lambda c: float(np.linalg.norm(
                                c.T_base_object[:2, 3] - T_g[:2, 3]))))
            top = self._on_top(a, b)
            if top is None:
                lean_a, lean_b = (bool(self._leaning(f, g)) for f, g in ((a, b), (b, a)))
                self.log(f"the estimates at ({a.cand.T_base_object[0, 3]:.2f}, {a.cand.T_base_object[1, 3]:.2f}) and "
                         f"({b.cand.T_base_object[0, 3]:.2f}, {b.cand.T_base_object[1, 3]:.2f}) m cross, and "
                         + ("both are" if lean_a and lean_b else "neither is")
                         + " seen lying across the other: the overlap rule decides")
                continue
            low = b if top is a else a
            lean = self._leaning(top, low)
            best = lambda cs: min(cs, key=lambda c: float(c.pose.reproj_error_px))  # noqa: E731
            flat = [c for c in low.observations if not lies_across(c.T_base_object, self.table_z)]
            top.cand, low.cand = best(lean), best(flat or low.observations)  # the lower one stands on the table
            low.covered_by = top
            t, lo = top.cand.T_base_object[:3, 3], low.cand.T_base_object[:3, 3]
            self.log(f"the instance at ({t[0]:.2f}, {t[1]:.2f}) m lies across the one at ({lo[0]:.2f}, {lo[1]:.2f}) m "
                     f"(seen leaning {lean_deg(top.cand.T_base_object):.0f} deg over it in {len(lean)} of "
                     f"{len(top.observations)} looks, the other never in {len(low.observations)}): that one is "
                     "covered")
        return looks, blocked

    def _on_top(self, a: Found, b: Found) -> Found | None:
        """Of two crossing estimates, the one some look saw lying across the other (`_leaning`) while the other was
        seen and never so; None when the looks so far do not tell."""
        lean = {id(f): bool(self._leaning(f, g)) for f, g in ((a, b), (b, a))}
        return next((f for f, g in ((a, b), (b, a)) if lean[id(f)] and not lean[id(g)] and g.observations), None)

    def _leaning(self, f: Found, other: Found) -> list[Candidate]:
        """f's observations that lie across `other`: leaning (`lies_across`) with the bottom raised, at the centre of
        where the two footprints overlap, by at least half the object's height above the table (it rests on the
        other there: the sim's hammers 3.5-4.4 cm, 0.9-1.1 x their height; a lower one's false lean from a
        neighbour's mixed-in keypoints is not raised so)."""
        out = []
        for c in f.observations:
            T = c.T_base_object
            if not lies_across(T, self.table_z):
                continue
            kind, pts = cv2.rotatedRectangleIntersection(*(table_rect(X, self.size) for X in
                                                           (T, other.cand.T_base_object)))
            if kind == cv2.INTERSECT_NONE or pts is None or len(pts) < 3:
                continue
            p = pts.reshape(-1, 2).mean(axis=0)
            n, o = T[:3, 2], T[:3, 3]
            z = o[2] - (n[0] * (p[0] - o[0]) + n[1] * (p[1] - o[1])) / n[2]  # its bottom plane over p
            if z - self.table_z >= 0.5 * float(self.size[2]):
                out.append(c)
        return out

    def _reachable(self, poses: list[np.ndarray]):
        """Joints of the reachable poses, lazily in order, those whose arm keeps out (`keeps_out`) first: a re-look
        from near the base otherwise rests the upper arm, or puts the tool, on the tall object it looks at."""
        later = []
        for T in poses:
            q = self.reach(T)
            if q is None:
                continue
            if self.keeps_out is None or self.keeps_out(q):
                yield q
            else:
                later.append(q)
        yield from later

    def run(self, survey_joints: list[np.ndarray], extra_joints: list[np.ndarray] | None = None) -> SurveyResult:
        found: list[Found] = []
        self.sightings, self.looks = [], []
        pending: list = []
        n_det = 0
        views = list(survey_joints)
        k = blocked = 0
        while k < len(views):
            reached = self.move_to(views[k]) is not False
            k += 1
            if reached:
                self.log(f"observing from survey view {k}/{len(views)}")
                partial, n = self._look(k, found, False)
                pending += [p + (views[k - 1],) for p in partial]
                n_det += n
            else:
                self.log(f"survey view {k}/{len(views)} skipped: the way down to it is blocked")
                blocked += 1
            if k == len(views) and not found and not pending and extra_joints and len(views) == len(survey_joints):
                self.log("nothing seen: looking from the extra views too")
                views += list(extra_joints)
        n_views, relooks, looked_at, unresolved = len(views), 0, [], []
        self._first_relook = n_views + 1  # view ids above the survey's are re-looks
        found += self._posed_by_views(found)  # what the views pose together needs no re-look
        q_high = views[-1] if views else None  # re-looks are low: go back up between them and after them, so no
        # joint move sweeps the tool from one low pose to another through the objects
        for spot, c, T_bc, why, q_seen in pending:
            whole = [f for f in found if not f.partial
                     and np.linalg.norm(f.cand.T_base_object[:2, 3] - spot[:2]) < self.radius]
            if whole or any(np.linalg.norm(s[:2] - spot[:2]) < self.radius for s in looked_at):
                continue
            if not self.relook_posed and self._explained(c, T_bc, found):
                self.log(f"no re-look at ({spot[0]:.2f}, {spot[1]:.2f}) m: a posed estimate explains the detection there")
                continue
            empty = self.empty_at(spot, T_bc)
            p_miss = self.miss_rate(found) if empty else 1.0
            if empty and self.max_miss > 0 and p_miss ** len(empty) <= self.max_miss:
                self.log(f"no re-look at ({spot[0]:.2f}, {spot[1]:.2f}) m: survey view(s) {', '.join(map(str, empty))} "
                         f"had it well in view and saw nothing there that no pose explains (these views missed "
                         f"{100 * p_miss:.0f} % of what stood in them: all {len(empty)} missing one is "
                         f"{100 * p_miss ** len(empty):.1f} % likely)")
                unresolved.append(spot)
                continue
            if len(c.instance.keypoints) < self.relook_min_keypoints:
                self.log(f"a detection at ({spot[0]:.2f}, {spot[1]:.2f}) m with {len(c.instance.keypoints)} keypoint(s) "
                         "is too little evidence of an instance for a re-look")
                unresolved.append(spot)
                continue
            if relooks >= self.max_relooks:
                self.log(f"re-look limit ({self.max_relooks}) reached: a detection at ({spot[0]:.2f}, {spot[1]:.2f}) "
                         "is left unchecked")
                unresolved.append(spot)
                continue
            looked_at.append(spot)
            T_ov = nearest_view(self.view_poses, self.T_object_view, c.T_base_object, T_bc)
            T_bo = c.T_base_object if c.T_base_object is not None else pseudo_pose(spot, T_ov, T_bc, self.table_z)
            reachable = self._reachable(distinct_poses(self.relook_poses(T_bo, T_ov)))
            if self.wide_relook is not None and (q_wide := self.wide_relook(spot)) is not None:
                reachable = itertools.chain([q_wide], reachable)
            q = next(reachable, None)
            if q is None:
                self.log(f"re-look at ({spot[0]:.2f}, {spot[1]:.2f}): no view of it is reachable")
                unresolved.append(spot)
                continue
            for attempt in range(self.tries_per_spot):  # the support view first, then the next reachable variant
                if attempt and (q := next(reachable, None)) is None:
                    break
                if attempt and relooks >= self.max_relooks:
                    break
                relooks += 1
                frm = "a survey view centred on it" if self.wide_relook is not None and not attempt and q is q_wide \
                    else "its support view" if not attempt or self.wide_relook is not None else "another view"
                self.log(f"re-look {relooks} at ({spot[0]:.2f}, {spot[1]:.2f}) m from {frm}: "
                         + (why if not attempt else "still no pose there")
                         + (f" (survey view(s) {', '.join(map(str, empty))} had it in view, nothing there; they "
                            f"missed {100 * p_miss:.0f} % of what stood in them)"
                            if empty and not attempt else ""))
                if relooks > 1 and not self.moves_keep_clear:
                    self.move_to(q_seen)
                if self.move_to(q) is False:
                    self.log(f"re-look {relooks} skipped: the way down to it is blocked")
                    blocked += 1
                    q_high = q_seen
                    continue
                seen, n = self._look(n_views + relooks, found, True)
                n_det += n
                q_high = q_seen
                if any(not f.partial and np.linalg.norm(f.cand.T_base_object[:2, 3] - spot[:2]) < self.radius
                       for f in found):
                    break
                if not self.relook_posed and not any(
                        len(p[1].instance.keypoints) >= self.relook_min_keypoints
                        and np.linalg.norm(p[0][:2] - spot[:2]) < float(max(self.size[:2]))
                        and not self._explained(p[1], p[2], found) for p in seen):
                    self.log(f"no second re-look at ({spot[0]:.2f}, {spot[1]:.2f}) m: this look saw no evidence there "
                             "that a posed estimate does not explain")
                    break
            if not any(not f.partial and np.linalg.norm(f.cand.T_base_object[:2, 3] - spot[:2]) < self.radius
                       for f in found):
                unresolved.append(spot)
        if self.moves_keep_clear:
            q_high = None
        if self.may_cross:
            n, b = self._settle_crossings(found, q_high)
            relooks, blocked = relooks + n, blocked + b
            q_high = q_high if not n or self.moves_keep_clear else (views[-1] if views else None)
        if relooks and q_high is not None:
            self.move_to(q_high)
        found = drop_overlapping(found, self.size, log=self.log)
        found += self._posed_by_views(found)
        # a spot that another instance's pose now explains (found there, even partly in view) is not unresolved
        unresolved = [p for p in unresolved
                      if not any(np.linalg.norm(f.cand.T_base_object[:2, 3] - p[:2]) < self.radius
                                 or on_footprint(p, f.cand.T_base_object, self.size) for f in found)]
        return SurveyResult(order_left_to_right(found), n_det, n_views, relooks, unresolved=unresolved,
                            blocked=blocked)
