"""Object pose in the camera frame from an instance's 2D keypoints and the card's 3D keypoints (OpenCV PnP).

A pose is given only when it is trustworthy: enough non-degenerate points, in front of the camera and a small
reprojection error; otherwise `T_camera_object` is None and `reason` says why.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations
from typing import Mapping

import cv2
import numpy as np

from robot.errors import RobotError

MIN_POINTS = 4
MIN_LEAN_DEG = 4.0   # a leaning pose that leans less is the upright one with noise
MIN_LEAN_POINTS = 5  # a leaning pose is fit to no fewer keypoints
PREFERRED_LEAN_PX = 6.0  # preferred without comparing it to the upright fit, a leaning pose must fit this well
UPRIGHT_OK_PX = 2.0  # an upright fit within this many pixels is not questioned by a leaning one


@dataclass
class PoseEstimate:
    """PnP result: T_camera_object (4x4) or None, RMS reprojection error over the inliers, inlier keypoint ids."""

    T_camera_object: np.ndarray | None
    reproj_error_px: float
    inliers: list[int] = field(default_factory=list)
    reason: str = ""

    @property
    def ok(self) -> bool:
        """Whether a pose was found."""
        return self.T_camera_object is not None


def _rvec_tvec_to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, float).reshape(3)
    return T


def _reproj_errors(obj: np.ndarray, img: np.ndarray, rvec, tvec, K, dist) -> np.ndarray:
    proj = cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(-1, 2)
    return np.linalg.norm(proj - img, axis=1)


def _spread(points: np.ndarray) -> np.ndarray:
    """Singular values of the centred point set (its extents along its principal axes)."""
    return np.linalg.svd(points - points.mean(axis=0), compute_uv=False)


def _degenerate(obj: np.ndarray, img: np.ndarray, min_spread_m: float, min_spread_px: float) -> str:
    s3, s2 = _spread(obj), _spread(img)
    if s3[0] < min_spread_m:
        return "the 3D keypoints are (nearly) coincident"
    if s3[1] < 1e-3 * s3[0] or s3[1] < min_spread_m / 4:
        return "the 3D keypoints are (nearly) colinear"
    if s2[0] < min_spread_px:
        return "the image keypoints are (nearly) coincident"
    if s2[1] < 0.02 * s2[0] or s2[1] < min_spread_px / 4:
        return "the image keypoints are (nearly) colinear"
    return ""


def _solve_refine(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray):
    """SQPNP initial guess refined with Levenberg-Marquardt; returns (rvec, tvec) or None."""
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    return rvec, tvec


def _upright_T(p: np.ndarray) -> np.ndarray:
    """Object pose in the support frame from (x, y, z, yaw): upright, rotated about the support's z only."""
    c, s = np.cos(p[3]), np.sin(p[3])
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = p[:3]
    return T


def fit_upright(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray, T_support_camera: np.ndarray,
                T_camera_init: np.ndarray, yaw_starts: int = 8, z: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """4-DoF PnP (x, y, z, yaw) for an object standing upright on a horizontal support whose frame is
    T_support_camera's parent (e.g. the robot base, z up); returns (T_camera_object, per-point errors in px).
    With `z` (the support's height) the fit has 3 DoF, which removes most of the error along the viewing ray.

    Several yaw starts avoid the mirror-flip minima that plague full 6-DoF PnP on few, noisy, near-planar points.
    """
    from scipy.optimize import least_squares

    T_cs = np.linalg.inv(T_support_camera)
    T0 = T_support_camera @ T_camera_init
    yaw0 = float(np.arctan2(T0[1, 0], T0[0, 0]))
    # Undistort once so the residual is a plain pinhole projection (numpy, no OpenCV call per evaluation).
    uv = cv2.undistortPoints(img.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    f, c = np.array([K[0, 0], K[1, 1]]), K[:2, 2]

    R_cs, t_cs = T_cs[:3, :3], T_cs[:3, 3]
    ox, oy = obj[:, 0], obj[:, 1]
    free = [0, 1, 3] if z is not None else [0, 1, 2, 3]  # which of (x, y, z, yaw) the fit moves

    def camera_points(p):
        if z is not None:
            p = np.r_[p[:2], z, p[2]]
        cy, sy = np.cos(p[3]), np.sin(p[3])
        W = np.stack([cy * ox - sy * oy + p[0], sy * ox + cy * oy + p[1], obj[:, 2] + p[2]], 1)
        X = W @ R_cs.T + t_cs
        depth = np.where(np.abs(X[:, 2]) < 1e-6, 1e-6, X[:, 2])
        return X, depth, cy, sy

    def residual(p):
        X, depth, _, _ = camera_points(p)
        return (X[:, :2] / depth[:, None] * f + c - uv).ravel()

    def jacobian(p):
        # the analytic Jacobian: d(pixel)/dX (pinhole) times dX/d(x, y, z, yaw); 4-8x fewer residual calls than
        # finite differences, and the same minimum
        X, depth, cy, sy = camera_points(p)
        dW_dyaw = np.stack([-sy * ox - cy * oy, cy * ox - sy * oy, np.zeros_like(ox)], 1)
        dX = np.concatenate([np.broadcast_to(R_cs.T[None], (len(obj), 3, 3)),
                             (dW_dyaw @ R_cs.T)[:, None]], 1)[:, free]  # (N, params, 3)
        inv = 1.0 / depth
        du = f[0] * (dX[..., 0] * inv[:, None] - dX[..., 2] * (X[:, 0] * inv * inv)[:, None])
        dv = f[1] * (dX[..., 1] * inv[:, None] - dX[..., 2] * (X[:, 1] * inv * inv)[:, None])
        return np.stack([du, dv], 1).reshape(2 * len(obj), len(free))

    best = None
    t0 = T0[:3, 3] if z is None else T0[:2, 3]
    for yaw in yaw0 + np.linspace(0, 2 * np.pi, yaw_starts, endpoint=False):
        sol = least_squares(residual, np.r_[t0, yaw], jac=jacobian, method="lm", x_scale=[0.05] * len(t0) + [0.5])
        if best is None or sol.cost < best.cost:
            best = sol
    x = best.x if z is None else np.r_[best.x[:2], z, best.x[2]]
    T = T_cs @ _upright_T(x)
    return T, np.linalg.norm(best.fun.reshape(-1, 2), axis=1)


def lean_deg(T_support_object: np.ndarray) -> float:
    """How far an object's z axis leans from the support's (degrees): 0 for one standing upright on it."""
    return float(np.degrees(np.arccos(np.clip(np.asarray(T_support_object, float)[2, 2], -1.0, 1.0))))


def fit_leaning(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray, T_support_camera: np.ndarray,
                T_camera_upright: np.ndarray, support_z: float | None = None, size: np.ndarray | None = None,
                lean_starts: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """PnP of a leaning object started from an upright fit (the lean about the object's x and y axes starts at 0
    and, with `lean_starts` > 1, also at 10 deg toward each of the object's four sides): the local optimum near
    upright, for an object that lies across another, not the mirror flips a free 6-DoF PnP finds on few
    near-planar points. With `support_z` and `size` the object rests on the support at the lowest corner of its
    bottom (size[0] x size[1] about the origin), which fixes its height (5 DoF); else 6 DoF.
    Returns (T_camera_object, per-point errors in px)."""
    T, err = fit_leaning_looks([(obj, img, T_support_camera)], K, dist, T_support_camera @ T_camera_upright,
                               support_z, size, lean_starts)
    return np.linalg.inv(T_support_camera) @ T, err


def fit_leaning_looks(looks: list[tuple[np.ndarray, np.ndarray, np.ndarray]], K: np.ndarray, dist: np.ndarray,
                      T_support_init: np.ndarray, support_z: float | None = None, size: np.ndarray | None = None,
                      lean_starts: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """`fit_leaning` over several looks at one still object, each (3D keypoints, their pixels, T_support_camera):
    one leaning pose in the support frame (started from T_support_init's position and yaw) that explains them all.
    Returns (T_support_object, per-point errors in px over the looks in order)."""
    from scipy.optimize import least_squares

    yaw0 = float(np.arctan2(T_support_init[1, 0], T_support_init[0, 0]))
    f, c = np.array([K[0, 0], K[1, 1]]), K[:2, 2]
    prepared = [(np.asarray(o, float), cv2.undistortPoints(np.asarray(i, float).reshape(-1, 1, 2), K, dist,
                                                            P=K).reshape(-1, 2), np.linalg.inv(T_sc))
                for o, i, T_sc in looks]
    rests = support_z is not None and size is not None
    if rests:
        sx, sy = 0.5 * float(size[0]), 0.5 * float(size[1])
        corners = np.array([[sx, sy, 0.0], [sx, -sy, 0.0], [-sx, sy, 0.0], [-sx, -sy, 0.0]])

    def pose(p):
        if rests:
            p = np.r_[p[:2], 0.0, p[2:]]
        cy, sy_ = np.cos(p[3]), np.sin(p[3])
        Rz = np.array([[cy, -sy_, 0.0], [sy_, cy, 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = Rz @ cv2.Rodrigues(np.array([p[4], p[5], 0.0]))[0]
        T[:3, 3] = p[:3]
        if rests:
            T[2, 3] = support_z - float((corners @ T[2, :3]).min())
        return T

    def residual(p):
        T_so = pose(p)
        out = []
        for obj, uv, T_cs in prepared:
            T = T_cs @ T_so
            X = obj @ T[:3, :3].T + T[:3, 3]
            depth = np.where(np.abs(X[:, 2]) < 1e-6, 1e-6, X[:, 2])
            out.append((X[:, :2] / depth[:, None] * f + c - uv).ravel())
        return np.concatenate(out)

    leans = [(0.0, 0.0)] + [(a * np.cos(t), a * np.sin(t)) for a in [np.radians(10.0)]
                            for t in np.linspace(0, 2 * np.pi, 4, endpoint=False)][:max(0, lean_starts - 1)]
    n_res = 2 * sum(len(o) for o, _, _ in prepared)
    t0, scale = (T_support_init[:2, 3], [0.05] * 2) if rests else (T_support_init[:3, 3], [0.05] * 3)
    best = None
    for rx, ry in leans:
        sol = least_squares(residual, np.r_[t0, yaw0, rx, ry], method="lm" if n_res >= len(t0) + 3 else "trf",
                            x_scale=scale + [0.5, 0.2, 0.2])
        if best is None or sol.cost < best.cost:
            best = sol
    return pose(best.x), np.linalg.norm(best.fun.reshape(-1, 2), axis=1)


def _lying_across(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray, T_support_camera: np.ndarray,
                  T_upright: np.ndarray, support_z: float | None, size: np.ndarray | None, max_lean_deg: float,
                  max_reproj_px: float):
    """(rms, subset, T_camera_object) of a leaning pose (robot.geometry.pose.fit_leaning) over all points, then leaving one
    out (at least MIN_LEAN_POINTS: with 4 its 5 DoF fit a neighbour's mixed-in keypoints as readily as the object's
    own), when one leans between MIN_LEAN_DEG and max_lean_deg, reprojects within max_reproj_px and stands no lower
    than the support; None otherwise."""
    n = len(obj)
    for drop in range(0, min(1, n - MIN_LEAN_POINTS) + 1):
        fits = []
        for sub in combinations(range(n), n - drop):
            sub = np.array(sub)
            T, err = fit_leaning(obj[sub], img[sub], K, dist, T_support_camera, T_upright, support_z, size,
                                 lean_starts=5)
            fits.append((float(np.sqrt(np.mean(err ** 2))), sub, T))
        rms, sub, T = min(fits, key=lambda f: f[0])
        T_s = T_support_camera @ T
        low_ok = support_z is None or T_s[2, 3] >= support_z - 0.01
        if rms <= max_reproj_px and MIN_LEAN_DEG <= lean_deg(T_s) <= max_lean_deg and low_ok:
            return rms, sub, T
    return None


def estimate_pose(keypoints: Mapping[int, tuple[float, float]], keypoints_3d: np.ndarray, K: np.ndarray,
                  dist: np.ndarray | None = None, max_reproj_px: float = 4.0, ransac_px: float = 6.0,
                  max_depth_m: float = 5.0, T_support_camera: np.ndarray | None = None,
                  support_z: float | None = None, support_tol_m: float = 0.03,
                  max_lean_deg: float = 0.0, object_size: np.ndarray | None = None,
                  lean: str = "auto") -> PoseEstimate:
    """Pose of the object in the camera frame from keypoint id -> (u, v) and the (N, 3) model keypoints.

    Uses SQPNP (or EPnP inside RANSAC for 6+ points), rejects outliers, refines with solvePnPRefineLM and refuses
    the result when fewer than 4 inliers remain, the set is degenerate, the object would be behind the camera or
    beyond max_depth_m, or the RMS reprojection error exceeds max_reproj_px. With T_support_camera (the camera
    in a frame whose z is up, e.g. the robot base) the object is taken to stand upright on a horizontal surface
    and the pose is refit with 4 DoF (`fit_upright`), which is far steadier with few noisy keypoints. With
    `support_z` too (the surface's height in that frame) a 4-DoF pose more than support_tol_m off the surface is
    refused, and an accepted one is refit with its height fixed to the surface (3 DoF). With `max_lean_deg` (an
    object that may lie across another, leaning) a leaning pose (`fit_leaning`: resting on the surface at a corner
    of its bottom when `object_size` is given) replaces the upright one where the upright one is refused or
    explains the keypoints clearly worse (twice the leaning one's error plus a pixel) (`lean` "auto"); with `lean`
    "prefer" wherever one fits within PREFERRED_LEAN_PX (is either of two crossing instances leaning?), and with
    "require" only such a leaning pose stands (a target seen lying across another: an upright fit of it is
    centimetres off).
    """
    P = np.asarray(keypoints_3d, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise RobotError(f"keypoints_3d has shape {P.shape}: expected (N, 3) metres in the object frame")
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    bad = [k for k in keypoints if not 0 <= int(k) < len(P)]
    if bad:
        raise RobotError(f"keypoint ids {bad} are outside the card's {len(P)} keypoints: use the matching card")
    ids = sorted(int(k) for k in keypoints)
    if len(ids) < MIN_POINTS:
        return PoseEstimate(None, float("inf"), [], f"only {len(ids)} keypoints (PnP needs at least {MIN_POINTS})")
    obj = P[ids]
    img = np.array([keypoints[k] for k in ids], dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(img).all():
        return PoseEstimate(None, float("inf"), [], "non-finite image keypoints")
    size = float(_spread(P)[0]) if len(P) > 1 else 0.0
    reason = _degenerate(obj, img, min_spread_m=max(0.05 * size, 1e-4), min_spread_px=3.0)
    if reason:
        return PoseEstimate(None, float("inf"), [], reason)

    sel = np.arange(len(ids))
    if len(ids) >= 6:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, dist, flags=cv2.SOLVEPNP_EPNP,
                                                 reprojectionError=ransac_px, iterationsCount=200,
                                                 confidence=0.999)
        if ok and inl is not None and len(inl) >= MIN_POINTS:
            sel = np.sort(inl.ravel())
    best = None
    for subset in _subsets(sel):
        if _degenerate(obj[subset], img[subset], max(0.05 * size, 1e-4), 3.0):
            continue
        sol = _solve_refine(obj[subset], img[subset], K, dist)
        if sol is None:
            continue
        err = _reproj_errors(obj[subset], img[subset], *sol, K, dist)
        rms = float(np.sqrt(np.mean(err ** 2)))
        if best is None or rms < best[0]:
            best = (rms, subset, sol)
        if rms <= max_reproj_px:
            break
    if best is None:
        return PoseEstimate(None, float("inf"), [], "PnP found no solution")
    rms, subset, (rvec, tvec) = best
    T = _rvec_tvec_to_T(rvec, tvec)
    if T_support_camera is not None:
        T_full = T
        best_up = None
        for sub in _subsets(np.arange(len(ids))):
            T_up, err = fit_upright(obj[sub], img[sub], K, dist, np.asarray(T_support_camera, float), T_full)
            r = float(np.sqrt(np.mean(err ** 2)))
            if best_up is None or r < best_up[0]:
                best_up = (r, sub, T_up)
            if r <= max_reproj_px:
                break
        rms, subset, T = best_up
        T_free, refused = T, ""
        if support_z is not None:
            z_fit = float((T_support_camera @ T)[2, 3])
            off = abs(z_fit - support_z) > support_tol_m
            if off or rms > max_reproj_px:
                # Wrong keypoints (a neighbouring duplicate's) can lift or sink the free-height fit or spoil it;
                # on the surface (3 DoF) the others may still agree: the first subset of >= 4 keypoints that
                # fits within half of max_reproj_px stands (half: a mixed-up false instance must not pass).
                found = _on_surface(obj, img, K, dist, np.asarray(T_support_camera, float), T_full, support_z,
                                    0.5 * max_reproj_px)
                if found is None and off:
                    refused = f"the pose is {100 * (z_fit - support_z):+.0f} cm off the support surface"
                if found is not None:
                    rms, subset, T = found
            else:
                T, err = fit_upright(obj[subset], img[subset], K, dist, np.asarray(T_support_camera, float), T,
                                     yaw_starts=1, z=support_z)
                rms = float(np.sqrt(np.mean(err ** 2)))
        if lean not in ("auto", "prefer", "require"):
            raise RobotError(f"lean '{lean}': use auto, prefer or require")
        eager = lean != "auto"
        if max_lean_deg > 0 and (eager or refused or rms > min(max_reproj_px, UPRIGHT_OK_PX)):
            fit = _lying_across(obj, img, K, dist, np.asarray(T_support_camera, float), T_free, support_z,
                                object_size, max_lean_deg,
                                min(max_reproj_px, PREFERRED_LEAN_PX) if eager else max_reproj_px)
            if fit is not None and (eager or refused or rms > max_reproj_px or rms >= 2.0 * fit[0] + 1.0):
                (rms, subset, T), refused = fit, ""
            elif lean == "require":
                refused = f"no leaning pose fits within {min(max_reproj_px, PREFERRED_LEAN_PX):.0f} px"
        if refused:
            return PoseEstimate(None, rms, [ids[i] for i in subset], refused)
    inliers = [ids[i] for i in subset]
    depths = (T[:3, :3] @ obj[subset].T).T[:, 2] + T[2, 3]
    if (depths <= 0).any():
        return PoseEstimate(None, rms, inliers, "the pose puts keypoints behind the camera")
    if T[2, 3] > max_depth_m:
        return PoseEstimate(None, rms, inliers, f"the pose is {T[2, 3]:.1f} m away (limit {max_depth_m} m)")
    if rms > max_reproj_px:
        return PoseEstimate(None, rms, inliers, f"reprojection error {rms:.1f} px exceeds {max_reproj_px} px")
    return PoseEstimate(T, rms, inliers, "")


def _on_surface(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray, T_support_camera: np.ndarray,
                T_init: np.ndarray, support_z: float, max_reproj_px: float):
    """(rms, subset, T_camera_object) of the first keypoint subset (all, then leave one out, then leave two out,
    always >= MIN_POINTS) whose 3-DoF fit on the surface reprojects within max_reproj_px; None when none does."""
    n = len(obj)
    for drop in range(0, min(2, n - MIN_POINTS) + 1):
        fits = []
        for sub in combinations(range(n), n - drop):
            sub = np.array(sub)
            T, err = fit_upright(obj[sub], img[sub], K, dist, T_support_camera, T_init, z=support_z)
            fits.append((float(np.sqrt(np.mean(err ** 2))), sub, T))
        rms, sub, T = min(fits, key=lambda f: f[0])
        if rms <= max_reproj_px:
            return rms, sub, T
    return None


def _subsets(sel: np.ndarray):
    """The RANSAC inlier set first, then (for small sets) every leave-one-out subset with at least 4 points."""
    yield sel
    if len(sel) > MIN_POINTS:
        for sub in combinations(sel.tolist(), len(sel) - 1):
            yield np.array(sub)
