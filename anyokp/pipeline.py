"""AnyOKP (paper III-E): learn prototypes from one support image, detect keypoints per instance in a query image."""
from __future__ import annotations

import contextlib
import threading
import time
from typing import Sequence

import cv2
import numpy as np
import torch

from . import backbones as _bb
from .enhance import binned_sq_norms, objectness_attention, objectness_map
from .errors import AnyOKPError
from .grouping import LAYOUT_TOL, edge_descriptors, edge_similarity, group_candidates, view_layouts
from .imageio import to_rgb_uint8
from .matching import (CROP_RING, EXCLUDED_SQ_NORM, best_prototypes, best_prototypes_reference, candidate_cells,
                       candidate_keypoints)
from .metrics import min_keypoints as default_min_keypoints
from .prototypes import Prototypes, binned_vectors, foreground_edges, prototype_indices
from .types import Detection, Instance
from .view_select import DEFAULT_VIEWS, own_identity, parse_views, search_cells, select
from .views import SupportView, normalise_rotations, normalise_scales, rotate_support, rotation_centre, union_names

#: Edge-similarity threshold tau_E per backbone family (the paper tuned 0.3 for DINO; DESIGN.md: ~0.4 for effnet).
TAU_E_DEFAULT = {name: 0.4 for name in _bb.EFFNETS}  # tuned on Lite0; Lite1/2 take the family value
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

    def image_cells(self) -> torch.Tensor | None:
        """(grid*grid,) bool: the grid cells that hold image pixels (not only the padding); None when all do."""
        rows = -(-self.new_h * self.grid // self.size)
        cols = -(-self.new_w * self.grid // self.size)
        if rows >= self.grid and cols >= self.grid:
            return None
        m = torch.zeros(self.grid, self.grid, dtype=torch.bool)
        m[:rows, :cols] = True
        return m.reshape(-1)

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
                 fast: bool = True, rotations: Sequence[float] | None = None, tau_ins: float = 0.0,
                 runtime: str | None = None, scales: Sequence[float] | None = None,
                 views: int | str | None = DEFAULT_VIEWS, layout_tol: float | None = LAYOUT_TOL):
        # runtime: who runs the backbone (torch | onnxruntime | openvino; None: fastest installed on CPU, torch on CUDA)
        self.backbone = _bb.get_backbone(backbone, device=device, weights=weights, runtime=runtime)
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
        #: Scale factors of the support learned as extra views (each rotation at each scale; 1 is the image as
        #: given): a copy at 0.75 covers queries seen from farther away than the support.
        self.scales = normalise_scales(scales)
        #: Support views searched densely per frame, ranked by anyokp.view_select (None or "all": every view, the
        #: full search); prototypes with at most this many views are always searched whole.
        self.views = parse_views(views)
        #: The grouping's layout check against merged duplicates (anyokp.grouping.layout_consistent_split): a point's
        #: miss allowed, relative to the view's keypoint radius (default LAYOUT_TOL = 0.4, tuned); None turns it off.
        self.layout_tol = None if layout_tol is None else float(layout_tol)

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
        z, o, lb, _ = self._features(rgb, timings)
        return z, o, lb

    def _features(self, rgb: np.ndarray, timings: dict | None = None, with_coarse: bool = False
                  ) -> tuple[torch.Tensor, torch.Tensor, Letterbox, torch.Tensor | None]:
        """`features`, and with_coarse: the backbone's coarse map behind its `coarse_channels` (or None)."""
        t0 = time.perf_counter()
        rgb = to_rgb_uint8(rgb)
        lb = Letterbox(rgb.shape[1], rgb.shape[0], self.backbone.input_size, self.backbone.grid)
        x = torch.from_numpy(lb.image(rgb)).to(self.device).permute(2, 0, 1)[None].float().div_(255.0)
        tl = _sync_time(self.device)
        coarse = None
        with torch.inference_mode():
            if with_coarse and self.backbone.coarse_channels is not None:
                z, coarse = self.backbone.extract(x, with_coarse=True)
                z, coarse = z[0].float(), None if coarse is None else coarse[0]
            else:
                z = self.backbone.extract(x)[0].float()
            t1 = _sync_time(self.device)
            if self.objectness:
                z, o = objectness_attention(z, self.alpha)
            else:
                o = objectness_map(z)
        if timings is not None:
            timings["letterbox"] = tl - t0
            timings["backbone"] = t1 - tl
            timings["objectness"] = _sync_time(self.device) - t1
        return z, o, lb, coarse

    # -- learning -----------------------------------------------------------------------------------------
    def learn(self, support_rgb: np.ndarray, keypoints: np.ndarray | Sequence, names: Sequence[str] | None = None,
              mask: np.ndarray | None = None) -> Prototypes:
        """Keypoint prototypes (each keypoint and its 4 neighbours) and edge prototypes from one support image,
        in each support view (the image as given and its in-plane rotations `self.rotations`)."""
        rgb = to_rgb_uint8(support_rgb, "support image")
        kps = _check_keypoints(keypoints, rgb.shape[1], rgb.shape[0])
        return self.learn_views([SupportView(rgb, kps, _check_names(names, len(kps)), mask)])

    def learn_views(self, views: Sequence[SupportView]) -> Prototypes:
        """Prototypes from several support images of one object, keypoints matched by name (a keypoint hidden in a
        view is absent there: no prototype, no edge from that view), each view also turned by `self.rotations`."""
        if not views:
            raise AnyOKPError("no support view given: give at least one image with its keypoints")
        return self._build(list(views), None)

    def add_views(self, protos: Prototypes, views: Sequence[SupportView]) -> Prototypes:
        """`protos` extended by more support views (and their rotations); new keypoint names become new identities."""
        self.check_compatible(protos)
        if not views:
            raise AnyOKPError("no support view to add: give at least one image with its keypoints")
        return self._build(list(views), protos)

    def _build(self, views: list[SupportView], base: Prototypes | None) -> Prototypes:
        names = union_names(views, base.names if base is not None else ())
        K = len(names)
        recs = _records_of(base, K) if base is not None else []
        n_src = 1 + max((r["meta"]["source"] for r in recs), default=-1)
        for i, view in enumerate(views):
            recs += self._view_records(view, names, n_src + i, first=not recs)
        n_src += len(views)
        if sum(r["present"].any() for r in recs if _as_taken(r["meta"])) == 0:
            raise AnyOKPError("no keypoint in any support view: click at least 2 keypoints")
        # the edge graph: every pair that lies on the object in some real view (the union over views)
        edges = set() if base is None else {tuple(e) for e in base.edges.tolist()}
        for r in recs:
            if r.get("allowed") is not None and _as_taken(r["meta"]):
                edges |= r["allowed"]
        edges = sorted(edges)
        e = torch.as_tensor(edges, dtype=torch.long).reshape(-1, 2)
        with torch.inference_mode():
            eprot = [self._edge_prototypes(r, edges, e, base) for r in recs]
        present = np.stack([r["present"] for r in recs])
        if (present.sum(axis=0) == 0).any():
            k = int(np.flatnonzero(present.sum(axis=0) == 0)[0])
            raise AnyOKPError(f"keypoint '{names[k]}' has no prototype in any view (outside every image): remove it")

        def stack(key: str) -> torch.Tensor:
            return torch.stack([r[key].to(self.device) for r in recs]).contiguous()

        first = recs[0]["meta"]
        kps0 = np.array([[np.nan, np.nan] if p is None else p for p in first["keypoints"]], np.float64)
        poses = [r["meta"].get("T_object_camera") for r in recs]
        meta = {"mask": bool((base is not None and base.meta.get("mask")) or any(v.mask is not None for v in views)),
                "rotations": [r["meta"]["rotation"] for r in recs],
                **({"scales": [r["meta"].get("scale", 1.0) for r in recs]}
                   if any(r["meta"].get("scale", 1.0) != 1.0 for r in recs) else {}),
                "views": [{k: v for k, v in r["meta"].items() if k != "T_object_camera"} for r in recs],
                "n_real_views": n_src}
        if any(p is not None for p in poses):
            meta["view_poses"] = poses
        return Prototypes(
            names=names, keypoints=kps0, support_size=tuple(first["size"]), settings=self.settings(),
            support_features=stack("z"), support_sq_norms=stack("sq"), prototype_index=stack("pidx"),
            keypoint_prototypes=stack("vecs"), edges=e.to(self.device), edge_prototypes=torch.stack(eprot).contiguous(),
            support_boxes=stack("box"), meta=meta)

    def _view_records(self, view: SupportView, names: list[str], source: int, first: bool) -> list[dict]:
        """One real view learned as it is, turned by each of `self.rotations` and scaled by each of `self.scales`,
        keypoints laid out by `names`."""
        rgb = to_rgb_uint8(view.rgb, "support image")
        H, W = rgb.shape[:2]
        dup = sorted({n for n in view.names if view.names.count(n) > 1})
        if dup:
            raise AnyOKPError(f"duplicate keypoint name '{dup[0]}' in support view {source}: every keypoint needs its own name")
        local = _check_keypoints(view.keypoints, W, H, at_least=1) if len(view.keypoints) else np.zeros((0, 2))
        K = len(names)
        kps = np.zeros((K, 2))
        present = np.zeros(K, bool)
        for n, uv in zip(view.names, local):
            kps[names.index(n)], present[names.index(n)] = uv, True
        mask = view.mask
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape[:2] != (H, W):
                raise AnyOKPError(f"mask is {mask.shape[1]}x{mask.shape[0]} but the support image is {W}x{H}: use a mask of the image's size")
            mask = (mask[..., 0] if mask.ndim == 3 else mask) > 0
        centre_kps = kps[present] if present.any() else kps
        spots = view.unlabelled
        recs = []
        for a, sc in [(a, sc) for a in self.rotations for sc in self.scales]:
            out, uv, m, inside = rotate_support(rgb, np.vstack([kps, spots]), mask, a,
                                                centre=rotation_centre(centre_kps, mask), scale=sc)
            uv, inside, uv_spots = uv[:K], inside[:K], uv[K:][inside[K:]]
            # every view, the first too, is searched only around the object: BPP cost grows with the object's area
            # (sim tuning seed 101: same grouped R/P as searching view 0 whole; bench/perception_speed.py)
            rec = self._learn_view(out, uv, m, inside & present, crop=True, unlabelled=uv_spots)
            rec["meta"] = {"source": source, "rotation": float(a), **({"scale": float(sc)} if sc != 1.0 else {}),
                           "size": [W, H],
                           "keypoints": [uv[k].tolist() if rec["present"][k] else None for k in range(K)],
                           "T_object_camera": None if view.T_object_camera is None else view.T_object_camera.tolist()}
            idx = np.flatnonzero(rec["present"])
            rec["allowed"] = {(int(idx[a_]), int(idx[b_])) for a_, b_ in foreground_edges(rec["gxy"][idx], rec["fg"])}
            recs.append(rec)
        return recs

    def _edge_prototypes(self, rec: dict, edges: list[tuple[int, int]], e: torch.Tensor, base: Prototypes | None
                         ) -> torch.Tensor:
        """(E, N_SEG, D) segment descriptors of one view record; zero where the view lacks an end or the edge is
        off the object in it (kept from `base` for its own views, whose keypoint grid positions may be unknown)."""
        D, G = rec["z"].shape[0], rec["z"].shape[-1]
        out = torch.zeros((len(edges), self.n_seg, D), device=self.device)
        if "base_view" in rec and base is not None:
            old = {tuple(x): i for i, x in enumerate(base.edges.tolist())}
            for i, ed in enumerate(edges):
                if ed in old:
                    out[i] = base.edge_prototypes[rec["base_view"], old[ed]].to(self.device)
        gxy, pres = rec["gxy"], rec["present"]
        if gxy is None or not len(edges):
            return out
        allowed = rec.get("allowed")
        want = [i for i, (k, l) in enumerate(edges) if pres[k] and pres[l] and (allowed is None or (k, l) in allowed)
                and not (out[i] != 0).any()]
        if want:
            g = torch.as_tensor(np.nan_to_num(gxy), dtype=torch.float32, device=self.device)
            sel = e[want].to(self.device)
            out[want] = edge_descriptors(rec["z"].to(self.device), g[sel[:, 0]], g[sel[:, 1]], self.n_seg)
        return out

    def _learn_view(self, rgb: np.ndarray, kps: np.ndarray, mask: np.ndarray | None, inside: np.ndarray,
                    crop: bool = False, unlabelled: np.ndarray | None = None) -> dict:
        """Features, prototype indices and vectors of one support view (keypoints outside it get none); a
        cropped view is searched only around the object (its background repeats the first view's); the cells
        around its `unlabelled` spots are kept out of the search (`exclude_spots`)."""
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
        if unlabelled is not None and len(unlabelled):
            sq = exclude_spots(sq, lb.to_grid(unlabelled), pidx)
        if mask is not None:
            fg = lb.mask(mask)
        elif self.objectness:
            fg = (o > 0).cpu().numpy()
        else:
            fg = None
        box = search_box(pidx, fg, G, self.binning) if crop else (0, G, 0, G)
        return {"z": z.contiguous(), "sq": sq, "pidx": pidx, "vecs": vecs.reshape(len(kps), pidx.shape[1], -1),
                "gxy": gxy, "fg": fg, "present": (pidx >= 0).any(dim=1).cpu().numpy(),
                "box": torch.tensor(box, dtype=torch.long, device=self.device)}

    # -- detection ----------------------------------------------------------------------------------------
    def detect(self, query_rgb: np.ndarray, protos: Prototypes, prior_views: Sequence[int] | None = None) -> Detection:
        """Candidates by best-prototype pairs + NMS, then edge-based grouping into instances (query pixels).
        `prior_views` (e.g. the views that held a track's keypoints): searched instead of ranking, at most `views`."""
        self.check_compatible(protos)
        t0 = time.perf_counter()
        rgb = to_rgb_uint8(query_rgb, "query image")
        H, W = rgb.shape[:2]
        protos = protos if protos.support_features.device == self.device else protos.to(self.device)
        timings: dict[str, float] = {}
        # the coarse map lets the CPU search take the upsampled channels' Gram at their own resolution
        use_coarse = self.fast and self.binning and self.device.type == "cpu"
        z, o, lb, coarse = self._features(rgb, timings, with_coarse=use_coarse)
        t1 = _sync_time(self.device)
        with torch.inference_mode():
            keep = cells = None  # the views searched (None: all) and the query cells (None: all)
            if self.views is not None and protos.n_views > self.views:
                with few_threads(self.device):
                    if prior_views is not None and len(prior_views):
                        keep = sorted(int(v) for v in prior_views[:self.views])
                        cells = search_cells(z, o, protos, self.nms_radius)
                    else:
                        keep, cells = select(z, o, protos, self.views, self.nms_radius)
            # the padding's cells hold no keypoint: not searched (a 4:3 frame's are a quarter of the map)
            img = None if SEARCH_PADDING else lb.image_cells()
            if img is not None:
                img = img.to(z.device)
                cells = img if cells is None else cells & img
            t1s = _sync_time(self.device)
            timings["select"] = t1s - t1
            if self.fast:
                qc = None if coarse is None else (coarse, self.backbone.coarse_channels)
                idx, sim = best_prototypes(protos.support_features, z, self.binning, protos.support_sq_norms,
                                           protos.support_boxes, query_coarse=qc, views=keep, cells=cells)
            else:
                idx, sim = best_prototypes_reference(protos.support_features, z, self.binning, protos.support_boxes,
                                                     protos.support_sq_norms, views=keep)
                if cells is not None:
                    idx, sim = torch.where(cells, idx, 0), torch.where(cells, sim, -torch.inf)
            t2 = _sync_time(self.device)
            timings["bpp"] = t2 - t1s
            with few_threads(self.device):
                cands = candidate_keypoints(idx, sim, protos.proto_identity(), protos.n_kp, z.shape[-1], self.tau_kp,
                                            self.nms_radius)
                t3 = _sync_time(self.device)
                timings["nms"] = t3 - t2
                if keep is not None:  # what the unsearched views would have matched better: another identity's
                    cands = cands[own_identity(z, cands, protos)]
                    t = _sync_time(self.device)
                    timings["recheck"], t3 = t - t3, t
                cand_views = _candidate_views(idx, cands, z.shape[-1])
                pairs, phi = self._candidate_edges(z, cands, protos, keep)
        t4 = time.perf_counter()
        timings["edges"] = t4 - t3
        cands_np = cands.cpu().numpy().astype(np.float64)
        ident = cands_np[:, 0].astype(int)
        # the paper's max(2, N-1) up to 4, of the keypoints one view can show (views of several sides show fewer)
        mk = self.min_keypoints if self.min_keypoints is not None else default_min_keypoints(protos.max_covisible())
        layouts = None if self.layout_tol is None else view_layouts(protos.prototype_index.cpu().numpy(), z.shape[-1])
        groups = group_candidates(ident, cands_np[:, 3], pairs, phi, self.edge_threshold(protos.n_views), mk,
                                  protos.covisibility(), xy=cands_np[:, 1:3], layouts=layouts,
                                  layout_tol=self.layout_tol)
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
        timings["grouping"] = time.perf_counter() - t4
        timings["total"] = time.perf_counter() - t0
        return Detection(instances=instances, candidates=out_c, width=W, height=H, names=list(protos.names),
                         backbone=self.backbone.name, timings=timings, objectness=o.cpu().numpy(), views=keep,
                         candidate_views=cand_views)

    def _candidate_edges(self, z: torch.Tensor, cands: torch.Tensor, protos: Prototypes,
                         views: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """All candidate pairs whose identities have an edge prototype, with their eq. 8 similarity (the best over
        the support views, or over `views` when given)."""
        ident = cands[:, 0].long()
        M, K = len(ident), protos.n_kp
        edge_of = torch.full((K, K), -1, dtype=torch.long, device=z.device)  # identity pair -> edge index
        if len(protos.edges):
            ed = protos.edges.to(z.device)
            edge_of[ed[:, 0], ed[:, 1]] = torch.arange(len(ed), device=z.device)
        # every ordered candidate pair in one go; (a, b) keeps the edge's (k, l) order, a before b as before
        e = edge_of[ident[:, None], ident[None, :]].reshape(-1) if M else ident.new_zeros(0)
        keep = torch.nonzero(e >= 0).flatten()
        if not len(keep):
            return np.zeros((0, 2), int), np.zeros(0)
        e = e[keep]
        order = torch.argsort(e * M * M + keep, stable=True)  # grouped by edge, as the per-edge loop produced them
        keep, e = keep[order], e[order]
        a, b = keep // M, keep % M
        xy = cands[:, 1:3]
        desc = edge_descriptors(z, xy[a], xy[b], self.n_seg)
        # the best support view per pair: an instance turned like one view matches that view's edges
        eps = protos.edge_prototypes if views is None else protos.edge_prototypes[torch.as_tensor(views, device=z.device)]
        phi = torch.stack([edge_similarity(desc, ep[e]) for ep in eps]).amax(dim=0)
        return torch.stack([a, b], 1).cpu().numpy(), phi.cpu().numpy().astype(np.float64)


#: Background kept around the object in a support view's searched crop, as a fraction of the object's extent.
#: 0.125 searched a third fewer cells (5-view BPP -18 %) with the same sim tuning-seed and photo instances, but
#: lost 2 more drill picks of 35 in bench/pick_success.py (a false instance, targets lost while servoing): not kept.
SEARCH_MARGIN = 0.25


def search_box(pidx: torch.Tensor, fg: np.ndarray | None, grid: int, binning: bool, margin: float = SEARCH_MARGIN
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


def _candidate_views(idx: torch.Tensor, cands: torch.Tensor, grid: int) -> np.ndarray:
    """(M,) the support view (index among all views) of each candidate's best prototype, read at the cell nearest it."""
    if not len(cands):
        return np.zeros(0, int)
    x, y = candidate_cells(cands, grid)
    return (idx[y * grid + x] // (grid * grid)).cpu().numpy()


#: True: the dense search also runs at the letterbox padding's query cells (as before 2026-12-24; the stream bench's
#: "/pad" rows). False: only at the cells holding image pixels (`Letterbox.image_cells`), as one band of rows.
SEARCH_PADDING = False

#: torch threads for detect()'s stages of small ops on the CPU (ranking, NMS, recheck, edges); None: leave as set.
#: Tuning seed 101, 2 shared cores: ranking 452 -> 239 ms and recheck 250 -> 130 ms with 1 thread instead of 2
#: (the threads waited on each other more than they shared work); the dense search keeps every thread.
SMALL_OP_THREADS: int | None = 1
_THREADS_LOCK = threading.Lock()
_THREADS_HELD = [0, 0]  # (stages inside few_threads now, the thread count to restore when the last one leaves)


@contextlib.contextmanager
def few_threads(device: torch.device | None = None):
    """torch on SMALL_OP_THREADS threads inside (CPU only; nested and concurrent uses restore the count once)."""
    n = SMALL_OP_THREADS
    if n is None or (device is not None and device.type != "cpu"):
        yield
        return
    with _THREADS_LOCK:
        if _THREADS_HELD[0] == 0:
            _THREADS_HELD[1] = torch.get_num_threads()
            torch.set_num_threads(max(1, min(int(n), _THREADS_HELD[1])))
        _THREADS_HELD[0] += 1
    try:
        yield
    finally:
        with _THREADS_LOCK:
            _THREADS_HELD[0] -= 1
            if _THREADS_HELD[0] == 0:
                torch.set_num_threads(_THREADS_HELD[1])


def _sync_time(device: torch.device) -> float:
    """perf_counter after the device's queued work is done (CUDA runs asynchronously)."""
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter()


def _as_taken(meta: dict) -> bool:
    """Whether a view record is a support image as taken (not one of its turned or scaled copies)."""
    return meta["rotation"] == 0.0 and meta.get("scale", 1.0) == 1.0


def _records_of(protos: Prototypes, K: int) -> list[dict]:
    """The views of existing prototypes as learn-time records, keypoint axis padded to K identities."""
    recs = []
    V, K0 = protos.n_views, protos.n_kp
    views_meta = protos.meta.get("views")
    poses = protos.meta.get("view_poses") or [None] * V
    for v in range(V):
        pidx = torch.full((K, protos.prototype_index.shape[2]), -1, dtype=torch.long)
        pidx[:K0] = protos.prototype_index[v].cpu()
        vecs = torch.zeros((K, *protos.keypoint_prototypes.shape[2:]))
        vecs[:K0] = protos.keypoint_prototypes[v].cpu()
        if views_meta is not None:
            m = dict(views_meta[v])
            m["keypoints"] = list(m["keypoints"]) + [None] * (K - K0)
        else:  # files before real views: view 0 as clicked, the others its rotations (grid positions unknown)
            kp0 = [None if np.isnan(p).any() else p.tolist() for p in np.asarray(protos.keypoints, float)]
            m = {"source": 0, "rotation": protos.rotations[v], "size": list(protos.support_size),
                 "keypoints": (kp0 if v == 0 else [None] * K0) + [None] * (K - K0)}
        m["T_object_camera"] = poses[v]
        gxy = None
        if v == 0 or views_meta is not None:
            W, H = m["size"]
            G = protos.support_features.shape[-1]
            lb = Letterbox(W, H, _input_size(protos), G)
            uv = np.array([[np.nan, np.nan] if p is None else p for p in m["keypoints"]], np.float64)
            gxy = lb.to_grid(uv)
        recs.append({"z": protos.support_features[v], "sq": protos.support_sq_norms[v], "pidx": pidx, "vecs": vecs,
                     "box": protos.support_boxes[v], "gxy": gxy, "present": (pidx >= 0).any(dim=1).numpy(),
                     "allowed": None, "meta": m, "base_view": v})
    return recs


def _input_size(protos: Prototypes) -> int:
    """The backbone input size the prototypes were learned at (from their stored backbone settings)."""
    bb = protos.settings.get("backbone", {})
    if "input_size" not in bb:
        raise AnyOKPError("these prototypes do not record their input size: learn them again to add views")
    return int(bb["input_size"])


def _check_keypoints(keypoints, width: int, height: int, at_least: int = 2) -> np.ndarray:
    try:
        kps = np.asarray(keypoints, dtype=np.float64)
    except (TypeError, ValueError):
        raise AnyOKPError("keypoints must be a list of [u, v] pixel pairs") from None
    if kps.ndim != 2 or kps.shape[1] != 2:
        raise AnyOKPError(f"keypoints have shape {kps.shape}: expected (K, 2) rows of [u, v] pixels")
    if len(kps) < at_least:
        raise AnyOKPError(f"{len(kps)} keypoint given: click at least {at_least} keypoints on the support object")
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


def exclude_spots(sq: torch.Tensor, grid_xy: np.ndarray, pidx: torch.Tensor) -> torch.Tensor:
    """A view's (G, G) squared norms with the 3x3 cells around each spot (grid coordinates) set to
    EXCLUDED_SQ_NORM, except the view's own prototype cells (`pidx`, (K, P) flat indices, -1 for none)."""
    G = sq.shape[-1]
    dy, dx = (a.reshape(1, -1) for a in np.meshgrid(np.arange(-1, 2), np.arange(-1, 2), indexing="ij"))
    ys = (np.floor(grid_xy[:, 1:2]).astype(int) + dy).reshape(-1)
    xs = (np.floor(grid_xy[:, 0:1]).astype(int) + dx).reshape(-1)
    ok = (ys >= 0) & (ys < G) & (xs >= 0) & (xs < G)
    cells = np.setdiff1d(ys[ok] * G + xs[ok], pidx[pidx >= 0].cpu().numpy())
    out = sq.clone().reshape(-1)
    out[torch.as_tensor(cells, dtype=torch.long, device=out.device)] = EXCLUDED_SQ_NORM
    return out.reshape(sq.shape)
