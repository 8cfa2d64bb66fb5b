"""Reading images as HxWx3 uint8 RGB whatever they were stored as (gray, RGBA, 16-bit), with one-line errors."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import AnyOKPError


def to_rgb_uint8(img: np.ndarray, what: str = "image") -> np.ndarray:
    """Convert gray (HxW or HxWx1), RGBA, float or 16-bit arrays to contiguous HxWx3 uint8 RGB."""
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.shape[0] < 8 or a.shape[1] < 8:
        raise AnyOKPError(f"{what} has shape {a.shape}: expected an HxW, HxWx3 or HxWx4 image at least 8x8 pixels")
    a = a[..., :3]
    if a.dtype == np.uint16:
        a = (a >> 8).astype(np.uint8)
    elif a.dtype != np.uint8:
        af = a.astype(np.float64)
        if not np.isfinite(af).all():
            raise AnyOKPError(f"{what} contains NaN or infinite values")
        a = np.clip(af * 255.0 if af.max() <= 1.0 else af, 0, 255).round().astype(np.uint8)
    return np.ascontiguousarray(a)


def load_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as HxWx3 uint8 RGB; a missing or unreadable file is an `AnyOKPError`."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise AnyOKPError(f"image '{p}' not found: check the path")
    data = np.fromfile(str(p), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise AnyOKPError(f"image '{p}' cannot be read (not an image, or truncated): use a PNG or JPEG file")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return to_rgb_uint8(img, f"image '{p}'")
