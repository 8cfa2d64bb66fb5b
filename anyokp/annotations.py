"""Support-keypoint JSON (ours or a one-annotation COCO keypoint file) and detection JSON files."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import AnyOKPError
from .fileio import atomic_write_json
from .types import Detection


@dataclass
class SupportAnnotation:
    """Clicked keypoints of the support image: names, (K, 2) pixels, optional foreground mask path."""

    names: list[str]
    keypoints: np.ndarray
    mask: Path | None = None


def load_support_keypoints(path: str | os.PathLike) -> SupportAnnotation:
    """Read `{"names": [...], "keypoints": [[u, v], ...], "mask": "m.png"}` or a COCO keypoint file with one annotation."""
    p = Path(path)
    if not p.is_file():
        raise AnyOKPError(f"keypoint file '{p}' not found: check the path")
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise AnyOKPError(f"keypoint file '{p}' is not valid JSON ({e.msg if hasattr(e, 'msg') else e}): fix or re-export it") from None
    if not isinstance(data, dict):
        raise AnyOKPError(f"keypoint file '{p}' must hold a JSON object with 'keypoints'")
    if "annotations" in data:
        return _from_coco(data, p)
    if "keypoints" not in data:
        raise AnyOKPError(f"keypoint file '{p}' has no 'keypoints' list: expected {{\"names\": [...], \"keypoints\": [[u, v], ...]}}")
    kps = _as_points(data["keypoints"], p)
    names = data.get("names")
    if names is not None and len(names) != len(kps):
        raise AnyOKPError(f"keypoint file '{p}' has {len(names)} names for {len(kps)} keypoints: give one name per keypoint")
    mask = data.get("mask")
    return SupportAnnotation(list(names) if names is not None else [f"kp{i}" for i in range(len(kps))], kps,
                             (p.parent / mask) if mask else None)


def _as_points(raw, p: Path) -> np.ndarray:
    try:
        kps = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise AnyOKPError(f"keypoints in '{p}' must be [u, v] number pairs") from None
    if kps.ndim != 2 or kps.shape[1] != 2:
        raise AnyOKPError(f"keypoints in '{p}' have shape {kps.shape}: expected a list of [u, v] pairs")
    return kps


def _from_coco(data: dict, p: Path) -> SupportAnnotation:
    anns = [a for a in data.get("annotations", []) if a.get("keypoints")]
    if len(anns) != 1:
        raise AnyOKPError(f"COCO file '{p}' has {len(anns)} keypoint annotations: a support image needs exactly one")
    ann = anns[0]
    flat = np.asarray(ann["keypoints"], dtype=np.float64).reshape(-1, 3)
    cats = {c.get("id"): c for c in data.get("categories", [])}
    names = cats.get(ann.get("category_id"), {}).get("keypoints") or [f"kp{i}" for i in range(len(flat))]
    if len(names) != len(flat):
        raise AnyOKPError(f"COCO file '{p}': category lists {len(names)} keypoint names but the annotation has {len(flat)}")
    labelled = flat[:, 2] > 0
    return SupportAnnotation([n for n, ok in zip(names, labelled) if ok], flat[labelled, :2], None)


def save_detection(path: str | os.PathLike, det: Detection, image: str | None = None) -> Path:
    """Write the detection JSON of DESIGN.md atomically."""
    return atomic_write_json(path, det.to_json(image))


def load_detection(path: str | os.PathLike) -> list[dict[int, tuple[float, float]]]:
    """Read a detection JSON back as instances {k: (u, v)}."""
    data = json.loads(Path(path).read_text())
    return [{int(kp["k"]): (float(kp["u"]), float(kp["v"])) for kp in inst["keypoints"]} for inst in data["instances"]]
