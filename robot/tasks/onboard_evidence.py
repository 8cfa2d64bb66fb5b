"""The evidence independent of a keypoint's ray fit: the 2D detections in the other views, each against the fit's
projection and triangulated among themselves, compared with the fit along the first view's ray (onboarding's
doubt rule asks a second click where they disagree), and, in sim only, the fit's direct error against the truth."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from robot.geometry.triangulate import TriangulationError, project, projection_matrix, triangulate


@dataclass
class Evidence:
    """How the other views' detections agree with a ray fit (None where they cannot say)."""

    n_other: int  # detections in views other than the clicked one
    max_px: float | None  # the worst of them against the fit's projection (px)
    tri_depth_mm: float | None  # the fit's depth along the click's ray minus their triangulation's (< 0: nearer)
    tri_dz_mm: float | None  # the fit's height minus their triangulation's (base z)
    tri_ray_mm: float | None  # how far their triangulation lies from the click's ray
    tri_rms_px: float | None  # their triangulation's own reprojection RMS

    def to_json(self) -> dict:
        """Rounded, for report.json."""
        r = lambda v, n=2: None if v is None else round(float(v), n)  # noqa: E731
        return {"other_detections": self.n_other, "others_max_px": r(self.max_px), "others_depth_mm": r(self.tri_depth_mm),
                "others_dz_mm": r(self.tri_dz_mm), "others_ray_mm": r(self.tri_ray_mm), "others_rms_px": r(self.tri_rms_px)}


def other_views_evidence(K: np.ndarray, T0: np.ndarray, X: np.ndarray, T_others: Sequence[np.ndarray],
                         uv_others: np.ndarray, max_reproj_px: float = 3.0, min_angle_deg: float = 3.0) -> Evidence:
    """The detections uv_others (N, 2, undistorted) of views at T_others against the ray fit X (base frame) of the
    first view at T0: each one's pixel residual, and where 2 or more triangulate, their point against X along the ray."""
    uv = np.asarray(uv_others, float).reshape(-1, 2)
    n = len(uv)
    if n == 0:
        return Evidence(0, None, None, None, None, None)
    X = np.asarray(X, float)
    res = np.array([np.linalg.norm(project(projection_matrix(K, T), X[None])[0] - q) for T, q in zip(T_others, uv)])
    out = Evidence(n, float(res.max()), None, None, None, None)
    if n < 2:
        return out
    try:
        t = triangulate([K] * n, list(T_others), uv, max_reproj_px, min_angle_deg)
    except TriangulationError:
        return out
    c0 = np.asarray(T0, float)[:3, 3]  # the first camera's centre
    ray = X - c0
    ray = ray / np.linalg.norm(ray)
    s_fit, s_tri = float((X - c0) @ ray), float((t.point - c0) @ ray)
    off = np.linalg.norm((t.point - c0) - s_tri * ray)
    out.tri_depth_mm, out.tri_dz_mm = 1000 * (s_fit - s_tri), 1000 * float(X[2] - t.point[2])
    out.tri_ray_mm, out.tri_rms_px = 1000 * float(off), t.rms_px
    return out


def truth_error_mm(K: np.ndarray, X: np.ndarray, T_views: Sequence[np.ndarray], uv_truth: np.ndarray) -> dict | None:
    """Sim only, for the report: X against the truth triangulated from the views' true pixels (undistorted): the
    direct error and its height part (mm); None where fewer than 2 views show the truth."""
    uv = np.asarray(uv_truth, float).reshape(-1, 2)
    if len(uv) < 2:
        return None
    try:
        t = triangulate([K] * len(uv), list(T_views), uv, 3.0, 1.0)
    except TriangulationError:
        return None
    return {"direct_mm": round(1000 * float(np.linalg.norm(np.asarray(X, float) - t.point)), 2),
            "dz_mm": round(1000 * float(X[2] - t.point[2]), 2)}
