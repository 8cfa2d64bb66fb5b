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
    unlabelled: np.ndarray | None = None  # (M, 2) spots where an unlabelled keypoint may show (views.SupportView)


def read_json(path: str | os.PathLike, what: str) -> dict:
    """A JSON file's top-level object; missing, unreadable or not an object is one AnyOKPError."""
    p = Path(path)
    if not p.is_file():
        raise AnyOKPError(f"{what} '{p}' not found: check the path")
    try:
        data = json.loads(p.read_bytes().decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise AnyOKPError(f"{what} '{p}' is not valid JSON ({getattr(e, 'msg', type(e).__name__)}): fix or "
                          "re-export it") from None
    if not isinstance(data, dict):
        raise AnyOKPError(f"{what} '{p}' must hold a JSON object, got {type(data).__name__}")
    return data


def load_support_keypoints(path: str | os.PathLike) -> SupportAnnotation:
    """Read `{"names": [...], "keypoints": [[u, v], ...], "mask": "m.png", "unlabelled": [[u, v], ...]}` (mask and
    unlabelled optional) or a COCO keypoint file with one annotation."""
    p = Path(path)
    data = read_json(p, "keypoint file")
    if "annotations" in data:
        return _from_coco(data, p)
    if "keypoints" not in data:
        raise AnyOKPError(f"keypoint file '{p}' has no 'keypoints' list: expected {{\"names\": [...], \"keypoints\": [[u, v], ...]}}")
    kps = _as_points(data["keypoints"], p)
    names = data.get("names")
    if names is not None:
        if not isinstance(names, list) or not all(isinstance(n, str) and n.strip() for n in names):
            raise AnyOKPError(f"keypoint file '{p}': 'names' must be a list of non-empty strings, one per keypoint")
        if len(names) != len(kps):
            raise AnyOKPError(f"keypoint file '{p}' has {len(names)} names for {len(kps)} keypoints: give one name per keypoint")
    mask = data.get("mask")
    if mask is not None and not isinstance(mask, str):
        raise AnyOKPError(f"keypoint file '{p}': 'mask' must be the file name of a mask PNG")
    spots = data.get("unlabelled")
    spots = None if spots is None or spots == [] else _as_points(spots, p, "unlabelled spots")
    return SupportAnnotation(list(names) if names is not None else [f"kp{i}" for i in range(len(kps))], kps,
                             (p.parent / mask) if mask else None, spots)


def _as_points(raw, p: Path, what: str = "keypoints") -> np.ndarray:
    if isinstance(raw, (str, bytes, dict)) or raw is None:
        raise AnyOKPError(f"{what} in '{p}' must be a list of [u, v] number pairs")
    try:
        kps = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise AnyOKPError(f"{what} in '{p}' must be [u, v] number pairs") from None
    if kps.ndim != 2 or kps.shape[1] != 2:
        raise AnyOKPError(f"{what} in '{p}' have shape {kps.shape}: expected a list of [u, v] pairs")
    if not np.isfinite(kps).all():
        raise AnyOKPError(f"{what} in '{p}' contain NaN or infinite values: give finite pixel coordinates")
    return kps


def _from_coco(data: dict, p: Path) -> SupportAnnotation:
    where = f"COCO file '{p}'"
    anns, cats = data.get("annotations"), data.get("categories", [])
    if not isinstance(anns, list) or not all(isinstance(a, dict) for a in anns):
        raise AnyOKPError(f"{where}: 'annotations' must be a list of objects")
    if not isinstance(cats, list) or not all(isinstance(c, dict) for c in cats):
        raise AnyOKPError(f"{where}: 'categories' must be a list of objects")
    anns = [a for a in anns if a.get("keypoints")]
    if len(anns) != 1:
        raise AnyOKPError(f"{where} has {len(anns)} keypoint annotations: a support image needs exactly one")
    ann = anns[0]
    raw = ann["keypoints"]
    try:
        flat = np.asarray(raw, dtype=np.float64) if isinstance(raw, list) else np.zeros(0)
    except (TypeError, ValueError, OverflowError):
        flat = np.zeros((0,))
    if flat.ndim != 1 or flat.size % 3 or not flat.size or not np.isfinite(flat).all():
        raise AnyOKPError(f"{where}: an annotation's 'keypoints' must be a flat list [u1, v1, vis1, u2, ...] of "
                          "finite numbers")
    flat = flat.reshape(-1, 3)
    cat_id = ann.get("category_id")
    cat = next((c for c in cats if c.get("id") == cat_id and not isinstance(cat_id, (list, dict))), {})
    names = cat.get("keypoints") or [f"kp{i}" for i in range(len(flat))]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise AnyOKPError(f"{where}: a category's 'keypoints' must be a list of keypoint names")
    if len(names) != len(flat):
        raise AnyOKPError(f"{where}: category lists {len(names)} keypoint names but the annotation has {len(flat)}")
    labelled = flat[:, 2] > 0
    return SupportAnnotation([n for n, ok in zip(names, labelled) if ok], flat[labelled, :2], None)


def save_detection(path: str | os.PathLike, det: Detection, image: str | None = None) -> Path:
    """Write the detection JSON of DESIGN.md atomically."""
    return atomic_write_json(path, det.to_json(image))


def load_detection(path: str | os.PathLike) -> list[dict[int, tuple[float, float]]]:
    """Read a detection JSON back as instances {k: (u, v)}."""
    data = json.loads(Path(path).read_text())
    return [{int(kp["k"]): (float(kp["u"]), float(kp["v"])) for kp in inst["keypoints"]} for inst in data["instances"]]
