"""Keypoint and edge prototypes learned from one support image (paper III-B), and the `.okp` file format.

A `.okp` file is a safetensors file: tensors plus a JSON string under the metadata key "anyokp" (backbone and
its settings, enhancement settings, keypoint names, format version). No pickle anywhere.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .enhance import ADJACENT, SPACING, pool3
from .errors import AnyOKPError
from .fileio import atomic_write_bytes

#: Views whose cameras looked from within this many degrees of each other pool their keypoint labels for the
#: view-consistency rule (`Prototypes.covisibility`). On the sim tuning seed 101 with two-placement onboarded cards,
#: 5 to 90 deg gave scores within 0.002 (R_KP 0.794 -> 0.816, P_KP 0.944 -> 0.936): 15 keeps the pooling to views of
#: one side, while a box's front and back (180 deg apart) stay apart.
COVISIBLE_DEG = 15.0
FORMAT_VERSION = 2  # 2: a leading view axis (support rotations); version 1 files load as one view
#: The keypoint pixel and its 4 adjacent pixels: the prototypes of one identity.
PROTOTYPE_OFFSETS: tuple[tuple[int, int], ...] = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))


def binned_vectors(z_a: torch.Tensor, ys: torch.Tensor, xs: torch.Tensor) -> torch.Tensor:
    """Binned vectors (17 D) at a few grid pixels, gathered from zero-padded maps: (N, 17 D)."""
    pad = SPACING
    za = torch.nn.functional.pad(z_a, (pad, pad, pad, pad))
    zp = torch.nn.functional.pad(pool3(z_a), (pad, pad, pad, pad))
    parts = [za[:, ys + pad, xs + pad]]
    parts += [za[:, ys + pad + dy, xs + pad + dx] for dy, dx in ADJACENT]
    parts += [zp[:, ys + pad + SPACING * dy, xs + pad + SPACING * dx] for dy, dx in ADJACENT]
    return torch.cat(parts, dim=0).T


@dataclass
class Prototypes:
    """Everything detection needs from the support image: features (precomputed support side), prototypes, edges.

    V views: each real support image (view 0 first) and its in-plane rotations (anyokp.views); `meta["views"]`
    records each view's source image, rotation, size and keypoints, `meta["view_poses"]` the camera pose in the
    object frame per view when known (robot onboarding).
    """

    names: list[str]
    keypoints: np.ndarray  # (K, 2) support-image pixels (u, v)
    support_size: tuple[int, int]  # (width, height) of the support image
    settings: dict  # {"backbone": {...backbone.settings()}, "enhance": {...}}
    support_features: torch.Tensor  # (V, D, G, G) enhanced maps Z_A of the support views
    support_sq_norms: torch.Tensor  # (V, G, G) squared norms of the support's binned (or plain) vectors
    prototype_index: torch.Tensor  # (V, K, 5) long, flat grid index of each keypoint's prototype pixels, -1 none
    keypoint_prototypes: torch.Tensor  # (V, K, 5, D_B) the prototype vectors themselves
    edges: torch.Tensor  # (E, 2) long identity pairs (k < l) kept as edge prototypes
    edge_prototypes: torch.Tensor  # (V, E, N_SEG, D) segment descriptors (zero where a view lost an end)
    support_boxes: torch.Tensor | None = None  # (V, 4) long (y0, y1, x0, x1): the crop each view is searched in
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.support_boxes is None:  # every view searched whole
            V, G = self.support_features.shape[0], self.support_features.shape[-1]
            self.support_boxes = torch.tensor([[0, G, 0, G]] * V, dtype=torch.long, device=self.support_features.device)

    @property
    def n_kp(self) -> int:
        """Number of keypoint identities."""
        return len(self.names)

    @property
    def backbone(self) -> str:
        """Registry name of the backbone the prototypes were learned with."""
        return self.settings["backbone"]["name"]

    @property
    def n_views(self) -> int:
        """Number of support views (1 + the number of extra rotations)."""
        return int(self.support_features.shape[0])

    @property
    def rotations(self) -> list[float]:
        """The in-plane rotation (degrees) of each view; view 0 is the support as clicked."""
        return [float(a) for a in self.meta.get("rotations", [0.0] * self.n_views)]

    @property
    def scales(self) -> list[float]:
        """The scale factor each view was copied at (1: the image as given)."""
        return [float(a) for a in self.meta.get("scales", [1.0] * self.n_views)]

    def presence(self) -> np.ndarray:
        """(V, K) bool: which keypoints each support view has a prototype of (the view-consistency rule's input)."""
        return (self.prototype_index >= 0).any(dim=2).cpu().numpy()

    def covisibility(self, within_deg: float = COVISIBLE_DEG) -> np.ndarray:
        """(V, K) bool, the view-consistency rule's input: the keypoints each view labels, pooled with those of the
        views whose camera looked from within `within_deg` of its direction (views with a known pose only).

        A view's labels are a subset of what it shows (onboarding labels a keypoint only where its patch matches), so
        two views from one direction, each labelling what it matched, together say better what that side shows."""
        pres = self.presence()
        poses = self.meta.get("view_poses") or []
        posed = [v for v, T in enumerate(poses) if T is not None]
        if within_deg <= 0 or len(posed) < 2 or len(poses) != self.n_views:
            return pres
        c = np.asarray([np.asarray(poses[v], np.float64)[:3, 3] for v in posed])
        norm = np.linalg.norm(c, axis=1)
        ok = norm > 1e-9  # a camera at the object's origin has no direction
        idx = np.asarray(posed)[ok]
        d = c[ok] / norm[ok, None]
        near = d @ d.T >= np.cos(np.radians(within_deg)) - 1e-9
        out = pres.copy()
        out[idx] = (near.astype(np.int64) @ pres[idx].astype(np.int64)) > 0
        return out

    def max_covisible(self, presence: np.ndarray | None = None) -> int:
        """The most keypoints one support view shows: what an instance seen from one viewpoint can have at best (all
        of them for a single view; fewer for views of an object's several sides). `presence`: presence(), if at hand."""
        if not self.n_views:
            return self.n_kp
        return max(1, int((self.presence() if presence is None else presence).sum(axis=1).max()))

    def proto_identity(self) -> torch.Tensor:
        """(V*G*G,) long: the identity each support pixel of each view is a prototype of, -1 for the others.

        Index v*G*G + y*G + x is pixel (y, x) of view v. Where the 4-neighbourhoods of two keypoints overlap, a
        keypoint's own pixel wins over a neighbour.
        """
        V, G = self.n_views, self.support_features.shape[-1]
        ident = torch.full((V, G * G), -1, dtype=torch.long, device=self.prototype_index.device)
        ks = torch.arange(self.n_kp, device=ident.device).expand(V, -1)
        base = (torch.arange(V, device=ident.device) * (G * G))[:, None]
        flat = ident.view(-1)
        for col in range(self.prototype_index.shape[2] - 1, -1, -1):  # all views at once, column 0 written last
            idx = self.prototype_index[:, :, col]
            ok = idx >= 0
            flat[(idx + base)[ok]] = ks[ok]
        return flat

    def select_views(self, keep: Sequence[int]) -> "Prototypes":
        """A copy with only the support views `keep` (indices, in order; view 0 among them stays first). Edges are
        kept as learned: a view without an edge's ends has zero descriptors there, as when it was learned."""
        idx = [int(v) for v in keep]
        if not idx or any(not 0 <= v < self.n_views for v in idx):
            raise AnyOKPError(f"views {list(keep)} are not among the {self.n_views} support views: give indices "
                              f"0..{self.n_views - 1}")
        sel = torch.as_tensor(idx, dtype=torch.long, device=self.support_features.device)
        t = {k: getattr(self, k).index_select(0, sel.to(getattr(self, k).device))
             for k in (*_TENSORS, "support_boxes") if k != "edges"}
        meta = dict(self.meta)
        for k in ("rotations", "scales", "views", "view_poses"):
            if isinstance(meta.get(k), list) and len(meta[k]) == self.n_views:
                meta[k] = [meta[k][v] for v in idx]
        return Prototypes(self.names, self.keypoints, self.support_size, self.settings, edges=self.edges, meta=meta,
                          **t)

    def turned_at_most(self, degrees: float) -> list[int]:
        """Indices of the views turned in-plane by at most `degrees` (the real views and their near turns)."""
        return [v for v, a in enumerate(self.rotations) if abs(a) <= degrees + 1e-9]

    def to(self, device: torch.device | str) -> "Prototypes":
        """A copy with the tensors on `device`."""
        t = {k: getattr(self, k).to(device) for k in (*_TENSORS, "support_boxes")}
        return Prototypes(self.names, self.keypoints, self.support_size, self.settings, meta=self.meta, **t)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the `.okp` file atomically (temp file + rename)."""
        from safetensors.torch import save

        tensors = {k: getattr(self, k).detach().cpu().contiguous() for k in (*_TENSORS, "support_boxes")}
        tensors["keypoints"] = torch.as_tensor(np.asarray(self.keypoints, np.float64))
        header = {"format": "anyokp", "version": FORMAT_VERSION, "names": list(self.names),
                  "support_size": list(self.support_size), "settings": self.settings, "meta": self.meta}
        return atomic_write_bytes(path, save(tensors, metadata={"anyokp": json.dumps(header)}))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Prototypes":
        """Read a `.okp` file; a missing, corrupt, truncated or foreign file is an `AnyOKPError`."""
        from safetensors import safe_open

        p = Path(path)
        if not p.is_file():
            raise AnyOKPError(f"prototype file '{p}' not found: run 'python -m anyokp learn' to make it")
        try:
            with safe_open(str(p), framework="pt") as f:
                header = json.loads((f.metadata() or {})["anyokp"])
                tensors = {k: f.get_tensor(k) for k in f.keys()}
        except Exception as e:  # safetensors raises several types for damaged files
            raise AnyOKPError(f"prototype file '{p}' is corrupt or truncated ({type(e).__name__}): learn it again") from None
        if not isinstance(header, dict) or header.get("format") != "anyokp" or \
                header.get("version") not in (1, FORMAT_VERSION):
            raise AnyOKPError(f"'{p}' is not an AnyOKP v{FORMAT_VERSION} prototype file: learn it again with this version")
        missing = [k for k in (*_TENSORS, "keypoints") if k not in tensors]
        if missing:
            raise AnyOKPError(f"prototype file '{p}' lacks {', '.join(missing)}: learn it again")
        if header["version"] == 1:  # one view, no view axis
            for k in _VIEW_TENSORS:
                tensors[k] = tensors[k][None]
        check_okp_contents(header, tensors, f"prototype file '{p}'")
        return cls(names=header["names"], keypoints=tensors.pop("keypoints").numpy(),
                   support_size=tuple(header["support_size"]), settings=header["settings"],
                   meta=header.get("meta", {}), support_boxes=tensors.get("support_boxes"),
                   **{k: tensors[k] for k in _TENSORS})


def _fail(where: str, what: str) -> None:
    raise AnyOKPError(f"{where} is damaged ({what}): learn it again")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))


def _check_header(header: dict, where: str) -> None:
    names = header.get("names")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names) \
            or len(set(names)) != len(names):
        _fail(where, "'names' is not a list of distinct keypoint names")
    size = header.get("support_size")
    if not isinstance(size, list) or len(size) != 2 or not all(_is_int(v) and v > 0 for v in size):
        _fail(where, "'support_size' is not [width, height]")
    st = header.get("settings")
    bb = st.get("backbone") if isinstance(st, dict) else None
    enh = st.get("enhance") if isinstance(st, dict) else None
    if not isinstance(bb, dict) or not isinstance(enh, dict) or not isinstance(bb.get("name"), str):
        _fail(where, "'settings' lacks the backbone or enhancement settings")
    if not all(_is_int(bb.get(k)) and bb[k] > 0 for k in ("feature_dim", "grid")):
        _fail(where, "the backbone's feature_dim and grid are not positive integers")
    for k, ok in (("objectness", lambda v: isinstance(v, bool)), ("binning", lambda v: isinstance(v, bool)),
                  ("alpha", _is_num), ("n_seg", lambda v: _is_int(v) and v > 0)):
        if k in enh and not ok(enh[k]):
            _fail(where, f"enhancement setting {k}={enh[k]!r}")
    if not isinstance(header.get("meta", {}), dict):
        _fail(where, "'meta' is not a mapping")


def _ok_view_record(m, K: int) -> bool:
    if not isinstance(m, dict) or not isinstance(m.get("keypoints"), list) or len(m["keypoints"]) != K:
        return False
    size = m.get("size")
    if not isinstance(size, list) or len(size) != 2 or not all(_is_int(v) and v > 0 for v in size):
        return False
    return all(p is None or (isinstance(p, list) and len(p) == 2 and all(_is_num(x) for x in p))
               for p in m["keypoints"])


def _ok_pose(T) -> bool:
    if T is None:
        return True
    try:
        a = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        return False
    return a.shape == (4, 4) and bool(np.isfinite(a).all())


def _check_meta(meta: dict, V: int, K: int, where: str) -> None:
    rot = meta.get("rotations")
    if rot is not None and (not isinstance(rot, list) or len(rot) != V or not all(_is_num(a) for a in rot)):
        _fail(where, f"'rotations' is not {V} angles")
    sc = meta.get("scales")
    if sc is not None and (not isinstance(sc, list) or len(sc) != V or not all(_is_num(a) and a > 0 for a in sc)):
        _fail(where, f"'scales' is not {V} positive factors")
    views = meta.get("views")
    if views is not None and (not isinstance(views, list) or len(views) != V
                              or not all(_ok_view_record(m, K) for m in views)):
        _fail(where, f"'views' is not {V} view records with {K} keypoints each")
    poses = meta.get("view_poses")
    if poses is not None and (not isinstance(poses, list) or len(poses) != V or not all(_ok_pose(T) for T in poses)):
        _fail(where, f"'view_poses' is not {V} 4x4 poses")


def check_okp_contents(header: dict, tensors: dict, where: str) -> None:
    """Refuse a `.okp` whose header or tensors do not fit together (types, shapes, index ranges, finite values),
    so a damaged file is one AnyOKPError at load time rather than an error deep inside detection."""
    _check_header(header, where)
    K = len(header["names"])
    bb, enh = header["settings"]["backbone"], header["settings"]["enhance"]
    D, G, P = bb["feature_dim"], bb["grid"], len(PROTOTYPE_OFFSETS)
    floats = ("support_features", "support_sq_norms", "keypoint_prototypes", "edge_prototypes")
    for k in floats:
        if tensors[k].dtype != torch.float32:
            _fail(where, f"{k} is {tensors[k].dtype}, not float32")
    for k in ("prototype_index", "edges", "support_boxes"):
        if k in tensors and tensors[k].dtype != torch.int64:
            _fail(where, f"{k} is {tensors[k].dtype}, not int64")
    f, e, ep, kp = (tensors[k] for k in ("support_features", "edges", "edge_prototypes", "keypoint_prototypes"))
    if f.ndim != 4 or tuple(f.shape[1:]) != (D, G, G) or f.shape[0] < 1:
        _fail(where, f"support_features has shape {tuple(f.shape)}, expected (V, {D}, {G}, {G})")
    V = f.shape[0]
    shapes = {"support_sq_norms": (V, G, G), "prototype_index": (V, K, P), "edges": (None, 2),
              "edge_prototypes": (V, None, enh.get("n_seg"), D), "keypoint_prototypes": (V, K, P, None)}
    for k, want in shapes.items():
        t = tensors[k]
        if t.ndim != len(want) or any(w is not None and w != n for w, n in zip(want, t.shape)):
            _fail(where, f"{k} has shape {tuple(t.shape)}, expected {tuple('*' if w is None else w for w in want)}")
    if ep.shape[1] != e.shape[0]:
        _fail(where, f"{e.shape[0]} edges but {ep.shape[1]} edge prototypes")
    if kp.shape[3] not in (D, (1 + 2 * len(ADJACENT)) * D):
        _fail(where, f"keypoint prototypes of length {kp.shape[3]} for D = {D}")
    pidx = tensors["prototype_index"]
    if pidx.numel() and (int(pidx.min()) < -1 or int(pidx.max()) >= G * G):
        _fail(where, "prototype indices outside the feature grid")
    if e.numel() and (int(e.min()) < 0 or int(e.max()) >= K or bool((e[:, 0] == e[:, 1]).any())):
        _fail(where, "an edge names a keypoint that does not exist")
    boxes = tensors.get("support_boxes")
    if boxes is not None:
        if tuple(boxes.shape) != (V, 4):
            _fail(where, f"support_boxes has shape {tuple(boxes.shape)}, expected ({V}, 4)")
        y0, y1, x0, x1 = boxes.unbind(1)
        if bool(((y0 < 0) | (y1 > G) | (y0 >= y1) | (x0 < 0) | (x1 > G) | (x0 >= x1)).any()):
            _fail(where, "a support view's search box lies outside the feature grid")
    kps = tensors["keypoints"]
    if tuple(kps.shape) != (K, 2) or not kps.is_floating_point() or bool(torch.isinf(kps).any()):
        _fail(where, f"keypoints have shape {tuple(kps.shape)}, expected ({K}, 2) pixel positions")
    for k in floats:
        if not bool(torch.isfinite(tensors[k]).all()):
            _fail(where, f"{k} holds NaN or infinite values")
    _check_meta(header.get("meta", {}), V, K, where)


_TENSORS = ("support_features", "support_sq_norms", "prototype_index", "keypoint_prototypes", "edges", "edge_prototypes")
_VIEW_TENSORS = ("support_features", "support_sq_norms", "prototype_index", "keypoint_prototypes", "edge_prototypes")


def prototype_indices(grid_xy: np.ndarray, grid: int, keep: np.ndarray | None = None) -> torch.Tensor:
    """(K, 5) flat indices of each keypoint's cell and its 4 adjacent cells (-1 where off the grid, or for
    the keypoints `keep` marks False)."""
    cx = np.clip(np.floor(grid_xy[:, 0]).astype(int), 0, grid - 1)
    cy = np.clip(np.floor(grid_xy[:, 1]).astype(int), 0, grid - 1)
    keep = np.ones(len(grid_xy), bool) if keep is None else np.asarray(keep, bool)
    cols = []
    for dy, dx in PROTOTYPE_OFFSETS:
        y, x = cy + dy, cx + dx
        inside = (y >= 0) & (y < grid) & (x >= 0) & (x < grid) & keep
        cols.append(np.where(inside, y * grid + x, -1))
    return torch.as_tensor(np.stack(cols, 1), dtype=torch.long)


def foreground_edges(grid_xy: np.ndarray, foreground: np.ndarray | None, min_inside: float = 0.5,
                     n_samples: int = 32) -> list[tuple[int, int]]:
    """All keypoint pairs, except those lying mostly outside the foreground (a (G, G) bool map, or None = keep all)."""
    K = len(grid_xy)
    pairs = [(k, l) for k in range(K) for l in range(k + 1, K)]
    if foreground is None:
        return pairs
    G = foreground.shape[0]
    t = (np.arange(n_samples) + 0.5) / n_samples
    kept = []
    for k, l in pairs:
        pts = grid_xy[k][None] + (grid_xy[l] - grid_xy[k])[None] * t[:, None]
        xi = np.clip(np.floor(pts[:, 0]).astype(int), 0, G - 1)
        yi = np.clip(np.floor(pts[:, 1]).astype(int), 0, G - 1)
        if foreground[yi, xi].mean() >= min_inside:
            kept.append((k, l))
    return kept
