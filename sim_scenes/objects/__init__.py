"""The object library: procedurally built, textured objects with 3D keypoints, a suction grasp and an object card."""
from __future__ import annotations

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; must precede the first `import mujoco`

from anyokp.errors import AnyOKPError

from . import drill, extinguisher, hammer, paper_box, screwdriver, watering_can
from .card import card_dict, write_card
from .model import Material, ObjectModel, Part

OBJECTS: dict[str, ObjectModel] = {o.name: o for o in (m.build() for m in (drill, watering_can, paper_box, screwdriver, extinguisher, hammer))}


def get_object(name: str) -> ObjectModel:
    """The object called `name`; an AnyOKPError lists the known names for an unknown one."""
    if name not in OBJECTS:
        raise AnyOKPError(f"unknown object '{name}': choose one of {', '.join(OBJECTS)}")
    return OBJECTS[name]


__all__ = ["OBJECTS", "ObjectModel", "Part", "Material", "get_object", "write_card", "card_dict"]
