"""Which detected instance to pick: nearest to the camera, leftmost in the image, highest score, or an index.

Only instances with a valid pose are candidates; an index counts them left to right (0 = leftmost): by `order_u`
when set (the pick's survey sets it to -y in the base frame, i.e. left to right as seen from behind the robot, the
same whichever view found the instance), else by the image column of the keypoint centroid.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anyokp.types import Instance
from robot.errors import RobotError
from robot.geometry.pose import PoseEstimate

POLICIES = ("nearest", "leftmost", "highest-score", "all")
#: The orders a clear-the-table run (`--instance all`) may take the instances in (`clear_order`).
ORDERS = ("left-to-right", "right-to-left", "nearest")


@dataclass
class Candidate:
    """A detected instance with its pose estimate (camera frame) and, when known, its pose in the base frame."""

    instance: Instance
    pose: PoseEstimate
    T_base_object: np.ndarray | None = None
    order_u: float | None = None  # left-to-right key (the survey's: -y in the base frame; default: centroid column)
    #: the instance lying across this one (the survey saw it leaning over it): this one cannot be picked first
    covered_by: "Candidate | None" = None

    @property
    def centroid_uv(self) -> np.ndarray:
        """Mean image position of the instance's keypoints."""
        return np.mean(np.array(list(self.instance.keypoints.values()), float).reshape(-1, 2), axis=0)

    @property
    def u(self) -> float:
        """The column this instance is ordered by."""
        return float(self.centroid_uv[0]) if self.order_u is None else float(self.order_u)


#: `at:X,Y` picks the instance whose base-frame position is nearest (X, Y), if one stands within this (metres)
AT_RADIUS_M = 0.05


def parse_policy(text: str | int | tuple) -> str | int | tuple[float, float]:
    """'nearest' | 'leftmost' | 'highest-score' | 'all' (every instance, `clear_order`) | a non-negative integer
    index | 'at:X,Y' (base frame, metres: the instance nearest that point, e.g. one of the survey's printed
    positions); anything else is a RobotError."""
    if isinstance(text, tuple):
        return (float(text[0]), float(text[1]))
    if isinstance(text, (int, np.integer)):
        idx = int(text)
    else:
        t = str(text).strip().lower()
        if t in POLICIES:
            return t
        if t.startswith("at:"):
            try:
                x, y = (float(v) for v in t[3:].split(","))
            except ValueError:
                raise RobotError(f"instance policy '{text}': write at:X,Y with the position in the base frame in "
                                 "metres, e.g. at:0.45,-0.12") from None
            if not (np.isfinite(x) and np.isfinite(y)):
                raise RobotError(f"instance policy '{text}': X and Y must be finite numbers of metres")
            return (x, y)
        try:
            idx = int(t)
        except ValueError:
            raise RobotError(f"unknown instance policy '{text}': use one of {', '.join(POLICIES)}, an index "
                             "(0 = leftmost) or at:X,Y (base frame, m)") from None
    if idx < 0:
        raise RobotError(f"instance index {idx} is negative: use 0 for the leftmost instance")
    return idx


def left_to_right(candidates: list[Candidate]) -> list[int]:
    """Indices of the candidates with a valid pose, left to right (by `Candidate.u`)."""
    valid = [i for i, c in enumerate(candidates) if c.pose.ok and c.instance.keypoints]
    return sorted(valid, key=lambda i: candidates[i].u)


def _refuse_covered(candidates: list[Candidate], order: list[int], i: int, asked: str) -> int:
    """i, unless another instance lies across it: then a RobotError naming the one to pick first."""
    top = candidates[i].covered_by
    if top is None:
        return i
    j = next((k for k in order if candidates[k] is top), None)
    name = f"instance {order.index(j)}" if j is not None else "another instance"
    p = top.T_base_object[:2, 3] if top.T_base_object is not None else (np.nan, np.nan)
    raise RobotError(f"{asked} lies under {name} (at ({p[0]:.3f}, {p[1]:.3f}) m), which lies across it: lifting it "
                     f"would drag that one along; pick {name} first")


def select_instance(candidates: list[Candidate], policy: str | int) -> int:
    """Index into `candidates` of the instance to pick under `policy`; RobotError when none qualifies. An instance
    another lies across (`covered_by`) is refused when asked for by index or position and passed over by the
    other policies."""
    policy = parse_policy(policy)
    order = left_to_right(candidates)
    if not order:
        raise RobotError(f"no instance with a valid pose among {len(candidates)} detected: nothing to pick")
    if isinstance(policy, tuple):
        posed = [i for i in order if candidates[i].T_base_object is not None]
        if not posed:
            raise RobotError("at:X,Y needs base-frame poses: none of the instances has one")
        d = {i: float(np.hypot(*(candidates[i].T_base_object[:2, 3] - np.asarray(policy)))) for i in posed}
        best = min(posed, key=d.get)
        if d[best] > AT_RADIUS_M:
            p = candidates[best].T_base_object[:2, 3]
            raise RobotError(f"no instance within {100 * AT_RADIUS_M:.0f} cm of ({policy[0]:.3f}, {policy[1]:.3f}) m:"
                             f" the nearest stands at ({p[0]:.3f}, {p[1]:.3f}) m, {100 * d[best]:.1f} cm away")
        return _refuse_covered(candidates, order, best, f"the instance at ({policy[0]:.3f}, {policy[1]:.3f}) m")
    if isinstance(policy, int):
        if policy >= len(order):
            raise RobotError(f"instance index {policy} is out of range: {len(order)} instance(s) with a valid pose "
                             f"(use 0..{len(order) - 1})")
        return _refuse_covered(candidates, order, order[policy], f"instance {policy}")
    free = [i for i in order if candidates[i].covered_by is None]
    order = free or order  # a cycle of instances each under another cannot happen: fall back to all
    if policy == "leftmost":
        return order[0]
    if policy == "highest-score":
        return max(order, key=lambda i: float(candidates[i].instance.score))
    return min(order, key=lambda i: float(np.linalg.norm(candidates[i].pose.T_camera_object[:3, 3])))


def clear_order(candidates: list[Candidate], order: str = "left-to-right") -> list[int]:
    """Every candidate with a pose, in the order a clear-the-table run picks them (one of ORDERS; `nearest`: to the
    reference camera first), an instance another lies across (`covered_by`) after the one on it."""
    if order not in ORDERS:
        raise RobotError(f"unknown order '{order}': use one of {', '.join(ORDERS)}")
    idx = left_to_right(candidates)
    if order == "right-to-left":
        idx = idx[::-1]
    elif order == "nearest":
        idx = sorted(idx, key=lambda i: float(np.linalg.norm(candidates[i].pose.T_camera_object[:3, 3])))
    out: list[int] = []
    pending = list(idx)
    while pending:  # the first whose cover (if any) is already taken
        i = next((i for i in pending if getattr(candidates[i], "covered_by", None) is None
                  or not any(candidates[j] is candidates[i].covered_by for j in pending)), pending[0])
        pending.remove(i)
        out.append(i)
    return out
