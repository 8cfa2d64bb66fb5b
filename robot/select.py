"""Which detected instance to pick: nearest to the camera, leftmost in the image, highest score, or an index.

Only instances with a valid pose are candidates; an index counts them left to right (0 = leftmost): by their
base-frame position when the survey gives one (`order_xy`; `base_order`: left to right as seen from behind the
robot, the same whichever view found the instance, a column of instances one behind the other counted near to
far), else by the image column of the keypoint centroid.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anyokp.types import Instance

from .errors import RobotError
from .pose import PoseEstimate

POLICIES = ("nearest", "leftmost", "highest-score")

#: Instances whose base y differ by less than this (chained) stand in one column, one behind the other: the index
#: counts them near to far, since the survey's few-mm position errors would otherwise decide which is "left".
COLUMN_M = 0.02


def base_order(xy: np.ndarray, column_m: float = COLUMN_M) -> list[int]:
    """Indices of base-frame positions (N, 2) left to right as seen from behind the robot looking along +x
    (decreasing y); positions less than column_m apart across, chained, form a column counted near to far
    (increasing x)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    out: list[int] = []
    column: list[int] = []
    for i in sorted(range(len(xy)), key=lambda k: -xy[k, 1]):
        if column and xy[column[-1], 1] - xy[i, 1] >= column_m:
            out += sorted(column, key=lambda k: xy[k, 0])
            column = []
        column.append(i)
    return out + sorted(column, key=lambda k: xy[k, 0])


@dataclass
class Candidate:
    """A detected instance with its pose estimate (camera frame) and, when known, its pose in the base frame."""

    instance: Instance
    pose: PoseEstimate
    T_base_object: np.ndarray | None = None
    order_xy: np.ndarray | None = None  # base-frame xy to order by (`base_order`; the survey's); else the image column

    @property
    def centroid_uv(self) -> np.ndarray:
        """Mean image position of the instance's keypoints."""
        return np.mean(np.array(list(self.instance.keypoints.values()), float).reshape(-1, 2), axis=0)

    @property
    def u(self) -> float:
        """The image column of its keypoints (the order without base-frame positions)."""
        return float(self.centroid_uv[0])


def parse_policy(text: str | int) -> str | int:
    """'nearest' | 'leftmost' | 'highest-score' | a non-negative integer index; anything else is a RobotError."""
    if isinstance(text, (int, np.integer)):
        idx = int(text)
    else:
        t = str(text).strip().lower()
        if t in POLICIES:
            return t
        try:
            idx = int(t)
        except ValueError:
            raise RobotError(f"unknown instance policy '{text}': use one of {', '.join(POLICIES)} or an index "
                             "(0 = leftmost)") from None
    if idx < 0:
        raise RobotError(f"instance index {idx} is negative: use 0 for the leftmost instance")
    return idx


def left_to_right(candidates: list[Candidate]) -> list[int]:
    """Indices of the candidates with a valid pose, left to right: by `base_order` when all have `order_xy`,
    else by image column (`Candidate.u`)."""
    valid = [i for i, c in enumerate(candidates) if c.pose.ok and c.instance.keypoints]
    if valid and all(candidates[i].order_xy is not None for i in valid):
        return [valid[k] for k in base_order(np.array([candidates[i].order_xy for i in valid]))]
    return sorted(valid, key=lambda i: candidates[i].u)


def select_instance(candidates: list[Candidate], policy: str | int) -> int:
    """Index into `candidates` of the instance to pick under `policy`; RobotError when none qualifies."""
    policy = parse_policy(policy)
    order = left_to_right(candidates)
    if not order:
        raise RobotError(f"no instance with a valid pose among {len(candidates)} detected: nothing to pick")
    if isinstance(policy, int):
        if policy >= len(order):
            raise RobotError(f"instance index {policy} is out of range: {len(order)} instance(s) with a valid pose "
                             f"(use 0..{len(order) - 1})")
        return order[policy]
    if policy == "leftmost":
        return order[0]
    if policy == "highest-score":
        return max(order, key=lambda i: float(candidates[i].instance.score))
    return min(order, key=lambda i: float(np.linalg.norm(candidates[i].pose.T_camera_object[:3, 3])))
