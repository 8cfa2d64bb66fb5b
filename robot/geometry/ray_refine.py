"""A clicked keypoint's depth along its ray, by multi-view photo-consistency (plane-sweep NCC).

The user's click in the first view fixes the keypoint's ray exactly; only its depth is unknown. A small patch
around the click, taken as a local plane (depth x normal hypotheses), is warped into every other view that saw the
keypoint, and the hypothesis with the best mean normalised cross-correlation wins. This reaches sub-millimetre
depth where 2D detections on a 64x64 grid (10 px cells) cannot, and needs no CAD model.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np


@dataclass
class RayFit:
    """The refined point (base frame), its mean NCC over the views used, and how many views took part."""

    point: np.ndarray
    ncc: float  # the aggregate score of the best hypothesis
    n_views: int
    depth_m: float
    per_view: np.ndarray  # (V,) NCC of each view at the best hypothesis (-1 where the patch left the image)
    rival_ncc: float = -1.0  # the best score of another peak along the ray (see refine_on_ray), -1 if none
    rival_depth_m: float = float("nan")
    #: how far along the ray (m) the score stays within `width_drop` of its best around the fit: a wide peak means
    #: the views cannot fix the depth (a patch on an outline, or an edge along the epipolar lines)
    peak_width_m: float = 0.0
    #: how far (m) the best depth of a smaller patch (radius `small_radius`) lies from this fit, and its score: a
    #: patch across an outline or a depth step fits the larger patch's dominant structure, its centre another depth
    small_shift_m: float = 0.0
    small_ncc: float = -1.0


def _normals(n: int = 40, max_tilt_deg: float = 70.0) -> np.ndarray:
    """Unit directions on a cap of half-angle max_tilt_deg about +z (Fibonacci spiral), +z first."""
    i = np.arange(n)
    cos_t = 1.0 - (1.0 - np.cos(np.radians(max_tilt_deg))) * i / max(1, n - 1)
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    s = np.sqrt(1.0 - cos_t ** 2)
    return np.stack([s * np.cos(phi), s * np.sin(phi), cos_t], axis=1)


def _zncc_rows(a: np.ndarray) -> np.ndarray:
    a = a - a.mean(axis=-1, keepdims=True)
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-6)


def refine_on_ray(K: np.ndarray, T_ref: np.ndarray, gray_ref: np.ndarray, uv_ref: Sequence[float],
                  others: Sequence[tuple[np.ndarray, np.ndarray]], X_init: np.ndarray, radius: int = 10,
                  span_m: float = 0.03, step_m: float = 0.001, fine_step_m: float = 0.0001,
                  keep_frac: float = 0.5, min_z: float | None = None, rival_m: float = 0.005,
                  rival_dip: float = 0.02, width_drop: float = 0.02, small_radius: int = 3,
                  small_span_m: float = 0.015) -> RayFit | None:
    """Best depth on the reference ray through uv_ref: grey images (float32) and camera poses (base frame) of the
    other views in `others`; X_init (base frame) seeds the search within +-span_m. Each hypothesis scores the mean
    NCC of its best `keep_frac` of the views (views that do not see the point must not decide). Depths whose point lies
    below `min_z` (base z; the table top plus a margin) are not considered: a patch on the object's outline that
    shows the table correlates best where it lies on the table. The best other peak (more than `rival_m` away and
    `rival_dip` above the valley between) is returned too: a score close to it means the depth is ambiguous (a ray
    that grazes a surface, a repeated texture). The best depth of a patch of `small_radius` within +-small_span_m of
    the fit is returned too (small_shift_m): far from the fit, the patch's centre lies at another depth than most of
    the patch. None when no view can score."""
    if not others:
        return None
    sweep = _PlaneSweep(K, T_ref, gray_ref, uv_ref, others, radius, keep_frac)
    if not sweep.ok:
        return None
    rc, C0, normals, scores = sweep.rc, sweep.C0, sweep.normals, sweep.scores
    d_init = float((np.asarray(X_init, float) - C0) @ rc)

    def penalty(depths: np.ndarray) -> np.ndarray:
        """(D,) inf where the patch centre would lie below min_z, else 0."""
        if min_z is None:
            return np.zeros(len(depths))
        return np.where(C0[2] + depths * rc[2] < min_z, np.inf, 0.0)

    coarse = d_init + np.arange(-span_m, span_m + 1e-12, step_m)
    coarse = coarse[coarse > 0.05]
    if not len(coarse):
        return None
    sc = scores(coarse, normals) - penalty(coarse)[:, None]
    if not np.isfinite(sc).any():
        return None
    di, mi = np.unravel_index(np.argmax(sc), sc.shape)
    fine = coarse[di] + np.arange(-step_m, step_m + 1e-12, fine_step_m)
    ncc_f = scores(fine, normals)
    sf = ncc_f - penalty(fine)[:, None]
    dj, mj = np.unravel_index(np.argmax(sf), sf.shape)
    d = float(fine[dj])
    if 0 < dj < len(fine) - 1:  # parabola through the best depth and its neighbours
        a, b, c = sf[dj - 1, mj], sf[dj, mj], sf[dj + 1, mj]
        den = a - 2 * b + c
        if den < 0:
            d += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) * fine_step_m
    pv = scores(np.array([d]), normals[mj:mj + 1], per_view=True)[:, 0, 0]
    prof = sc.max(axis=1)  # the coarse score profile along the ray, best normal per depth
    rival = _rival_peak(coarse, prof, d, rival_m, rival_dip)
    small_shift, small_ncc = 0.0, -1.0
    if 0 < small_radius < radius:
        small = _PlaneSweep(K, T_ref, gray_ref, uv_ref, others, small_radius, keep_frac)
        near = d + np.arange(-small_span_m, small_span_m + 1e-12, step_m / 2)
        near = near[near > 0.05]
        if small.ok and len(near):
            ps = small.scores(near, small.normals).max(axis=1) - penalty(near)
            k = int(np.argmax(ps))
            if np.isfinite(ps[k]):
                small_shift, small_ncc = abs(float(near[k]) - d), float(ps[k])
    return RayFit(C0 + d * rc, float(ncc_f[dj, mj]), len(others), d, pv,
                  float(prof[rival]) if rival is not None else -1.0,
                  float(coarse[rival]) if rival is not None else float("nan"),
                  peak_width(coarse, prof, int(di), width_drop), small_shift, small_ncc)


class _PlaneSweep:
    """The reference patch of a click and its ray; scores (depth, normal) hypotheses by NCC in the other views."""

    def __init__(self, K: np.ndarray, T_ref: np.ndarray, gray_ref: np.ndarray, uv_ref: Sequence[float],
                 others: Sequence[tuple[np.ndarray, np.ndarray]], radius: int, keep_frac: float) -> None:
        self.K = np.asarray(K, float)
        self.others, self.keep_frac = others, keep_frac
        Kinv = np.linalg.inv(self.K)
        R0, self.C0 = T_ref[:3, :3], T_ref[:3, 3]
        g = np.arange(-radius, radius + 1, dtype=np.float64)
        du, dv = np.meshgrid(g, g)
        P = np.stack([uv_ref[0] + du.ravel(), uv_ref[1] + dv.ravel()], axis=1)  # (N, 2) reference patch pixels
        ref = cv2.remap(gray_ref, P[:, 0].astype(np.float32)[None], P[:, 1].astype(np.float32)[None],
                        cv2.INTER_LINEAR)
        self.ref = _zncc_rows(ref.astype(np.float64).ravel())
        self.ok = bool(np.isfinite(self.ref).all() and np.abs(self.ref).sum() >= 1e-3)
        self.n = len(P)
        self.rays = (np.c_[P, np.ones(len(P))] @ Kinv.T) @ R0.T  # (N, 3) base-frame ray directions
        rc = R0 @ Kinv @ np.array([uv_ref[0], uv_ref[1], 1.0])
        self.rc = rc / np.linalg.norm(rc)
        # plane normals facing the reference camera: the cap about -rc
        z = -self.rc
        x = np.cross(z, [0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.cross(z, [1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        self.normals = _normals() @ np.stack([x, np.cross(z, x), z], axis=1).T  # (M, 3)

    def scores(self, depths: np.ndarray, ns: np.ndarray, per_view: bool = False) -> np.ndarray:
        """(D, M) aggregate NCC of every (depth, normal) hypothesis, or (V, D, M) per view."""
        C0, rays, K = self.C0, self.rays, self.K
        X0 = C0[None] + depths[:, None] * self.rc[None]  # (D, 3) patch centres on the ray
        # for every (depth, normal): where each patch ray meets the plane through X0 with that normal
        num = ((X0 - C0)[:, None, :] * ns[None]).sum(-1)  # (D, M)
        den = rays @ ns.T  # (N, M)
        t = num[:, :, None] / np.where(np.abs(den.T) < 1e-9, 1e-9, den.T)[None]  # (D, M, N)
        X = C0 + t[..., None] * rays[None, None]  # (D, M, N, 3)
        each = []
        for gray, T in self.others:
            Ti = np.linalg.inv(T)
            xc = X @ Ti[:3, :3].T + Ti[:3, 3]
            front = xc[..., 2] > 1e-3
            uv = (xc @ K.T)[..., :2] / np.where(front, xc[..., 2], 1.0)[..., None]
            mu = uv[..., 0].reshape(-1, self.n).astype(np.float32)
            mv = uv[..., 1].reshape(-1, self.n).astype(np.float32)
            s = cv2.remap(gray, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
            s = _zncc_rows(s.astype(np.float64)).reshape(t.shape)
            c = np.nan_to_num((s * self.ref[None, None]).sum(-1), nan=-1.0)
            each.append(np.where(front.all(-1), c, -1.0))
        each = np.stack(each)  # (V, D, M)
        if per_view:
            return each
        # views that do not see the point (occluded, off the image) score low: the best ones decide, at least 2
        k = max(min(2, len(self.others)), int(np.ceil(self.keep_frac * len(self.others))))
        return -np.sort(-each, axis=0)[:k].mean(axis=0)


def point_view_ncc(K: np.ndarray, T_ref: np.ndarray, gray_ref: np.ndarray, uv_ref: Sequence[float],
                   others: Sequence[tuple[np.ndarray, np.ndarray]], X: np.ndarray, radius: int = 10) -> np.ndarray:
    """(V,) how well each of `others` (grey image, camera pose) shows the clicked patch at the known point X on its
    ray: the NCC of the best local plane through X (-1 where the patch leaves a view). Says which views see X."""
    if not others:
        return np.zeros(0)
    sweep = _PlaneSweep(K, T_ref, gray_ref, uv_ref, others, radius, 1.0)
    if not sweep.ok:
        return np.full(len(others), -1.0)
    d = float((np.asarray(X, float) - sweep.C0) @ sweep.rc)
    return sweep.scores(np.array([d]), sweep.normals, per_view=True)[:, 0].max(axis=1)


def peak_width(depths: np.ndarray, prof: np.ndarray, best: int, drop: float) -> float:
    """The extent (same unit as depths) of the run of samples around index `best` whose score stays within `drop`
    of prof[best]: 0 for a one-sample peak."""
    ok = np.isfinite(prof) & (prof >= prof[best] - drop)
    below = np.flatnonzero(~ok[:best + 1])
    above = np.flatnonzero(~ok[best:])
    lo = below[-1] + 1 if len(below) else 0
    hi = best + above[0] - 1 if len(above) else len(prof) - 1
    return float(depths[hi] - depths[lo])


def _rival_peak(depths: np.ndarray, prof: np.ndarray, best: float, min_gap: float, min_dip: float) -> int | None:
    """Index of the highest other peak of a score profile along the ray: a local maximum more than min_gap from
    `best` with a dip of at least min_dip below it on the way to `best` (a shoulder of the best peak is no rival)."""
    ok = np.isfinite(prof)
    p = np.where(ok, prof, -np.inf)
    peak = ok & np.r_[True, p[1:] >= p[:-1]] & np.r_[p[:-1] >= p[1:], True]
    ib = int(np.argmin(np.abs(depths - best)))
    out, top = None, -np.inf
    for i in np.flatnonzero(peak & (np.abs(depths - best) > min_gap)):
        lo, hi = (i, ib) if i < ib else (ib, i)
        if p[i] - p[lo:hi + 1].min() >= min_dip and p[i] > top:
            out, top = int(i), p[i]
    return out
