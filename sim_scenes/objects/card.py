"""Object card YAML (the file robot/objects.py loads): keypoints, grasp, approach axis, size, mass, file paths."""
from __future__ import annotations

from pathlib import Path

from scipy.spatial.transform import Rotation

from anyokp.fileio import atomic_write_yaml

from .model import ObjectModel

LEAN_DEG = 30.0  # an object another can lie across leans as far as this in the clutter scenes (a hammer: 10-15)


def card_dict(obj: ObjectModel, prototypes: str | None = None, support_image: str | None = None,
              support_keypoints: str | None = None) -> dict:
    """The card as plain Python data, numbers at full float precision (so a round trip is exact)."""
    def pose(T) -> dict:
        return {"position": [float(c) for c in T[:3, 3]],
                "quaternion": [float(c) for c in Rotation.from_matrix(T[:3, :3]).as_quat()]}

    return {
        "name": obj.name,
        "keypoint_names": list(obj.keypoint_names),
        "keypoints_3d": [[float(c) for c in p] for p in obj.keypoints_3d],
        "grasp": pose(obj.grasp_pose),
        **({"grasp_alternatives": [pose(T) for T in obj.grasp_alternatives]} if obj.grasp_alternatives else {}),
        "approach_axis": [float(c) for c in obj.approach_axis],
        "size": [float(c) for c in obj.size],
        "mass": float(obj.mass),
        **({"max_lean_deg": LEAN_DEG} if obj.crossing_x is not None else {}),
        "prototypes": prototypes,
        "support_image": support_image,
        "support_keypoints": support_keypoints,
    }


def write_card(obj: ObjectModel, path: Path, prototypes: str | None = None, support_image: str | None = None,
               support_keypoints: str | None = None) -> Path:
    """Write the object card atomically; file paths are stored as given (relative to the card's folder)."""
    return atomic_write_yaml(path, card_dict(obj, prototypes, support_image, support_keypoints))
