"""Posing an instance that no single survey view poses, from several views at once (the survey's last step).

Two touching duplicates often come out of grouping as detections that mix their keypoints, so no keypoint subset of
one view fits on the table; yet every view gets some of each instance's keypoints right, and the views' camera poses
are known. An upright object on the table puts keypoint k at the known height table_z + keypoints_3d[k, 2], so each
detected keypoint of any view is one point on that height's plane (its ray meets it once). Pairs of such points with
different keypoint names propose upright poses (x, y, yaw; 2D Kabsch on two points); every observation of every view
votes for the pose that reprojects it within a few pixels (RANSAC); the winner is refined on the reprojection error in
all its views (scipy least squares) and stands only when several views and keypoints agree on it. A neighbour's stray
keypoint reprojects far off and is left out. The pose is on the table by construction (the same surface the
single-view `_on_surface` fit uses), so the agreement across views is the check that counts; evidence is counted per
viewpoint (two looks from one camera pose are one).

Why not triangulate each keypoint (robot/triangulate.py) and fit the card to the 3D points: with the height known,
a keypoint that only one view got right still counts (in the traced failures most keypoints of the unposed instance
were right in one or two views only), and two keypoints already fix an upright pose.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares


@dataclass
class Sighting:
    """Keypoints of one detection no pose explains (id -> distorted pixel) and the camera pose it was seen from."""

    keypoints: dict[int, tuple[float, float]]
    T_base_camera: np.ndarray
    view: int
    score: float = 0.0


@dataclass
class Pooled:
    """Every sighting's keypoints as flat arrays: keypoint id, undistorted pixel, sighting index, view id and
    viewpoint (views from one camera pose, e.g. a re-look repeated from the same place, share a viewpoint)."""

    ids: np.ndarray  # (N,) int
    uv: np.ndarray  # (N, 2) undistorted pixels (pinhole K)
    sighting: np.ndarray  # (N,) int
    view: np.ndarray  # (N,) int
    viewpoint: np.ndarray  # (N,) int
    T_cam_base: np.ndarray  # (S, 4, 4) each sighting's inverse camera pose


@dataclass
class MultiViewPose:
    """An upright base-frame pose that several views agree on, with the observations that support it."""

    T_base_object: np.ndarray
    rms_px: float
    views: list[int]
    keypoint_ids: list[int]
    inliers: list[tuple[int, int]] = field(default_factory=list)  # (sighting index, keypoint id)


def pool(sightings: list[Sighting], K: np.ndarray, dist: np.ndarray | None) -> Pooled:
    """Flatten the sightings' keypoints and undistort them once (the rest of the fit is a plain pinhole)."""
    ids, uv, sid, view = [], [], [], []
    for s, sg in enumerate(sightings):
        for k, p in sg.keypoints.items():
            ids.append(int(k))
            uv.append(p)
            sid.append(s)
            view.append(sg.view)
    K = np.asarray(K, float)
    d = np.zeros(5) if dist is None else np.asarray(dist, float).ravel()
    uv = np.asarray(uv, float).reshape(-1, 2)
    if len(uv) and np.any(d):
        uv = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, d, P=K).reshape(-1, 2)
    Tcb = np.array([np.linalg.inv(np.asarray(s.T_base_camera, float)) for s in sightings]).reshape(-1, 4, 4)
    sid = np.asarray(sid, int)
    vp = viewpoints([s.T_base_camera for s in sightings])
    return Pooled(np.asarray(ids, int), uv, sid, np.asarray(view, int), vp[sid], Tcb)


def viewpoints(T_base_cameras: list[np.ndarray], tol_m: float = 0.01, tol_deg: float = 3.0) -> np.ndarray:
    """(S,) viewpoint index of each camera pose: poses within tol_m and tol_deg (optical axis) of an earlier one
    share its index (two looks from one place are one view's worth of evidence, not two)."""
    reps: list[np.ndarray] = []
    out = np.zeros(len(T_base_cameras), int)
    cos_tol = np.cos(np.radians(tol_deg))
    for s, T in enumerate(T_base_cameras):
        T = np.asarray(T, float)
        same = [i for i, R in enumerate(reps) if np.linalg.norm(R[:3, 3] - T[:3, 3]) < tol_m
                and float(R[:3, 2] @ T[:3, 2]) > cos_tol]
        if not same:
            reps.append(T)
        out[s] = same[0] if same else len(reps) - 1
    return out


def lift(p: Pooled, kp3d: np.ndarray, K: np.ndarray, table_z: float, min_down: float = 0.2) -> np.ndarray:
    """(N, 2) base-frame x-y where each observation's ray meets its keypoint's height plane (NaN where the ray runs
    nearly level or upward, `min_down` being the least downward slope of its unit direction)."""
    Kinv = np.linalg.inv(np.asarray(K, float))
    rays_c = np.c_[p.uv, np.ones(len(p.uv))] @ Kinv.T  # camera frame
    R_bc = np.transpose(p.T_cam_base[p.sighting, :3, :3], (0, 2, 1))  # base <- camera
    c = -np.einsum("nij,nj->ni", R_bc, p.T_cam_base[p.sighting, :3, 3])  # camera centres in the base frame
    d = np.einsum("nij,nj->ni", R_bc, rays_c)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    z = table_z + np.asarray(kp3d, float)[p.ids, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (z - c[:, 2]) / d[:, 2]
    xy = c[:, :2] + s[:, None] * d[:, :2]
    xy[(d[:, 2] > -min_down) | (s <= 0)] = np.nan
    return xy


def pair_hypotheses(xy: np.ndarray, ids: np.ndarray, kp3d: np.ndarray, min_sep_m: float = 0.02,
                    len_tol_m: float = 0.03) -> np.ndarray:
    """(H, 3) upright poses (x, y, yaw) from every pair of lifted observations of two different keypoints whose
    distance matches the model's (within len_tol_m) and whose model points lie at least min_sep_m apart in x-y."""
    i, j = np.triu_indices(len(ids), 1)
    m = np.asarray(kp3d, float)[:, :2]
    dm = m[ids[j]] - m[ids[i]]
    do = xy[j] - xy[i]
    lm, lo = np.linalg.norm(dm, axis=1), np.linalg.norm(do, axis=1)
    ok = (ids[i] != ids[j]) & (lm >= min_sep_m) & np.isfinite(lo) & (np.abs(lo - lm) <= len_tol_m)
    i, j, dm, do = i[ok], j[ok], dm[ok], do[ok]
    yaw = np.arctan2(do[:, 1], do[:, 0]) - np.arctan2(dm[:, 1], dm[:, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    mid_m = 0.5 * (m[ids[i]] + m[ids[j]])
    t = 0.5 * (xy[i] + xy[j]) - np.stack([c * mid_m[:, 0] - s * mid_m[:, 1], s * mid_m[:, 0] + c * mid_m[:, 1]], 1)
    return np.c_[t, yaw]


def residuals_px(params: np.ndarray, p: Pooled, kp3d: np.ndarray, K: np.ndarray, table_z: float) -> np.ndarray:
    """(H, N) pixel distance of each observation from its keypoint reprojected under each upright pose (inf where
    the point falls behind the camera)."""
    P = np.asarray(kp3d, float)[p.ids]  # (N, 3) model points per observation
    params = np.atleast_2d(params)
    c, s = np.cos(params[:, 2])[:, None], np.sin(params[:, 2])[:, None]
    X = np.stack([c * P[:, 0] - s * P[:, 1] + params[:, :1], s * P[:, 0] + c * P[:, 1] + params[:, 1:2],
                  np.broadcast_to(table_z + P[:, 2], c.shape[:1] + P[:, 2].shape)], axis=-1)  # (H, N, 3) base
    R, t = p.T_cam_base[p.sighting, :3, :3], p.T_cam_base[p.sighting, :3, 3]
    Xc = np.einsum("nij,hnj->hni", R, X) + t[None]
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * Xc[..., 0] / z + K[0, 2]
        v = K[1, 1] * Xc[..., 1] / z + K[1, 2]
    r = np.hypot(u - p.uv[:, 0], v - p.uv[:, 1])
    return np.where(z > 1e-3, r, np.inf)


def refine(x0: np.ndarray, p: Pooled, sel: np.ndarray, kp3d: np.ndarray, K: np.ndarray,
           table_z: float) -> np.ndarray:
    """(x, y, yaw) minimising the selected observations' reprojection error (Levenberg-Marquardt, all views)."""
    q = _subset(p, sel)
    return least_squares(lambda x: _signed_residuals(x, q, kp3d, K, table_z), x0, method="lm" if 2 * int(sel.sum()) >= 3 else "trf", x_scale=[0.01, 0.01, 0.1]).x


def _subset(p: Pooled, sel: np.ndarray) -> Pooled:
    return Pooled(p.ids[sel], p.uv[sel], p.sighting[sel], p.view[sel], p.viewpoint[sel], p.T_cam_base)


def _signed_residuals(x: np.ndarray, p: Pooled, kp3d: np.ndarray, K: np.ndarray, table_z: float) -> np.ndarray:
    """Stacked (du, dv) of the observations under one upright pose, for least squares."""
    P = np.asarray(kp3d, float)[p.ids]
    c, s = np.cos(x[2]), np.sin(x[2])
    X = np.c_[c * P[:, 0] - s * P[:, 1] + x[0], s * P[:, 0] + c * P[:, 1] + x[1], table_z + P[:, 2]]
    Xc = np.einsum("nij,nj->ni", p.T_cam_base[p.sighting, :3, :3], X) + p.T_cam_base[p.sighting, :3, 3]
    z = np.maximum(Xc[:, 2], 1e-3)
    return np.c_[K[0, 0] * Xc[:, 0] / z + K[0, 2] - p.uv[:, 0], K[1, 1] * Xc[:, 1] / z + K[1, 2] - p.uv[:, 1]].ravel()


def upright_T(x: np.ndarray, table_z: float) -> np.ndarray:
    """4x4 base-frame pose of an upright object at (x, y) on the table, turned by yaw about z."""
    T = np.eye(4)
    c, s = np.cos(x[2]), np.sin(x[2])
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [x[0], x[1], table_z]
    return T


def _one_per_keypoint(r: np.ndarray, p: Pooled, inl: np.ndarray) -> np.ndarray:
    """The inliers with one observation per (viewpoint, keypoint): of two detections from one viewpoint that both
    hold keypoint k near the pose, the closer one counts (the other is a neighbour's or the same look repeated)."""
    idx = np.flatnonzero(inl)
    order = idx[np.lexsort((r[idx], p.ids[idx], p.viewpoint[idx]))]
    v, k = p.viewpoint[order], p.ids[order]
    first = np.r_[True, (np.diff(v) != 0) | (np.diff(k) != 0)]
    keep = np.zeros_like(inl)
    keep[order[first]] = True
    return keep


def fit_instances(sightings: list[Sighting], kp3d: np.ndarray, K: np.ndarray, dist: np.ndarray | None,
                  table_z: float, tol_px: float = 12.0, max_rms_px: float = 8.0, min_keypoints: int = 3,
                  min_viewpoints: int = 2, min_observations: int = 5, max_rounds: int = 8,
                  max_hypotheses: int = 20000) -> list[MultiViewPose]:
    """Upright poses that several views' unexplained keypoints agree on, best supported first.

    Greedy RANSAC: the pose with the most observations within tol_px is refined on them (twice, re-deciding the
    inliers, one per viewpoint and keypoint), and kept when its inliers come from at least `min_viewpoints` camera
    poses, hold `min_keypoints` different keypoints and `min_observations` in all (3 unknowns against 2 per
    observation) and reproject with an RMS error of at most max_rms_px; its observations are then spent and the next
    is sought, for at most `max_rounds` rounds. Past `max_hypotheses` pair hypotheses a fixed random sample of them
    is scored (memory: the score table is hypotheses x observations)."""
    K = np.asarray(K, float)
    if not sightings:
        return []
    p = pool(sightings, K, dist)
    if len(p.ids) < min_observations:
        return []
    hyp = pair_hypotheses(lift(p, kp3d, K, table_z), p.ids, kp3d)
    if not len(hyp):
        return []
    if len(hyp) > max_hypotheses:
        hyp = hyp[np.random.default_rng(0).choice(len(hyp), max_hypotheses, replace=False)]
    R = residuals_px(hyp, p, kp3d, K, table_z)  # (H, N)
    free = np.ones(len(p.ids), bool)
    out: list[MultiViewPose] = []
    for _ in range(max_rounds):
        votes = ((R < tol_px) & free[None]).sum(axis=1)
        h = int(np.argmax(votes))
        if votes[h] < min_observations:
            break
        x, inl = hyp[h], (R[h] < tol_px) & free
        for _ in range(2):
            inl = _one_per_keypoint(residuals_px(x, p, kp3d, K, table_z)[0], p, inl)
            x = refine(x, p, inl, kp3d, K, table_z)
            r = residuals_px(x, p, kp3d, K, table_z)[0]
            inl = _one_per_keypoint(r, p, (r < tol_px) & free)
        free &= ~((R[h] < tol_px) | inl)  # the hypothesis' votes are spent whether or not it stands
        pose = _accept(x, r, inl, p, table_z, max_rms_px, min_keypoints, min_viewpoints, min_observations)
        if pose is not None:
            out.append(pose)
    return out


def refine_from(x0: np.ndarray, sightings: list[Sighting], kp3d: np.ndarray, K: np.ndarray, dist: np.ndarray | None,
                table_z: float, tol_px: float = 10.0, rounds: int = 3, min_observations: int = 4
                ) -> MultiViewPose | None:
    """An upright pose refined from a known one, x0 = (x, y, yaw), on every sighting's keypoints within tol_px of it
    (one per viewpoint and keypoint, the inliers re-decided each round): several looks at one object posed together.
    None when fewer than `min_observations` agree."""
    K = np.asarray(K, float)
    if not sightings:
        return None
    p = pool(sightings, K, dist)
    x = np.asarray(x0, float)

    def inliers(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = residuals_px(x, p, kp3d, K, table_z)[0]
        return r, _one_per_keypoint(r, p, r < tol_px)

    r, inl = inliers(x)
    for _ in range(rounds):
        if int(inl.sum()) < min_observations:
            return None
        x = refine(x, p, inl, kp3d, K, table_z)
        r, inl = inliers(x)
    if int(inl.sum()) < min_observations:
        return None
    idx = np.flatnonzero(inl)
    return MultiViewPose(upright_T(x, table_z), float(np.sqrt(np.mean(r[inl] ** 2))), sorted(set(p.view[idx].tolist())),
                         sorted(set(p.ids[idx].tolist())), list(zip(p.sighting[idx].tolist(), p.ids[idx].tolist())))


def _accept(x: np.ndarray, r: np.ndarray, inl: np.ndarray, p: Pooled, table_z: float, max_rms_px: float,
            min_keypoints: int, min_viewpoints: int, min_observations: int) -> MultiViewPose | None:
    """The refined pose as a MultiViewPose when enough viewpoints and keypoints agree on it closely enough."""
    if (int(inl.sum()) < min_observations or len(np.unique(p.viewpoint[inl])) < min_viewpoints
            or len(np.unique(p.ids[inl])) < min_keypoints):
        return None
    rms = float(np.sqrt(np.mean(r[inl] ** 2)))
    if rms > max_rms_px:
        return None
    idx = np.flatnonzero(inl)
    return MultiViewPose(upright_T(x, table_z), rms, sorted(set(p.view[idx].tolist())),
                         sorted(set(p.ids[idx].tolist())), list(zip(p.sighting[idx].tolist(), p.ids[idx].tolist())))
