"""AnyOKP (paper III-E): learn prototypes from one support image, detect keypoints per instance in a query image."""
from __future__ import annotations

import time
from typing import Sequence

import cv2
import numpy as np
import torch

from . import backbones as _bb
from .enhance import binned_sq_norms, objectness_attention, objectness_map
from .errors import AnyOKPError
from .grouping import edge_descriptors, edge_similarity, group_candidates
from .imageio import to_rgb_uint8
from .matching import CROP_RING, best_prototypes, best_prototypes_reference, candidate_keypoints
from .metrics import min_keypoints as default_min_keypoints
from .prototypes import Prototypes, binned_vectors, foreground_edges, prototype_indices
from .types import Detection, Instance
from .views import normalise_rotations, rotate_support

#: Edge-similarity threshold tau_E per backbone family (the paper tuned 0.3 for DINO; DESIGN.md: ~0.4 for effnet).
TAU_E_DEFAULT = {"effnet_lite0": 0.4}
#: Added to the default tau_E for prototypes with several support views: taking the best view per pair lifts the
#: edge scores of wrong pairs too (sim tuning seed, effnet_lite0, views 0,+-45: 0.45 beat 0.4 on all four scores).
TAU_E_MULTIVIEW_STEP = 0.05


class Letterbox:
    """Pad-to-square (bottom/right) + resize to the backbone's input, and the pixel <-> grid coordinate maps."""

    def __init__(self, width: int, height: int, size: int, grid: int = 64):
        self.width, self.height, self.size, self.grid = width, height, size, grid
        s = size / max(width, height)
        self.new_w, self.new_h = max(1, round(width * s)), max(1, round(height * s))
        self.sx, self.sy = self.new_w / width, self.new_h / height

    def image(self, rgb: np.ndarray) -> np.ndarray:
        """The padded, resized S x S x 3 uint8 image."""
        interp = cv2.INTER_AREA if self.new_w < self.width else cv2.INTER_LINEAR
        out = np.zeros((self.size, self.size, 3), np.uint8)
        out[: self.new_h, : self.new_w] = cv2.resize(rgb, (self.new_w, self.new_h), interpolation=interp)
        return out

    def mask(self, mask: np.ndarray) -> np.ndarray:
        """A (grid, grid) bool foreground map from an image-sized mask."""
        m = np.zeros((self.size, self.size), np.float32)
        m[: self.new_h, : self.new_w] = cv2.resize(mask.astype(np.float32), (self.new_w, self.new_h), interpolation=cv2.INTER_AREA)
        return cv2.resize(m, (self.grid, self.grid), interpolation=cv2.INTER_AREA) > 0.5

    def to_grid(self, uv: np.ndarray) -> np.ndarray:
        """Image pixels (u, v) (pixel centres at integers) -> continuous grid coordinates (cell centres at +0.5)."""
        uv = np.asarray(uv, np.float64)
        g = self.grid / self.size
        return np.stack([(uv[:, 0] + 0.5) * self.sx * g, (uv[:, 1] + 0.5) * self.sy * g], axis=1)

    def to_image(self, gxy: np.ndarray) -> np.ndarray:
        """Inverse of `to_grid`."""
        gxy = np.asarray(gxy, np.float64)
        g = self.size / self.grid
        return np.stack([gxy[:, 0] * g / self.sx - 0.5, gxy[:, 1] * g / self.sy - 0.5], axis=1)


class AnyOKP:
    """One-shot, instance-aware object keypoint extraction with a pretrained backbone (training-free)."""

    def __init__(self, backbone: str = "auto", device: str | torch.device | None = None, weights: str | None = None, *,
                 objectness: bool | None = None, alpha: float = 5.0, binning: bool = True, tau_kp: float = 0.0,
                 tau_e: float | None = None, nms_radius: int = 3, n_seg: int = 8, min_keypoints: int | None = None,
                 fast: bool = True, rotations: Sequence[float] | None = None, tau_ins: float = 0.0):
        self.backbone = _bb.get_backbone(backbone, device=device, weights=weights)
        self.device = self.backbone.device
        self.objectness = self.backbone.objectness_default if objectness is None else bool(objectness)
        self.alpha, self.binning, self.n_seg = float(alpha), bool(binning), int(n_seg)
        self.tau_kp, self.nms_radius, self.fast = float(tau_kp), int(nms_radius), bool(fast)
        self.tau_e = TAU_E_DEFAULT.get(self.backbone.name, 0.3) if tau_e is None else float(tau_e)
        self._tau_e_given = tau_e is not None
        #: Instances scoring below tau_INS (mean keypoint + mean edge similarity, halved) are dropped; 0 keeps all
        #: sub-graphs with enough keypoints, as the paper does.
        self.tau_ins = float(tau_ins)
        self.min_keypoints = min_keypoints
        #: In-plane rotations (degrees) of the support learned as extra views; view 0 is the support as clicked.
        self.rotations = normalise_rotations(rotations)

    @classmethod
    def for_prototypes(cls, protos: Prototypes, backbone: str | None = None, device: str | torch.device | None = None,
                       weights: str | None = None, **overrides) -> "AnyOKP":
        """A model with the enhancement settings `protos` were learned with (their backbone unless `backbone`);
        keyword overrides that are None are ignored."""
        enh = protos.settings.get("enhance", {})
        kw = {k: enh[k] for k in ("objectness", "binning", "alpha", "n_seg") if k in enh}
        kw.update({k: v for k, v in overrides.items() if v is not None})
        return cls(backbone=backbone or protos.backbone, device=device, weights=weights, **kw)

    def edge_threshold(self, n_views: int = 1) -> float:
        """tau_E for prototypes with n_views support views: the given one, else the default (+ the multi-view step)."""
        return self.tau_e if self._tau_e_given or n_views <= 1 else self.tau_e + TAU_E_MULTIVIEW_STEP

    # -- settings that prototypes must share with the running model --------------------------------------
    def enhance_settings(self) -> dict:
        """The feature-enhancement settings a `.okp` records and detection checks."""
        return {"objectness": self.objectness, "alpha": self.alpha, "binning": self.binning, "n_seg": self.n_seg}

    def settings(self) -> dict:
        """Backbone and enhancement settings, as stored in a `.okp`."""
        return {"backbone": self.backbone.settings(), "enhance": self.enhance_settings()}

    def check_compatible(self, protos: Prototypes) -> None:
        """Refuse prototypes learned with another backbone or other settings (one clear line)."""
        mine, theirs = self.settings(), protos.settings
        for part in ("backbone", "enhance"):
            diff = sorted(k for k in set(mine[part]) | set(theirs.get(part, {})) if mine[part].get(k) != theirs.get(part, {}).get(k))
            if diff:
                k = diff[0]
                raise AnyOKPError(
                    f"prototypes were learned with {part} {k}={theirs.get(part, {}).get(k)!r} but this model has "
                    f"{k}={mine[part].get(k)!r}: use --backbone {protos.backbone} with the same settings, or learn them again")

    # -- features ------------------------------------------------------------------------------------------
    def features(self, rgb: np.ndarray, timings: dict | None = None) -> tuple[torch.Tensor, torch.Tensor, Letterbox]:
        """Backbone + objectness attention: (Z_A (D, 64, 64), objectness O (64, 64) in [-1, 1], letterbox)."""
        t0 = time.perf_counter()
        rgb = to_rgb_uint8(rgb)
        lb = Letterbox(rgb.shape[1], rgb.shape[0], self.backbone.input_size, self.backbone.grid)
        x = torch.from_numpy(lb.image(rgb)).to(self.device).permute(2, 0, 1)[None].float().div_(255.0)
        with torch.inference_mode():
            z = self.backbone.extract(x)[0].float()
            t1 = _sync_time(self.device)
            if self.objectness:
                z, o = objectness_attention(z, self.alpha)
            else:
                o = objectness_map(z)
        if timings is not None:
            timings["backbone"] = t1 - t0
            timings["objectness"] = _sync_time(self.device) - t1
        return z, o, lb

    # -- learning -----------------------------------------------------------------------------------------
    def learn(self, support_rgb: np.ndarray, keypoints: np.ndarray | Sequence, names: Sequence[str] | None = None,
              mask: np.ndarray | None = None) -> Prototypes:
        """Keypoint prototypes (each keypoint and its 4 neighbours) and edge prototypes from one support image,
        in each support view (the image as given and its in-plane rotations `self.rotations`)."""
        rgb = to_rgb_uint8(support_rgb, "support image")
        H, W = rgb.shape[:2]
        kps = _check_keypoints(keypoints, W, H)
        names = _check_names(names, len(kps))
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape[:2] != (H, W):
                raise AnyOKPError(f"mask is {mask.shape[1]}x{mask.shape[0]} but the support image is {W}x{H}: use a mask of the image's size")
            mask = mask[..., 0] if mask.ndim == 3 else mask
            mask = mask > 0
        views = [self._learn_view(*rotate_support(rgb, kps, mask, a), crop=i > 0) for i, a in enumerate(self.rotations)]
        edges = foreground_edges(views[0]["gxy"], views[0]["fg"])  # the support as clicked decides the graph
        e = torch.as_tensor(edges, dtype=torch.long).reshape(-1, 2)
        with torch.inference_mode():
            eprot = []
            for v in views:
                g = torch.as_tensor(v["gxy"], dtype=torch.float32, device=self.device)
                d = edge_descriptors(v["z"], g[e[:, 0]], g[e[:, 1]], self.n_seg)
                ok = torch.as_tensor(v["inside"], device=self.device)
                eprot.append(d * (ok[e[:, 0]] & ok[e[:, 1]]).to(d.dtype)[:, None, None])  # a lost end: no prototype

        def stack(key: str) -> torch.Tensor:
            return torch.stack([v[key] for v in views]).contiguous()

        return Prototypes(
            names=names, keypoints=kps, support_size=(W, H), settings=self.settings(),
            support_features=stack("z"), support_sq_norms=stack("sq"), prototype_index=stack("pidx"),
            keypoint_prototypes=stack("vecs"), edges=e.to(self.device), edge_prototypes=torch.stack(eprot).contiguous(),
            support_boxes=stack("box"),
            meta={"mask": mask is not None, "rotations": list(self.rotations)})

    def _learn_view(self, rgb: np.ndarray, kps: np.ndarray, mask: np.ndarray | None, inside: np.ndarray,
                    crop: bool = False) -> dict:
        """Features, prototype indices and vectors of one support view (keypoints outside it get none); a
        cropped view is searched only around the object (its background repeats the first view's)."""
        z, o, lb = self.features(rgb)
        G = z.shape[-1]
        gxy = lb.to_grid(kps)
        pidx = prototype_indices(gxy, G, inside).to(self.device)
        flat = pidx.clamp_min(0).reshape(-1)
        ys, xs = flat // G, flat % G
        with torch.inference_mode():
            vecs = binned_vectors(z, ys, xs) if self.binning else z[:, ys, xs].T
            vecs = vecs * (pidx.reshape(-1, 1) >= 0)
            sq = binned_sq_norms(z) if self.binning else (z * z).sum(0)
        if mask is not None:
            fg = lb.mask(mask)
        elif self.objectness:
            fg = (o > 0).cpu().numpy()
        else:
            fg = None
        box = search_box(pidx, fg, G, self.binning) if crop else (0, G, 0, G)
        return {"z": z.contiguous(), "sq": sq, "pidx": pidx, "vecs": vecs.reshape(len(kps), pidx.shape[1], -1),
                "gxy": gxy, "fg": fg, "inside": inside, "box": torch.tensor(box, dtype=torch.long, device=self.device)}

    # -- detection ----------------------------------------------------------------------------------------
    def detect(self, query_rgb: np.ndarray, protos: Prototypes) -> Detection:
        """Candidates by best-prototype pairs + NMS, then edge-based grouping into instances (query pixels)."""
        self.check_compatible(protos)
        t0 = time.perf_counter()
        rgb = to_rgb_uint8(query_rgb, "query image")
        H, W = rgb.shape[:2]
        protos = protos if protos.support_features.device == self.device else protos.to(self.device)
        timings: dict[str, float] = {}
        z, o, lb = self.features(rgb, timings)
        t1 = _sync_time(self.device)
        with torch.inference_mode():
            if self.fast:
                idx, sim = best_prototypes(protos.support_features, z, self.binning, protos.support_sq_norms,
                                           protos.support_boxes)
            else:
                idx, sim = best_prototypes_reference(protos.support_features, z, self.binning, protos.support_boxes)
            t2 = _sync_time(self.device)
            timings["bpp"] = t2 - t1
            cands = candidate_keypoints(idx, sim, protos.proto_identity(), protos.n_kp, z.shape[-1], self.tau_kp, self.nms_radius)
            t3 = _sync_time(self.device)
            timings["nms"] = t3 - t2
            pairs, phi = self._candidate_edges(z, cands, protos)
        cands_np = cands.cpu().numpy().astype(np.float64)
        ident = cands_np[:, 0].astype(int)
        mk = self.min_keypoints if self.min_keypoints is not None else default_min_keypoints(protos.n_kp)
        groups = group_candidates(ident, cands_np[:, 3], pairs, phi, self.edge_threshold(protos.n_views), mk)
        uv = lb.to_image(cands_np[:, 1:3]) if len(cands_np) else np.zeros((0, 2))
        instances = []
        for grp in groups:
            kp = {int(ident[v]): (float(uv[v, 0]), float(uv[v, 1])) for v in grp.vertices}
            ks = {int(ident[v]): float(cands_np[v, 3]) for v in grp.vertices}
            edge_ids = [tuple(sorted((int(ident[a]), int(ident[b])))) for a, b in grp.pairs]
            score = 0.5 * (np.mean(list(ks.values())) + (np.mean(grp.edge_scores) if grp.edge_scores else 0.0))
            if score >= self.tau_ins:
                instances.append(Instance(keypoints=dict(sorted(kp.items())), score=float(score), keypoint_scores=ks, edges=edge_ids))
        instances.sort(key=lambda i: -i.score)
        for n, inst in enumerate(instances):
            inst.id = n
        out_c = np.concatenate([cands_np[:, :1], uv, cands_np[:, 3:4]], axis=1) if len(cands_np) else np.zeros((0, 4))
        timings["grouping"] = time.perf_counter() - t3
        timings["total"] = time.perf_counter() - t0
        return Detection(instances=instances, candidates=out_c, width=W, height=H, names=list(protos.names),
                         backbone=self.backbone.name, timings=timings, objectness=o.cpu().numpy())

    def _candidate_edges(self, z: torch.Tensor, cands: torch.Tensor, protos: Prototypes) -> tuple[np.ndarray, np.ndarray]:
        """All candidate pairs whose identities have an edge prototype, with their eq. 8 similarity."""
        ident = cands[:, 0].long()
        pa, pb, pe = [], [], []
        for e, (k, l) in enumerate(protos.edges.tolist()):
            ia = torch.nonzero(ident == k).flatten()
            ib = torch.nonzero(ident == l).flatten()
            if len(ia) and len(ib):
                a, b = torch.meshgrid(ia, ib, indexing="ij")
                pa.append(a.flatten()); pb.append(b.flatten()); pe.append(torch.full((a.numel(),), e, dtype=torch.long, device=z.device))
        if not pa:
            return np.zeros((0, 2), int), np.zeros(0)
        a, b, e = torch.cat(pa), torch.cat(pb), torch.cat(pe)
        xy = cands[:, 1:3]
        desc = edge_descriptors(z, xy[a], xy[b], self.n_seg)
        # the best support view per pair: an instance turned like one view matches that view's edges
        phi = torch.stack([edge_similarity(desc, ep[e]) for ep in protos.edge_prototypes]).amax(dim=0)
        return torch.stack([a, b], 1).cpu().numpy(), phi.cpu().numpy().astype(np.float64)


def search_box(pidx: torch.Tensor, fg: np.ndarray | None, grid: int, binning: bool, margin: float = 0.25
               ) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1) crop of a support view searched for best prototypes: the prototype pixels and the
    foreground, grown by `margin` of their extent (at least 2 cells) and the binning ring, within the grid."""
    idx = pidx[pidx >= 0].cpu().numpy()
    ys, xs = idx // grid, idx % grid
    if fg is not None and fg.any():
        fy, fx = np.nonzero(fg)
        ys, xs = np.concatenate([ys, fy]), np.concatenate([xs, fx])
    if len(ys) == 0:
        return 0, grid, 0, grid
    grow_y = max(2, int(np.ceil(margin * (ys.max() - ys.min() + 1)))) + (CROP_RING if binning else 0)
    grow_x = max(2, int(np.ceil(margin * (xs.max() - xs.min() + 1)))) + (CROP_RING if binning else 0)
    return (max(0, int(ys.min()) - grow_y), min(grid, int(ys.max()) + 1 + grow_y),
            max(0, int(xs.min()) - grow_x), min(grid, int(xs.max()) + 1 + grow_x))


def _sync_time(device: torch.device) -> float:
    """perf_counter after the device's queued work is done (CUDA runs asynchronously)."""
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter()


def _check_keypoints(keypoints, width: int, height: int) -> np.ndarray:
    try:
        kps = np.asarray(keypoints, dtype=np.float64)
    except (TypeError, ValueError):
        raise AnyOKPError("keypoints must be a list of [u, v] pixel pairs") from None
    if kps.ndim != 2 or kps.shape[1] != 2:
        raise AnyOKPError(f"keypoints have shape {kps.shape}: expected (K, 2) rows of [u, v] pixels")
    if len(kps) < 2:
        raise AnyOKPError(f"{len(kps)} keypoint given: click at least 2 keypoints on the support object")
    if not np.isfinite(kps).all():
        raise AnyOKPError("keypoints contain NaN or infinite values")
    bad = np.flatnonzero((kps[:, 0] < 0) | (kps[:, 0] > width - 1) | (kps[:, 1] < 0) | (kps[:, 1] > height - 1))
    if len(bad):
        u, v = kps[bad[0]]
        raise AnyOKPError(f"keypoint {bad[0]} at ({u:.1f}, {v:.1f}) lies outside the {width}x{height} support image")
    return kps


def _check_names(names, n: int) -> list[str]:
    if names is None:
        return [f"kp{i}" for i in range(n)]
    names = [str(x) for x in names]
    if len(names) != n:
        raise AnyOKPError(f"{len(names)} names for {n} keypoints: give one name per keypoint")
    dup = sorted({x for x in names if names.count(x) > 1})
    if dup:
        raise AnyOKPError(f"duplicate keypoint name '{dup[0]}': every keypoint needs its own name")
    return names
