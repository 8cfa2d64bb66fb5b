"""Support views: real images of the object from other poses, and in-plane rotations and scaled copies of each
(learn-time only).

CNN features are not rotation invariant, and the paper (Section V) names in-plane rotation as a failure mode;
learning the same clicked keypoints from a few rotated copies of the support keeps the method one-shot and
training-free while covering objects turned on the table or a camera rolled about its axis. Real views from other
camera poses (several support images, keypoints under the same names, hidden ones absent) cover faces one image
never shows; every view's keypoint presence feeds grouping's view-consistency rule.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from .errors import AnyOKPError

#: Extra views measured on the sim benchmark (bench/sim_accuracy.py --rotations): each one costs a best-prototype
#: search per frame, so the default stays the paper's single view and these are opt-in (--rotations 0,-45,45).
RECOMMENDED_ROTATIONS: tuple[float, ...] = (0.0, -45.0, 45.0)
#: Every 45 deg around: what a look-down survey of objects lying at any yaw needs (turned 90-180 deg from the support
#: in the image, a hammer was not found at the RECOMMENDED_ROTATIONS). The sim pick's survey detects with these and
#: its servo, which looks from the support viewpoint, with the views of them turned by at most 45 deg.
SURVEY_ROTATIONS: tuple[float, ...] = (0.0, -45.0, 45.0, -90.0, 90.0, -135.0, 135.0, 180.0)


def _floats(values: Sequence[float], what: str, example: str) -> list[float]:
    try:
        return [float(a) for a in values]
    except (TypeError, ValueError):
        raise AnyOKPError(f"support {what} {values!r}: give a list of {example}") from None


def _unique(vals: Sequence[float], first: float, limit: int, what: str) -> tuple[float, ...]:
    """`first`, then each value not yet in (within 1e-6), at most `limit` in all."""
    out = [first]
    for a in vals:
        if all(abs(a - b) > 1e-6 for b in out):
            out.append(a)
    if len(out) > limit:
        raise AnyOKPError(f"{len(out)} support {what}: use at most {limit} (each one costs a best-prototype search per frame)")
    return tuple(out)


def _split(text: str, flag: str, example: str) -> list[float]:
    try:
        return [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise AnyOKPError(f"{flag} '{text}': give comma-separated {example}") from None


def normalise_rotations(rotations: Sequence[float] | None) -> tuple[float, ...]:
    """Unique finite angles in (-180, 180], with 0 (the support as clicked) first; None or () means (0,)."""
    if rotations is None:
        return (0.0,)
    vals = _floats(rotations, "rotations", "angles in degrees, e.g. 0,-30,30")
    if not all(np.isfinite(vals)):
        raise AnyOKPError("support rotations must be finite angles in degrees")
    wrapped = [(a + 180.0) % 360.0 - 180.0 or 0.0 for a in vals]
    return _unique([180.0 if a == -180.0 else a for a in wrapped], 0.0, 16, "rotations")


def parse_rotations(text: str) -> tuple[float, ...]:
    """'0,-30,30' -> (0.0, -30.0, 30.0); a CLI helper with a one-line error."""
    return normalise_rotations(_split(text, "--rotations", "angles in degrees, e.g. 0,-30,30"))


def normalise_scales(scales: Sequence[float] | None) -> tuple[float, ...]:
    """Unique factors in [0.25, 4], with 1 (the support as clicked) first; None or () means (1,)."""
    if scales is None:
        return (1.0,)
    vals = _floats(scales, "scales", "factors, e.g. 1,0.75")
    if not all(np.isfinite(vals)) or not all(0.25 <= s <= 4.0 for s in vals):
        raise AnyOKPError("support scales must be factors between 0.25 and 4 (1 is the image as given)")
    return _unique(vals, 1.0, 4, "scales")


def parse_scales(text: str) -> tuple[float, ...]:
    """'1,0.75' -> (1.0, 0.75); a CLI helper with a one-line error."""
    return normalise_scales(_split(text, "--scales", "factors, e.g. 1,0.75"))


def rotation_centre(keypoints: np.ndarray, mask: np.ndarray | None) -> tuple[float, float]:
    """The object's centre: the mask's centroid when there is a mask, else the keypoints' centroid."""
    if mask is not None and mask.any():
        ys, xs = np.nonzero(mask)
        return float(xs.mean()), float(ys.mean())
    c = np.asarray(keypoints, np.float64).mean(axis=0)
    return float(c[0]), float(c[1])


def rotate_support(rgb: np.ndarray, keypoints: np.ndarray, mask: np.ndarray | None, angle_deg: float,
                   centre: tuple[float, float] | None = None, scale: float = 1.0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """The support turned by angle_deg (counter-clockwise on screen) and scaled by `scale` about `centre`
    (default: the object's centre, `rotation_centre`), same size.

    Returns (rgb, keypoints, mask, inside): revealed borders repeat the image's edge; `inside` marks the keypoints
    that stay in the image (the others get no prototype in this view).
    """
    kps = np.asarray(keypoints, np.float64)
    if angle_deg == 0.0 and scale == 1.0:
        return rgb, kps, mask, np.ones(len(kps), bool)
    H, W = rgb.shape[:2]
    A = cv2.getRotationMatrix2D(centre or rotation_centre(kps, mask), float(angle_deg), float(scale))
    out = cv2.warpAffine(rgb, A, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    m = None if mask is None else cv2.warpAffine(mask.astype(np.uint8), A, (W, H), flags=cv2.INTER_NEAREST) > 0
    uv = kps @ A[:, :2].T + A[:, 2]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    return out, np.clip(uv, 0, [W - 1, H - 1]), m, inside


def tilt_support(rgb: np.ndarray, keypoints: np.ndarray, mask: np.ndarray | None, sx: float, sy: float,
                 centre: tuple[float, float] | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """The support stretched by `sx` across and `sy` down the image about `centre` (default: the object's centre),
    same size: a face seen from farther round to the side (sx < 1) or from higher or lower (sy) foreshortens so.

    Returns (rgb, keypoints, mask, inside) as `rotate_support`."""
    kps = np.asarray(keypoints, np.float64)
    if sx == 1.0 and sy == 1.0:
        return rgb, kps, mask, np.ones(len(kps), bool)
    H, W = rgb.shape[:2]
    cx, cy = centre or rotation_centre(kps, mask)
    A = np.array([[sx, 0.0, (1.0 - sx) * cx], [0.0, sy, (1.0 - sy) * cy]])
    interp = cv2.INTER_AREA if min(sx, sy) < 1.0 else cv2.INTER_LINEAR
    out = cv2.warpAffine(rgb, A, (W, H), flags=interp, borderMode=cv2.BORDER_REPLICATE)
    m = None if mask is None else cv2.warpAffine(mask.astype(np.uint8), A, (W, H), flags=cv2.INTER_NEAREST) > 0
    uv = kps @ A[:, :2].T + A[:, 2]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    return out, np.clip(uv, 0, [W - 1, H - 1]), m, inside


class SupportView:
    """One real support image of the object: its own keypoints by name (a keypoint hidden in it is simply absent),
    an optional foreground mask and, when known, the camera pose in the object frame it was taken from.

    `unlabelled`: pixels where a keypoint this view does not label may show (e.g. the projection of a known 3D
    keypoint the view could not confirm). The search keeps them out: otherwise a query's keypoint pixel finds its
    best match there, on no prototype, and that keypoint loses its candidate.
    """

    def __init__(self, rgb: np.ndarray, keypoints: dict[str, Sequence[float]] | np.ndarray | Sequence,
                 names: Sequence[str] | None = None, mask: np.ndarray | None = None,
                 T_object_camera: np.ndarray | None = None, unlabelled: Sequence[Sequence[float]] | None = None):
        if isinstance(keypoints, dict):
            names, pts = list(keypoints), list(keypoints.values())
        else:
            pts = keypoints
        try:
            kps = np.asarray(pts, dtype=np.float64).reshape(-1, 2) if len(pts) else np.zeros((0, 2))
        except (TypeError, ValueError):
            raise AnyOKPError("keypoints must be a list of [u, v] pixel pairs") from None
        self.rgb, self.mask = rgb, mask
        self.names = [f"kp{i}" for i in range(len(kps))] if names is None else [str(n) for n in names]
        if len(self.names) != len(kps):
            raise AnyOKPError(f"{len(self.names)} names for {len(kps)} keypoints: give one name per keypoint")
        self.keypoints = kps
        self.T_object_camera = None if T_object_camera is None else np.asarray(T_object_camera, np.float64).reshape(4, 4)
        try:
            self.unlabelled = np.asarray(unlabelled if unlabelled is not None and len(unlabelled) else np.zeros((0, 2)),
                                         np.float64).reshape(-1, 2)
        except (TypeError, ValueError):
            raise AnyOKPError("unlabelled spots must be a list of [u, v] pixel pairs") from None
        if not np.isfinite(self.unlabelled).all():
            raise AnyOKPError("unlabelled spots contain NaN or infinite values: give finite pixel coordinates")


def union_names(views: Sequence[SupportView], first: Sequence[str] = ()) -> list[str]:
    """Keypoint names over all views, in order of first appearance (`first`, e.g. existing prototypes' names, lead)."""
    out = list(first)
    for v in views:
        out += [n for n in v.names if n not in out]
    return out


def consistent_subsets(ids: np.ndarray, presence: np.ndarray) -> bool:
    """True when the identities `ids` all appear together in at least one support view ((V, K) bool presence)."""
    return bool(presence[:, np.asarray(ids, int)].all(axis=1).any()) if len(ids) else True


def normalise_tilts(tilts: Sequence[Sequence[float]] | None) -> tuple[tuple[float, float], ...]:
    """Unique (sx, sy) stretch pairs, each factor in [0.4, 2.5], (1, 1) left out; None or () means none."""
    out: list[tuple[float, float]] = []
    for t in tilts or ():
        try:
            sx, sy = (float(v) for v in t)
        except (TypeError, ValueError):
            raise AnyOKPError(f"support tilt {t!r}: give (sx, sy) stretch factors, e.g. (0.7, 1)") from None
        if not (np.isfinite([sx, sy]).all() and 0.4 <= sx <= 2.5 and 0.4 <= sy <= 2.5):
            raise AnyOKPError(f"support tilt {t!r}: stretch factors must lie between 0.4 and 2.5 (1: unchanged)")
        if (sx, sy) != (1.0, 1.0) and all(abs(sx - a) > 1e-6 or abs(sy - b) > 1e-6 for a, b in out):
            out.append((sx, sy))
    if len(out) > 8:
        raise AnyOKPError(f"{len(out)} support tilts: use at most 8 (each one is another view searched per frame)")
    return tuple(out)


def tilted_views(view: SupportView, tilts: Sequence[Sequence[float]]) -> list[SupportView]:
    """Copies of a real support view foreshortened by each (sx, sy) of `tilts` (`tilt_support`), to learn beside it
    (`AnyOKP.learn_views`): the keypoints, unlabelled spots and mask go with the image, a keypoint pushed out of it is
    left out, and each copy keeps the view's camera pose (it shows the same side). Opt-in, not a default: on
    bench/far_views.py's held-out seed (docs/benchmarks.md, Far views) they lowered one view's far recall and
    raised the multi-view card's at 2x the detect time."""
    out = []
    n = len(view.keypoints)
    for sx, sy in normalise_tilts(tilts):
        centre = rotation_centre(view.keypoints, None if view.mask is None else np.asarray(view.mask) > 0)
        mask = None if view.mask is None else np.asarray(view.mask)
        mask = None if mask is None else (mask[..., 0] if mask.ndim == 3 else mask) > 0
        rgb, uv, m, inside = tilt_support(view.rgb, np.vstack([view.keypoints, view.unlabelled]), mask, sx, sy, centre)
        keep = np.flatnonzero(inside[:n])
        spots = uv[n:][inside[n:]]
        out.append(SupportView(rgb, uv[keep], [view.names[k] for k in keep], m, view.T_object_camera, spots))
    return out
