"""Classical one-shot, multi-instance keypoint baseline: SIFT matching + sequential RANSAC homographies.

Each query SIFT feature is matched to its two nearest support features (Lowe's ratio test), so every instance of
the object can claim the same support feature. A RANSAC homography (support -> query) is fitted on the matches,
its inliers become one instance and are removed, and the search repeats while enough inliers remain. The support
keypoints are transferred to each instance through its homography.
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from anyokp.errors import AnyOKPError
from anyokp.imageio import to_rgb_uint8
from anyokp.metrics import min_keypoints as default_min_keypoints


class SiftBaseline:
    """SIFT + ratio test + sequential multi-instance RANSAC homographies; `learn` once, then `detect` per frame."""

    def __init__(self, ratio: float = 0.75, ransac_px: float = 6.0, min_inliers: int = 8, max_instances: int = 8,
                 duplicate_px: float = 20.0, n_features: int = 0, min_keypoints: int | None = None, seed: int = 0):
        if not 0.0 < ratio < 1.0:
            raise AnyOKPError(f"ratio {ratio} must lie in (0, 1): Lowe's test keeps a match closer than ratio x the second")
        if min_inliers < 4:
            raise AnyOKPError(f"min_inliers {min_inliers}: a homography needs at least 4 matches")
        self.ratio, self.ransac_px, self.min_inliers = float(ratio), float(ransac_px), int(min_inliers)
        self.max_instances, self.duplicate_px, self.seed = int(max_instances), float(duplicate_px), int(seed)
        self.min_keypoints = min_keypoints
        self.sift = cv2.SIFT_create(nfeatures=int(n_features))
        self.matcher = cv2.BFMatcher(cv2.NORM_L2)
        self.keypoints: np.ndarray | None = None
        self.timings: dict[str, float] = {}

    def learn(self, support_rgb: np.ndarray, keypoints: np.ndarray, mask: np.ndarray | None = None) -> None:
        """SIFT features of the support image (inside the mask when given) and its (K, 2) keypoints to transfer."""
        gray = cv2.cvtColor(to_rgb_uint8(support_rgb, "support image"), cv2.COLOR_RGB2GRAY)
        m = None
        if mask is not None:
            mask = np.asarray(mask)
            mask = mask[..., 0] if mask.ndim == 3 else mask
            if mask.shape != gray.shape:
                raise AnyOKPError(f"mask is {mask.shape[1]}x{mask.shape[0]} but the support image is "
                                  f"{gray.shape[1]}x{gray.shape[0]}: use a mask of the image's size")
            m = (mask > 0).astype(np.uint8) * 255
        kp, des = self.sift.detectAndCompute(gray, m)
        if des is None or len(kp) < self.min_inliers:
            raise AnyOKPError(f"only {0 if des is None else len(kp)} SIFT features on the support object: "
                              f"it needs at least {self.min_inliers} (more texture or a larger support view)")
        self.support_xy = np.array([k.pt for k in kp], np.float32)
        self.support_des = des
        kps = np.asarray(keypoints, np.float64)
        if kps.ndim != 2 or kps.shape[1] != 2 or len(kps) < 2:
            raise AnyOKPError(f"keypoints have shape {kps.shape}: expected (K, 2) rows of [u, v] pixels, K >= 2")
        self.keypoints = kps

    def detect(self, query_rgb: np.ndarray) -> list[dict[int, tuple[float, float]]]:
        """Instances {k: (u, v)} found by sequential RANSAC, best (most inliers) first; timings in `self.timings`."""
        if self.keypoints is None:
            raise AnyOKPError("SiftBaseline.detect called before learn(): learn from the support image first")
        t0 = time.perf_counter()
        rgb = to_rgb_uint8(query_rgb, "query image")
        H, W = rgb.shape[:2]
        kp, des = self.sift.detectAndCompute(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), None)
        instances: list[dict[int, tuple[float, float]]] = []
        if des is not None and len(kp) >= self.min_inliers:
            knn = self.matcher.knnMatch(des, self.support_des, k=2)
            good = [m[0] for m in knn if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
            src = np.array([self.support_xy[m.trainIdx] for m in good], np.float32).reshape(-1, 2)
            dst = np.array([kp[m.queryIdx].pt for m in good], np.float32).reshape(-1, 2)
            instances = self._sequential_ransac(src, dst, W, H)
        self.timings = {"total": time.perf_counter() - t0}
        return instances

    def _sequential_ransac(self, src: np.ndarray, dst: np.ndarray, W: int, H: int) -> list[dict[int, tuple[float, float]]]:
        """Fit, take inliers as one instance, remove them, repeat while at least min_inliers support a homography."""
        mk = self.min_keypoints if self.min_keypoints is not None else default_min_keypoints(len(self.keypoints))
        cv2.setRNGSeed(self.seed)
        found: list[tuple[int, np.ndarray, np.ndarray]] = []
        for _ in range(4 * self.max_instances):
            if len(src) < self.min_inliers or len(found) >= self.max_instances:
                break
            Hm, inl = cv2.findHomography(src, dst, cv2.RANSAC, self.ransac_px, maxIters=2000, confidence=0.995)
            if Hm is None:
                break
            inl = inl.ravel().astype(bool)
            if inl.sum() < self.min_inliers:
                break
            src, dst = src[~inl], dst[~inl]
            if not _plausible(Hm):
                continue
            uv = cv2.perspectiveTransform(self.keypoints.reshape(-1, 1, 2), Hm).reshape(-1, 2)
            inside = np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
            if inside.sum() < mk:
                continue
            if any(np.median(np.linalg.norm(uv - prev, axis=1)) < self.duplicate_px for _, prev, _ in found):
                continue  # leftover matches of an instance already found
            found.append((int(inl.sum()), uv, inside))
        found.sort(key=lambda f: -f[0])
        return [{int(k): (float(uv[k, 0]), float(uv[k, 1])) for k in np.flatnonzero(inside)} for _, uv, inside in found]


def _plausible(Hm: np.ndarray, max_scale: float = 8.0) -> bool:
    """A homography that keeps orientation and changes scale by less than max_scale (no mirror, no collapse)."""
    A = Hm[:2, :2] / Hm[2, 2]
    det = float(np.linalg.det(A))
    return det > 0 and 1.0 / max_scale**2 < det < max_scale**2 and abs(Hm[2, 0]) + abs(Hm[2, 1]) < 5e-3
