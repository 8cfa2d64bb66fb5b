"""Keypoint and instance recall/precision exactly as the paper's Section IV-A, per image and averaged.

Rules (radius r = radius_frac * width, 5 % of the image width by default):
- A predicted keypoint is a TP keypoint when it lies strictly closer than r to a GT keypoint of the same
  identity k. Matching is one-to-one: each GT keypoint and each prediction is used at most once.
- Predicted instances are paired one-to-one with GT instances by the number of TP keypoints they share
  (scipy's linear_sum_assignment; ties go to the smaller total distance). Keypoints are first matched inside
  these pairs; the leftover predictions are then matched one-to-one, per identity, to leftover GT keypoints of
  any instance (they are TP keypoints, but do not count for their instance).
- A predicted instance is a TP instance when its paired GT instance gives it at least min_keypoints(n_kp) and no
  more than n_kp TP keypoints.
Empty cases: a score whose denominator is zero is NaN (undefined) and mean_metrics skips it. So an image with no
GT and no prediction has all four scores NaN; predictions on an image without the object give P_KP = P_INS = 0
and NaN recalls; GT with no prediction gives recalls 0 and NaN precisions. GT instances with fewer than
min_keypoints(n_kp) visible keypoints can never be found as instances: they are left out of the R_INS
denominator (n_gt_ins counts only the others), while their visible keypoints still count for R_KP. Every
predicted instance counts in the P_INS denominator.
Support views of several sides: where no one support view shows all n_kp keypoints, `covisible` (the most one
view shows, Prototypes.max_covisible) takes n_kp's place in min_keypoints, as an instance seen from one viewpoint
cannot show more; with a single support view the two are the same.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from .errors import AnyOKPError

SCORES: tuple[str, ...] = ("R_KP", "P_KP", "R_INS", "P_INS")


def min_keypoints(n_kp: int) -> int:
    """The fewest keypoints a valid instance owns (Section III-E): max(2, n_kp - 1) up to 4 keypoints, else 4."""
    if int(n_kp) != n_kp or n_kp < 1:
        raise AnyOKPError(f"the number of keypoints must be a positive integer, got {n_kp!r}")
    return max(2, int(n_kp) - 1) if n_kp <= 4 else 4


def _ratio(num: int, den: int) -> float:
    return float(num) / den if den > 0 else math.nan


def _radius(width: int, radius_frac: float) -> float:
    if isinstance(width, bool) or not isinstance(width, (int, float, np.integer, np.floating)) or width <= 0 \
            or not float(width).is_integer():
        raise AnyOKPError(f"image width must be a positive integer, got {width!r}")
    if not math.isfinite(radius_frac) or radius_frac <= 0:
        raise AnyOKPError(f"radius_frac must be a positive number, got {radius_frac!r}")
    return float(radius_frac) * float(width)


def _check_instances(
    instances: Sequence[Mapping[int, tuple[float, float]]], what: str, n_kp: int | None
) -> list[dict[int, np.ndarray]]:
    """Validate a list of {k: (u, v)} and return it with float arrays."""
    if isinstance(instances, Mapping) or not isinstance(instances, Sequence):
        raise AnyOKPError(f"{what} must be a list of instances, each a dict {{k: (u, v)}}")
    out = []
    for i, inst in enumerate(instances):
        if not isinstance(inst, Mapping):
            raise AnyOKPError(f"{what} instance {i} must be a dict {{k: (u, v)}}, got {type(inst).__name__}")
        clean: dict[int, np.ndarray] = {}
        for k, uv in inst.items():
            if int(k) != k or k < 0 or (n_kp is not None and k >= n_kp):
                limit = f" below n_kp = {n_kp}" if n_kp is not None else ""
                raise AnyOKPError(f"{what} instance {i}: keypoint identity {k!r} must be an integer >= 0{limit}")
            p = np.asarray(uv, dtype=np.float64)
            if p.shape != (2,) or not np.isfinite(p).all():
                raise AnyOKPError(f"{what} instance {i}, keypoint {k}: expected a finite (u, v), got {uv!r}")
            clean[int(k)] = p
        out.append(clean)
    return out


def _match_points(a: np.ndarray, b: np.ndarray, radius: float) -> list[tuple[int, int, float]]:
    """One-to-one matches (i, j, distance) between point sets a (N, 2) and b (M, 2) closer than radius, most matches first."""
    if len(a) == 0 or len(b) == 0:
        return []
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    valid = d < radius
    if not valid.any():
        return []
    # A miss costs more than any sum of valid distances, so the cheapest assignment has the most matches.
    big = radius * (min(d.shape) + 1) + 1.0
    rows, cols = linear_sum_assignment(np.where(valid, d, big))
    return [(int(i), int(j), float(d[i, j])) for i, j in zip(rows, cols) if valid[i, j]]


def _match_by_identity(
    pred: list[tuple[int, np.ndarray]], gt: list[tuple[int, np.ndarray]], radius: float
) -> int:
    """Number of one-to-one same-identity matches between labelled points [(k, uv)] closer than radius."""
    tp = 0
    for k in {k for k, _ in pred} & {k for k, _ in gt}:
        a = np.array([uv for kk, uv in pred if kk == k])
        b = np.array([uv for kk, uv in gt if kk == k])
        tp += len(_match_points(a, b, radius))
    return tp


def image_metrics(
    pred: list[dict[int, tuple[float, float]]],
    gt: list[dict[int, tuple[float, float]]],
    n_kp: int,
    width: int,
    radius_frac: float = 0.05,
    covisible: int | None = None,
) -> dict:
    """R_KP, P_KP, R_INS, P_INS of one image's grouped instances against its GT (rules in the module docstring).

    pred: predicted instances {k: (u, v)}; gt: the visible GT keypoints of each GT instance {k: (u, v)}.
    Returns the four scores plus the raw counts tp_kp, n_pred_kp, n_gt_kp, tp_ins, n_pred_ins, n_gt_ins.
    """
    tau = min_keypoints(n_kp if covisible is None else min(int(covisible), n_kp))
    radius = _radius(width, radius_frac)
    P = _check_instances(pred, "pred", n_kp)
    G = _check_instances(gt, "gt", n_kp)

    counts = np.zeros((len(P), len(G)), dtype=np.int64)
    dist = np.zeros((len(P), len(G)))
    for i, p in enumerate(P):
        for j, g in enumerate(G):
            for k in p.keys() & g.keys():
                d = float(np.linalg.norm(p[k] - g[k]))
                if d < radius:
                    counts[i, j] += 1
                    dist[i, j] += d

    used_pred = [set() for _ in P]
    used_gt = [set() for _ in G]
    tp_kp = tp_ins = 0
    if counts.size and counts.max() > 0:
        # Shared TP count first; the summed distance (< big per assignment) only breaks ties.
        big = radius * n_kp * min(counts.shape) + 1.0
        rows, cols = linear_sum_assignment(-counts * big + dist)
        for i, j in zip(rows, cols):
            if counts[i, j] == 0:
                continue
            shared = {k for k in P[i].keys() & G[j].keys() if np.linalg.norm(P[i][k] - G[j][k]) < radius}
            used_pred[i] |= shared
            used_gt[j] |= shared
            tp_kp += len(shared)
            if tau <= len(shared) <= n_kp:
                tp_ins += 1

    rest_pred = [(k, uv) for i, p in enumerate(P) for k, uv in p.items() if k not in used_pred[i]]
    rest_gt = [(k, uv) for j, g in enumerate(G) for k, uv in g.items() if k not in used_gt[j]]
    tp_kp += _match_by_identity(rest_pred, rest_gt, radius)

    n_pred_kp = sum(len(p) for p in P)
    n_gt_kp = sum(len(g) for g in G)
    n_gt_ins = sum(1 for g in G if len(g) >= tau)
    return {
        "R_KP": _ratio(tp_kp, n_gt_kp),
        "P_KP": _ratio(tp_kp, n_pred_kp),
        "R_INS": _ratio(tp_ins, n_gt_ins),
        "P_INS": _ratio(tp_ins, len(P)),
        "tp_kp": tp_kp,
        "n_pred_kp": n_pred_kp,
        "n_gt_kp": n_gt_kp,
        "tp_ins": tp_ins,
        "n_pred_ins": len(P),
        "n_gt_ins": n_gt_ins,
    }


def candidate_metrics(
    cands: np.ndarray, gt: list[dict[int, tuple[float, float]]], width: int, radius_frac: float = 0.05
) -> dict:
    """R_KP and P_KP of the candidate keypoints before grouping (paper Table I), plus tp_kp, n_pred_kp, n_gt_kp.

    cands: (M, >=3) rows (k, u, v, ...). Candidates of identity k are matched one-to-one to the GT keypoints of
    identity k of all instances; zero denominators give NaN as in image_metrics.
    """
    radius = _radius(width, radius_frac)
    c = np.asarray(cands, dtype=np.float64)
    if c.size == 0:
        c = c.reshape(0, 3)
    if c.ndim != 2 or c.shape[1] < 3 or not np.isfinite(c[:, :3]).all():
        raise AnyOKPError(f"candidates must be an (M, >=3) array of finite rows (k, u, v, ...), got shape {c.shape}")
    if (c[:, 0] < 0).any() or (c[:, 0] != np.round(c[:, 0])).any():
        raise AnyOKPError("candidate identities (column 0) must be integers >= 0")
    G = _check_instances(gt, "gt", None)
    pred = [(int(row[0]), row[1:3]) for row in c]
    gts = [(k, uv) for g in G for k, uv in g.items()]
    tp_kp = _match_by_identity(pred, gts, radius)
    return {
        "R_KP": _ratio(tp_kp, len(gts)),
        "P_KP": _ratio(tp_kp, len(pred)),
        "tp_kp": tp_kp,
        "n_pred_kp": len(pred),
        "n_gt_kp": len(gts),
    }


def mean_metrics(per_image: list[dict]) -> dict:
    """Average each score over images, skipping images where it is NaN (undefined); raw counts are summed.

    Apply it per sequence (category) and then again to the per-category results, as the paper does.
    A score that is undefined on every image stays NaN; n_images is the number of dicts averaged.
    """
    if isinstance(per_image, Mapping) or not isinstance(per_image, Sequence) or len(per_image) == 0:
        raise AnyOKPError("mean_metrics needs a non-empty list of per-image metric dicts")
    out: dict = {}
    keys = [k for k in dict.fromkeys(k for m in per_image for k in m) if k != "n_images"]
    for key in keys:
        vals = [m[key] for m in per_image if key in m]
        if key in SCORES:
            arr = np.asarray(vals, dtype=np.float64)
            out[key] = float(np.nanmean(arr)) if np.isfinite(arr).any() else math.nan
        elif all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in vals):
            out[key] = int(sum(vals))
    out["n_images"] = len(per_image)
    return out
