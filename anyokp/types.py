"""Result types of detection: instances with keypoints by identity, and the candidates before grouping."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Instance:
    """One object instance: its keypoints by 0-based identity k -> (u, v) in query-image pixels."""

    keypoints: dict[int, tuple[float, float]]
    score: float
    keypoint_scores: dict[int, float] = field(default_factory=dict)
    edges: list[tuple[int, int]] = field(default_factory=list)  # identity pairs kept in the sub-graph
    id: int = 0


@dataclass
class Detection:
    """What `AnyOKP.detect` returns for one image."""

    instances: list[Instance]
    candidates: np.ndarray  # (M, 4) float rows (k, u, v, score), query-image pixels, before grouping
    width: int
    height: int
    names: list[str]
    backbone: str
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    objectness: np.ndarray | None = None  # (64, 64) activation map in [-1, 1] (eq. 4 + min-max), for drawing
    views: list[int] | None = None  # the support views searched densely (anyokp.view_select); None: every view
    candidate_views: np.ndarray | None = None  # (M,) int, the support view of each candidate's best prototype

    def to_json(self, image: str | None = None) -> dict:
        """The detection JSON of DESIGN.md."""
        return {
            "image": image,
            "width": int(self.width),
            "height": int(self.height),
            "backbone": self.backbone,
            "instances": [instance_json(inst, self.names) for inst in self.instances],
        }


def instance_json(inst: Instance, names: list[str]) -> dict:
    """One instance as the detection JSON of DESIGN.md writes it: id, score, keypoints with names and scores."""
    return {
        "id": int(inst.id),
        "score": float(inst.score),
        "keypoints": [
            {"k": int(k), "name": names[k] if k < len(names) else str(k), "u": float(uv[0]), "v": float(uv[1]),
             "score": float(inst.keypoint_scores.get(k, inst.score))}
            for k, uv in sorted(inst.keypoints.items())
        ],
    }
