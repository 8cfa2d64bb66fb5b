"""Real-photo test scenes: a cat-face print (scikit-image's 'chelsea' photo) pasted 2-3 times, rotated, scaled
and re-lit, on a different real-photo background (brick / gravel), with exact ground-truth keypoints."""
from __future__ import annotations

import importlib.util
import os

import cv2
import numpy as np

NAMES = ["left_eye", "right_eye", "nose", "forehead"]
# keypoints in the crop chelsea[20:290, 100:360]
CROP = (100, 20, 360, 290)
KEYPOINTS = np.array([[68.0, 93.0], [222.0, 117.0], [162.0, 218.0], [145.0, 40.0]])


def _data(name: str) -> np.ndarray:
    d = os.path.join(importlib.util.find_spec("skimage").submodule_search_locations[0], "data")
    img = cv2.imread(os.path.join(d, name), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def object_crop() -> np.ndarray:
    x0, y0, x1, y1 = CROP
    return _data("chelsea.png")[y0:y1, x0:x1].copy()


def _background(name: str, tint: tuple[float, float, float], size: tuple[int, int]) -> np.ndarray:
    bg = cv2.resize(_data(name), size, interpolation=cv2.INTER_LINEAR).astype(np.float32)
    return np.clip(bg * np.asarray(tint, np.float32), 0, 255).astype(np.uint8)


def _paste(canvas: np.ndarray, obj: np.ndarray, center, angle_deg: float, scale: float, gain: float,
           gamma: float, tint) -> np.ndarray:
    """Paste obj rotated/scaled about its centre at `center`; returns the 2x3 affine from object to canvas."""
    h, w = obj.shape[:2]
    M = cv2.getRotationMatrix2D((w / 2, h / 2), angle_deg, scale)
    M[:, 2] += np.asarray(center) - np.array([w / 2, h / 2])
    lit = np.clip(255.0 * (obj / 255.0) ** gamma * gain * np.asarray(tint), 0, 255).astype(np.uint8)
    H, W = canvas.shape[:2]
    warped = cv2.warpAffine(lit, M, (W, H), flags=cv2.INTER_LINEAR)
    alpha = cv2.warpAffine(np.ones((h, w), np.float32), M, (W, H), flags=cv2.INTER_LINEAR)[..., None]
    canvas[:] = (canvas * (1 - alpha) + warped * alpha).astype(np.uint8)
    return M


def support_scene() -> tuple[np.ndarray, np.ndarray]:
    """The support image (one upright copy on gravel, neutral light) and its 4 keypoints."""
    canvas = _background("gravel.png", (0.75, 0.8, 0.85), (640, 480))
    M = _paste(canvas, object_crop(), (320, 240), 0.0, 0.9, 1.0, 1.0, (1, 1, 1))
    return canvas, KEYPOINTS @ M[:, :2].T + M[:, 2]


def query_scene(seed: int, n: int | None = None) -> tuple[np.ndarray, list[dict[int, tuple[float, float]]]]:
    """A 640x480 query: 2-3 copies, rotation +-20 deg, scale 0.72-0.98 of the support copy, re-lit, on brick; GT keypoints per copy."""
    rng = np.random.default_rng(seed)
    n = n or int(rng.integers(2, 4))
    canvas = _background("brick.png", (0.9, 0.7, 0.55) if seed % 2 else (0.6, 0.65, 0.8), (640, 480))
    slots = [(160, 130), (480, 130), (160, 350), (480, 350)]
    order = rng.permutation(4)[:n]
    gt = []
    for s in order:
        cx, cy = slots[s]
        center = (cx + rng.uniform(-8, 8), cy + rng.uniform(-5, 5))
        M = _paste(canvas, object_crop(), center, rng.uniform(-20, 20), rng.uniform(0.65, 0.88),
                   rng.uniform(0.75, 1.25), rng.uniform(0.8, 1.25), rng.uniform(0.85, 1.15, 3))
        uv = KEYPOINTS @ M[:, :2].T + M[:, 2]
        gt.append({k: (float(u), float(v)) for k, (u, v) in enumerate(uv)})
    return canvas, gt
