"""What the keypoint annotator does behind its web page: validate and save the clicks, GrabCut masks, "Try" detection.

No HTTP here (see annotate.py): every method takes and returns plain Python/numpy values and raises `AnyOKPError`
with one line for the user on bad input, so the page can show it and the server keeps running.
"""
from __future__ import annotations

import base64
import binascii
import hashlib
import json
import math
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from .annotations import SupportAnnotation, load_support_keypoints
from .errors import AnyOKPError
from .fileio import atomic_write_bytes, atomic_write_json, check_output_path
from .imageio import load_rgb, to_rgb_uint8

#: Largest request body the annotator accepts (a 4K PNG is ~25 MB).
MAX_UPLOAD_BYTES = 64 << 20


class OverwriteRefused(AnyOKPError):
    """The output exists and was not loaded by this session: the user must ask to overwrite it."""


def decode_image(data: bytes, what: str) -> np.ndarray:
    """Image file bytes (PNG, JPEG, ...) -> HxWx3 uint8 RGB, or one clear error."""
    arr = np.frombuffer(data, np.uint8)
    img = cv2.imdecode(arr, cv2.IMREAD_UNCHANGED) if arr.size else None
    if img is None:
        raise AnyOKPError(f"{what} cannot be read (not an image, or truncated): use a PNG or JPEG file")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return to_rgb_uint8(img, what)


def encode_png(img: np.ndarray) -> bytes:
    """RGB (HxWx3) or gray (HxW) uint8 -> PNG bytes."""
    a = np.ascontiguousarray(img)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(a, cv2.COLOR_RGB2BGR) if a.ndim == 3 else a)
    if not ok:
        raise AnyOKPError("cannot PNG-encode the image")
    return buf.tobytes()


def decode_mask(b64: str, width: int, height: int) -> np.ndarray:
    """A base64 PNG (optionally a data: URL) from the page -> (H, W) bool mask of the support image's size."""
    if not isinstance(b64, str):
        raise AnyOKPError("mask must be a base64 PNG string")
    if b64.startswith("data:"):
        b64 = b64.split(",", 1)[-1]
    try:
        data = base64.b64decode(b64, validate=True)
    except (binascii.Error, ValueError):
        raise AnyOKPError("mask is not valid base64: redraw the mask") from None
    m = decode_image(data, "mask")
    if m.shape[:2] != (height, width):
        raise AnyOKPError(f"mask is {m.shape[1]}x{m.shape[0]} but the support image is {width}x{height}")
    return m[..., 0] > 127


def parse_points(names: Any, keypoints: Any, width: int, height: int, min_points: int = 2) -> tuple[list[str], np.ndarray]:
    """Check names and (u, v) pixels sent by the page: one non-empty unique name each, finite, inside the image."""
    if not isinstance(keypoints, list) or not all(isinstance(p, list) and len(p) == 2 for p in keypoints):
        raise AnyOKPError("keypoints must be a list of [u, v] pairs")
    try:
        kps = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    except (TypeError, ValueError):
        raise AnyOKPError("keypoints must be a list of [u, v] number pairs") from None
    if not isinstance(names, list) or len(names) != len(kps) or not all(isinstance(n, str) for n in names):
        raise AnyOKPError(f"give one name per keypoint ({len(kps)} keypoints)")
    names = [n.strip() for n in names]
    if len(kps) < min_points:
        raise AnyOKPError(f"{len(kps)} keypoint(s): click at least {min_points} keypoints on the object")
    if not np.isfinite(kps).all():
        raise AnyOKPError("keypoints contain NaN or infinite values")
    for i, n in enumerate(names):
        if not n:
            raise AnyOKPError(f"keypoint {i + 1} has no name: type one")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise AnyOKPError(f"two keypoints are named '{dup[0]}': every keypoint needs its own name")
    out = np.flatnonzero((kps[:, 0] < 0) | (kps[:, 0] > width - 1) | (kps[:, 1] < 0) | (kps[:, 1] > height - 1))
    if len(out):
        u, v = kps[out[0]]
        raise AnyOKPError(f"keypoint '{names[out[0]]}' at ({u:.1f}, {v:.1f}) lies outside the {width}x{height} image")
    return names, kps


#: GrabCut runs on the box plus a margin, resized so its longer side is at most this (a 4K photo takes seconds
#: at full size; the mask is for foreground edges on the 64x64 grid, far coarser than this).
GRABCUT_SIDE = 400


def grabcut(rgb: np.ndarray, rect: Any, iterations: int = 5, max_side: int = GRABCUT_SIDE) -> np.ndarray:
    """OpenCV GrabCut initialised with a box (x0, y0, x1, y1) in image pixels -> (H, W) bool foreground mask.

    Only the box and a margin of background around it are segmented, at most `max_side` pixels across."""
    H, W = rgb.shape[:2]
    try:
        x0, y0, x1, y1 = (float(c) for c in rect)
    except (TypeError, ValueError):
        raise AnyOKPError("box must be [x0, y0, x1, y1] in image pixels") from None
    if not all(math.isfinite(c) for c in (x0, y0, x1, y1)):
        raise AnyOKPError("box corners must be finite numbers")
    x0, x1 = sorted((int(round(min(max(x0, 0), W - 1))), int(round(min(max(x1, 0), W - 1)))))
    y0, y1 = sorted((int(round(min(max(y0, 0), H - 1))), int(round(min(max(y1, 0), H - 1)))))
    if x1 - x0 < 4 or y1 - y0 < 4:
        raise AnyOKPError("box is too small for GrabCut: drag a box around the whole object")
    if x0 == 0 and y0 == 0 and x1 == W - 1 and y1 == H - 1:
        raise AnyOKPError("box covers the whole image: GrabCut needs some background outside the box")
    m = max(8, round(0.25 * max(x1 - x0, y1 - y0)))  # background samples around the box
    cx0, cy0, cx1, cy1 = max(0, x0 - m), max(0, y0 - m), min(W, x1 + 1 + m), min(H, y1 + 1 + m)
    s = min(1.0, max_side / max(cx1 - cx0, cy1 - cy0))
    crop = rgb[cy0:cy1, cx0:cx1]
    cw, ch = max(1, round((cx1 - cx0) * s)), max(1, round((cy1 - cy0) * s))
    small = cv2.resize(crop, (cw, ch), interpolation=cv2.INTER_AREA) if s < 1 else crop
    rx0, ry0 = int((x0 - cx0) * s), int((y0 - cy0) * s)
    rx1, ry1 = min(cw - 1, int(np.ceil((x1 - cx0) * s))), min(ch - 1, int(np.ceil((y1 - cy0) * s)))
    gc = np.zeros((ch, cw), np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(cv2.cvtColor(np.ascontiguousarray(small), cv2.COLOR_RGB2BGR), gc, (rx0, ry0, rx1 - rx0 + 1, ry1 - ry0 + 1),
                bgd, fgd, int(iterations), cv2.GC_INIT_WITH_RECT)
    fg = ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)).astype(np.float32)
    if s < 1:
        fg = cv2.resize(fg, (cx1 - cx0, cy1 - cy0), interpolation=cv2.INTER_LINEAR)
    mask = np.zeros((H, W), bool)
    mask[cy0:cy1, cx0:cx1] = fg > 0.5
    mask[:, :x0] = mask[:, x1 + 1:] = False  # GrabCut never puts the object outside the box
    mask[:y0] = mask[y1 + 1:] = False
    return mask


def parse_keypoint_file(data: bytes, filename: str = "keypoints.json") -> SupportAnnotation:
    """An uploaded support JSON or COCO keypoint file -> its annotation (the project's own reader on a temp copy)."""
    try:
        json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise AnyOKPError(f"'{filename}' is not a JSON file ({getattr(e, 'msg', e)}): open a support JSON or COCO keypoint file") from None
    fd, tmp = tempfile.mkstemp(suffix=".json")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        try:
            return load_support_keypoints(tmp)
        except AnyOKPError as e:
            raise AnyOKPError(str(e).replace(tmp, filename)) from None
        except (TypeError, ValueError, KeyError, AttributeError):
            raise AnyOKPError(f"'{filename}' is not a support JSON or a COCO keypoint file") from None
    finally:
        os.unlink(tmp)


class FeatureCache:
    """A model's `_features` (what learn and detect extract with) memoised by image content: while the user moves keypoints and tries again, neither
    the support image nor the query changes, so "Try" needs no backbone pass after the first."""

    def __init__(self, features: Callable, size: int = 4) -> None:
        self._features, self._size = features, int(size)
        self._cache: dict[str, tuple] = {}
        self.hits = 0

    def __call__(self, rgb: np.ndarray, timings: dict | None = None, with_coarse: bool = False):
        a = np.ascontiguousarray(rgb)
        key = f"{a.shape}{a.dtype}{with_coarse}" + hashlib.sha1(a.data).hexdigest()
        if key in self._cache:
            self.hits += 1
            self._cache[key] = self._cache.pop(key)  # most recent last
            if timings is not None:
                timings.update(backbone=0.0, objectness=0.0)
            return self._cache[key]
        out = self._features(a, timings, with_coarse)
        self._cache[key] = out
        while len(self._cache) > self._size:
            self._cache.pop(next(iter(self._cache)))
        return out


class AnnotationSession:
    """The support image, the output paths and what may be overwritten, a lazily built model for "Try"."""

    def __init__(self, image: str | os.PathLike | np.ndarray, out: str | os.PathLike,
                 keypoints: str | os.PathLike | None = None, *, overwrite: bool = False, backbone: str = "auto",
                 device: str | None = None, weights: str | None = None, rotations: tuple[float, ...] | None = None,
                 grab: Callable[[], np.ndarray] | None = None) -> None:
        if isinstance(image, np.ndarray):
            self.image_path: Path | None = None
            self.rgb = to_rgb_uint8(image, "support image")
        else:
            self.image_path = Path(image)
            self.rgb = load_rgb(image)
        self.height, self.width = self.rgb.shape[:2]
        self.out = check_output_path(out)
        self.overwrite = bool(overwrite)
        self.mask_out = self.out.with_name(f"{self.out.stem}_mask.png")
        self.names: list[str] = []
        self.keypoints = np.zeros((0, 2))
        self.mask: np.ndarray | None = None
        self._may_overwrite: set[Path] = set()  # files this session loaded or wrote
        if keypoints is not None:
            self._load_initial(Path(keypoints))
        self.image_png = encode_png(self.rgb)
        self.backbone, self.device, self.weights = backbone, device, weights
        self.rotations = rotations
        self.grab = grab
        self.query: np.ndarray | None = None
        self._model = None
        self._protos_key: str | None = None
        self._protos = None
        self._lock = threading.Lock()  # one Try / save at a time
        self.saved = threading.Event()
        self.saved_path: Path | None = None

    def _load_initial(self, path: Path) -> None:
        ann = load_support_keypoints(path)
        names, kps = parse_points(list(ann.names), ann.keypoints.tolist(), self.width, self.height, min_points=0)
        self.names, self.keypoints = names, kps
        self._may_overwrite.add(path.resolve())
        if ann.mask is not None:
            m = load_rgb(ann.mask)
            if m.shape[:2] != (self.height, self.width):
                raise AnyOKPError(f"mask '{ann.mask}' is {m.shape[1]}x{m.shape[0]} but the image is {self.width}x{self.height}")
            self.mask = m[..., 0] > 127
            self._may_overwrite.add(Path(ann.mask).resolve())
            if path.resolve() == self.out.resolve():
                self.mask_out = Path(ann.mask)

    # -- what the page starts from ----------------------------------------------------------------------
    def state(self) -> dict:
        """The page's starting point: image size, keypoints loaded, output path, whether "Try" can use a live source."""
        from .viz import IDENTITY_PALETTE

        return {"width": self.width, "height": self.height,
                "image": self.image_path.name if self.image_path else "support image",
                "names": list(self.names), "keypoints": [[float(u), float(v)] for u, v in self.keypoints],
                "has_mask": self.mask is not None, "out": str(self.out), "out_exists": self.out.exists(),
                "live": self.grab is not None, "palette": IDENTITY_PALETTE.tolist()}

    def mask_png(self) -> bytes | None:
        return None if self.mask is None else encode_png(self.mask.astype(np.uint8) * 255)

    # -- saving -------------------------------------------------------------------------------------------
    def _check_overwrite(self, path: Path, overwrite: bool) -> None:
        if path.exists() and not (overwrite or self.overwrite or path.resolve() in self._may_overwrite):
            raise OverwriteRefused(f"'{path}' exists and was not opened here: press Overwrite to replace it, "
                                   "or start the annotator with another --out")

    def save(self, body: dict) -> dict:
        """Write the support JSON (and the mask PNG) atomically in the format `learn` reads; returns the paths."""
        names, kps = parse_points(body.get("names"), body.get("keypoints"), self.width, self.height)
        mask = decode_mask(body["mask"], self.width, self.height) if body.get("mask") else None
        if mask is not None and not mask.any():
            mask = None
        overwrite = bool(body.get("overwrite"))
        with self._lock:
            check_output_path(self.out)
            self._check_overwrite(self.out, overwrite)
            if mask is not None:
                self._check_overwrite(self.mask_out, overwrite)
            doc: dict[str, Any] = {"names": names, "keypoints": [[round(float(u), 2), round(float(v), 2)] for u, v in kps]}
            if mask is not None:
                atomic_write_bytes(self.mask_out, encode_png(mask.astype(np.uint8) * 255))
                self._may_overwrite.add(self.mask_out.resolve())
                doc["mask"] = os.path.relpath(self.mask_out, self.out.parent)
            if self.image_path is not None:
                doc["image"] = os.path.relpath(self.image_path.resolve(), self.out.parent.resolve())
            atomic_write_json(self.out, doc)
            self._may_overwrite.add(self.out.resolve())
            self.names, self.keypoints, self.mask = names, kps, mask
            self.saved_path = self.out
        return {"saved": str(self.out), "mask": str(self.mask_out) if mask is not None else None, "keypoints": len(names)}

    # -- try: learn on the current clicks, detect on a query ---------------------------------------------
    def set_query(self, data: bytes) -> dict:
        """Decode an uploaded query image for "Try"; a bad file is one error line and the old query stays."""
        self.query = decode_image(data, "query image")
        return {"width": int(self.query.shape[1]), "height": int(self.query.shape[0])}

    def _model_for_try(self):
        if self._model is None:
            from .pipeline import AnyOKP

            self._model = AnyOKP(backbone=self.backbone, device=self.device, weights=self.weights, rotations=self.rotations)
            # learn() and detect() both take their features from AnyOKP._features: memoise that one
            self._model._features = FeatureCache(self._model._features)
        return self._model

    def try_detect(self, body: dict) -> tuple[bytes, dict]:
        """Learn prototypes from the page's current clicks, detect on the query (or a live frame): the Fig. 8 drawing."""
        from .viz import side_by_side

        names, kps = parse_points(body.get("names"), body.get("keypoints"), self.width, self.height)
        mask = decode_mask(body["mask"], self.width, self.height) if body.get("mask") else None
        if body.get("source") == "live":
            if self.grab is None:
                raise AnyOKPError("no live source: start the annotator with --source 0 (camera) or a video/URL")
            query = to_rgb_uint8(self.grab(), "live frame")
        else:
            if self.query is None:
                raise AnyOKPError("no query image yet: choose one with 'Query image' first")
            query = self.query
        with self._lock:
            t_load = time.perf_counter()
            okp = self._model_for_try()
            t0 = time.perf_counter()
            key = hashlib.sha1(json.dumps([names, kps.tolist()]).encode() + (mask.tobytes() if mask is not None else b"")).hexdigest()
            if key != self._protos_key:
                self._protos, self._protos_key = okp.learn(self.rgb, kps, names, mask), key
            t1 = time.perf_counter()
            det = okp.detect(query, self._protos)
            t2 = time.perf_counter()
        drawing = side_by_side(self.rgb, kps, names, query, det)
        info = {"instances": len(det.instances), "backbone": okp.backbone.name,
                "load_ms": round((t0 - t_load) * 1000), "learn_ms": round((t1 - t0) * 1000),
                "detect_ms": round((t2 - t1) * 1000),
                "detection": det.to_json("live" if body.get("source") == "live" else "query")}
        return encode_png(drawing), info
