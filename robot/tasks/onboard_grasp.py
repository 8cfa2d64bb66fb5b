"""Suction grasps from an onboarded object's own top surface: its height at the first view's pixels by a plane
sweep of level planes over the onboarding's views (windowed NCC of the views warped onto each plane), then flat,
large-enough patches ranked by their distance from a centre-of-mass estimate (the surface's columns down to the
table, weighted by height)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import cv2

#: radius (m) of the flat patch around a grasp: the sim's 3 x 3 cm pad plus the surface sampling's slack
PATCH_M = 0.018
#: a patch is flat when its points lie within this of their plane (m) and the plane is within MAX_TILT_DEG of level
FLAT_M = 0.0015
MAX_TILT_DEG = 15.0
#: and large enough when its disc holds this fraction of the grid points a full one holds and reaches RIM_M (the
#: pad's half-width less 1 mm) in every one of N_SECTORS directions: a strip narrower than the pad is no patch
MIN_COVER = 0.6
RIM_M = 0.014
N_SECTORS = 16


@dataclass
class SurfaceGrasp:
    """A suction grasp on the measured surface: the point (object frame), its patch's size and flatness, the
    distance from the centre-of-mass estimate (m), and the patch's points."""

    point: np.ndarray
    n_points: int
    flat_mm: float
    com_m: float


def _box(a: np.ndarray, win: int) -> np.ndarray:
    return cv2.boxFilter(a, -1, (win, win), normalize=True, borderType=cv2.BORDER_REPLICATE)


def height_sweep(K: np.ndarray, views: list[tuple[np.ndarray, np.ndarray]], z_values: np.ndarray, win: int = 9,
                 keep_frac: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plane sweep of level planes: for every pixel of the first of `views` (grey float32 image, T_base_camera), the
    base-frame height in `z_values` whose plane maps the other views onto it most alike (windowed NCC, the mean of
    the best `keep_frac` of the views), its score, and its margin over any height more than 5 mm away."""
    g0, T0 = views[0]
    h, w = g0.shape
    Kinv = np.linalg.inv(K)
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)
    d = (np.c_[corners, np.ones(4)] @ Kinv.T) @ T0[:3, :3].T
    m0, v0 = _box(g0, win), _box(g0 * g0, win) - _box(g0, win) ** 2
    scores = np.full((len(z_values), h, w), -1.0, np.float32)
    k = max(min(2, len(views) - 1), int(np.ceil(keep_frac * (len(views) - 1))))
    for j, z in enumerate(z_values):
        t = (z - T0[2, 3]) / d[:, 2]
        X = T0[:3, 3] + t[:, None] * d
        each = []
        for g, T in views[1:]:
            Ti = np.linalg.inv(T)
            xc = X @ Ti[:3, :3].T + Ti[:3, 3]
            if (xc[:, 2] <= 1e-3).any() or (t <= 0).any():
                continue
            uv = (xc @ K.T)[:, :2] / xc[:, 2:]
            H = cv2.getPerspectiveTransform(corners.astype(np.float32), uv.astype(np.float32))
            wi = cv2.warpPerspective(g, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
            ok = np.isfinite(wi)
            wi = np.where(ok, wi, 0.0).astype(np.float32)
            m1 = _box(wi, win)
            cov = _box(g0 * wi, win) - m0 * m1
            v1 = _box(wi * wi, win) - m1 ** 2
            ncc = cov / np.sqrt(np.maximum(v0 * v1, 1e-12))
            inside = _box(ok.astype(np.float32), win) > 0.999
            each.append(np.where(inside & (v0 > 1e-5) & (v1 > 1e-5), ncc, -1.0))
        if each:
            e = np.stack(each, axis=-1)  # (h, w, V): the views last, where partitioning is fast
            scores[j] = e.mean(-1) if k >= e.shape[-1] else -np.partition(-e, k - 1, axis=-1)[..., :k].mean(-1)
    best = np.argmax(scores, axis=0)
    top = np.take_along_axis(scores, best[None], 0)[0]
    far = np.abs(z_values[:, None, None] - z_values[best][None]) > 0.005
    rival = np.where(far, scores, -1.0).max(axis=0)
    return z_values[best], top, top - rival


def surface_points(K: np.ndarray, views: list[tuple[np.ndarray, np.ndarray]], region: np.ndarray,
                   z_range: tuple[float, float], step_px: int = 4, min_ncc: float = 0.8,
                   min_margin: float = 0.05) -> np.ndarray:
    """(N, 3) base-frame points of the level surfaces seen in the first of `views` (grey float32, T_base_camera),
    one every `step_px` inside `region` (x0, y0, x1, y1 px) where a height in z_range is clear (NCC >= min_ncc,
    clear of any other height by min_margin); plain or unseen pixels give nothing."""
    zs = np.arange(z_range[0], z_range[1] + 1e-9, 0.001)
    zmap, score, margin = height_sweep(K, views, zs)
    x0, y0, x1, y1 = (int(v) for v in region)
    vs, us = np.mgrid[y0:y1 + 1:step_px, x0:x1 + 1:step_px]
    # a best height at the sweep's lower end is no peak: the table (or what lies below the range) pulls it there
    ok = (score[vs, us] >= min_ncc) & (margin[vs, us] >= min_margin) & (zmap[vs, us] > zs[0] + 0.0015)
    u, v, z = us[ok], vs[ok], zmap[vs, us][ok]
    T0 = views[0][1]
    d = (np.c_[u, v, np.ones(len(u))] @ np.linalg.inv(K).T) @ T0[:3, :3].T
    t = (z - T0[2, 3]) / d[:, 2]
    return T0[:3, 3] + t[:, None] * d


def propose_grasps(points: np.ndarray, table_z: float, spacing_m: float, n: int = 4,
                   min_apart_m: float = 0.02) -> list[SurfaceGrasp]:
    """Ranked suction grasps on flat, large-enough patches of surface `points` (object frame, z up, the table at
    `table_z`) sampled every `spacing_m`: nearest the centre-of-mass estimate first, each at least min_apart_m
    from those before; [] when no patch qualifies."""
    P = np.asarray(points, float)
    if len(P) < 3:
        return []
    h = np.clip(P[:, 2] - table_z, 0.0, None)
    com = (P[:, :2] * h[:, None]).sum(0) / max(h.sum(), 1e-9)
    full = np.pi * PATCH_M ** 2 / spacing_m ** 2
    stats = [_patches(P[k:k + 256], P, full) for k in range(0, len(P), 256)]  # (256, N) blocks bound the memory
    ok, cnt, c, normal, dev = (np.concatenate(a) for a in zip(*stats))
    cands = []
    for i in np.flatnonzero(ok):
        z = c[i, 2] - ((P[i, :2] - c[i, :2]) @ normal[i, :2]) / normal[i, 2]  # the patch plane under the point
        cands.append(SurfaceGrasp(np.array([P[i, 0], P[i, 1], z]), int(cnt[i]), 1000 * float(dev[i]),
                                  float(np.linalg.norm(P[i, :2] - com))))
    cands.sort(key=lambda g: g.com_m)
    chosen: list[SurfaceGrasp] = []
    for g in cands:
        if all(np.linalg.norm(g.point[:2] - c.point[:2]) >= min_apart_m for c in chosen):
            chosen.append(g)
        if len(chosen) == n:
            break
    return chosen


def grasps_from_views(result: dict, camera, table_z: float, n: int = 3) -> list[SurfaceGrasp]:
    """Ranked surface grasps (object frame) of an onboarding result (Onboarder.run): the level-plane sweep over its
    first placement's views, seen from the user's first view, between the table and 3 cm above the top keypoint."""
    views = [v for v in result["views"] if v.placement == 0]
    if len(views) < 3:
        return []
    T_bo = result["T_base_object"]
    K, dist = np.asarray(camera.K, float), np.asarray(camera.dist, float)

    def gray(rgb: np.ndarray) -> np.ndarray:
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        return cv2.undistort(g, K, dist) if np.any(dist) else g

    top = float(np.max(result["keypoints_3d"][:, 2]))
    h, w = views[0].rgb.shape[:2]
    P = surface_points(K, [(gray(v.rgb), v.T_base_camera) for v in views], np.array([0, 0, w - 1, h - 1]),
                       (table_z + 0.006, table_z + top + 0.03))
    Po = (P - T_bo[:3, 3]) @ T_bo[:3, :3]
    dist_m = float(np.linalg.norm(views[0].T_base_camera[:3, 3] - T_bo[:3, 3]))
    return propose_grasps(Po, 0.0, 4 * dist_m / float(K[0, 0]), n=n)


def _patches(A: np.ndarray, P: np.ndarray, full: float) -> tuple[np.ndarray, ...]:
    """For each point of A, its patch among P: (ok, point count, centroid, upward normal, largest deviation)."""
    off = P[None, :, :] - A[:, None, :]  # (a, N, 3): point j seen from point i
    r = np.linalg.norm(off[..., :2], axis=-1)
    M = r <= PATCH_M
    n = M.sum(1)
    c = (M[..., None] * P[None]).sum(1) / np.maximum(n, 1)[:, None]
    Q = np.where(M[..., None], P[None] - c[:, None], 0.0)
    _, vecs = np.linalg.eigh(np.einsum("nji,njk->nik", Q, Q))
    normal = vecs[:, :, 0] * np.where(vecs[:, 2:3, 0] < 0, -1.0, 1.0)  # the least-spread direction, pointing up
    dev = np.where(M, np.abs(np.einsum("nji,ni->nj", Q, normal)), 0.0).max(1)
    tilt = np.degrees(np.arccos(np.clip(np.abs(normal[:, 2]), 0.0, 1.0)))
    rim_i, rim_j = np.nonzero(M & (r >= RIM_M))
    sector = (np.floor((np.arctan2(off[rim_i, rim_j, 1], off[rim_i, rim_j, 0]) + np.pi) / (2 * np.pi) * N_SECTORS)
              .astype(int) % N_SECTORS)
    hit = np.zeros((len(A), N_SECTORS), bool)
    hit[rim_i, sector] = True
    ok = (n >= max(3, MIN_COVER * full)) & (dev <= FLAT_M) & (tilt <= MAX_TILT_DEG) & hit.all(1)
    return ok, n, c, normal, dev
