"""View selection: rank a frame's support views cheaply, so the dense best-prototype search runs on the few it needs.

Two steps over the features the frame has already computed. First, each support view's keypoint vector (the binned
vector at the keypoint pixel, its 17 parts projected to RANK_DIM channels by a PCA of the prototypes) is compared
with every foreground query cell in one matmul; per keypoint identity the strongest local maxima of the best
response (one per object region) are kept. Second, at those few cells the exact binned vector is compared with
every prototype of every view (the keypoint pixel and its 4 neighbours, as the search does): each peak votes for
the view of its best prototype, with its similarity. The views with the most votes are searched densely
(`AnyOKP.detect`, `views=`). A retrieval step in the spirit of FoundPose / CNOS template retrieval.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .prototypes import binned_vectors

#: Default number of support views searched densely per frame (`AnyOKP(views=...)`; None or "all": every view).
#: Chosen from bench/view_selection.py's ranking recall and scores on the tuning seed (docs/benchmarks.md).
DEFAULT_VIEWS = 8
#: Response peaks kept per keypoint identity (instances in a frame, plus look-alikes).
PEAKS_PER_KEYPOINT = 4
#: Views each peak votes for (its best; on the tuning seed a second vote lowered the recall at 8 views).
VOTES_PER_PEAK = 1
#: A peak votes only when its response is within this of its identity's strongest one (weak peaks are background).
PEAK_MARGIN = 0.25
#: Channels kept per binned part for the first step (a PCA of the prototypes' features): 17 x 16 instead of 17 x D (8 to 32 ranked alike on the tuning seed).
RANK_DIM = 16


class ViewIndex:
    """What ranking needs of a Prototypes, built once: the projected keypoint vectors (17 d, V*K) with a bias of -2
    for the absent ones, the projection (D, d), and the inverse norms of all prototype vectors (V*K*5,)."""

    def __init__(self, keypoint_prototypes: torch.Tensor, prototype_index: torch.Tensor, feature_dim: int):
        V, K, P, DB = keypoint_prototypes.shape
        D = feature_dim
        parts = DB // D
        present = (prototype_index[:, :, 0] >= 0).reshape(-1)
        x = keypoint_prototypes.float().reshape(-1, parts, D)
        sample = x[(prototype_index >= 0).reshape(-1)].reshape(-1, D)  # every part of every existing prototype
        d = min(RANK_DIM, D)
        _, _, vt = torch.linalg.svd(sample - sample.mean(0), full_matrices=False)
        self.projection = vt[:d].T.contiguous()  # (D, d)
        vec = x.view(V, K, P, parts, D)[:, :, 0] @ self.projection  # the keypoint pixel's own binned vector
        self.vectors_t = F.normalize(vec.reshape(V * K, parts * d), dim=1).T.contiguous()
        self.bias = torch.where(present, 0.0, -2.0).to(self.vectors_t.dtype)[None]
        norms = keypoint_prototypes.reshape(V * K * P, DB).norm(dim=1)
        self.inv_norms = torch.where(prototype_index.reshape(-1) >= 0, 1.0 / norms.clamp_min(1e-12), 0.0)
        self.n_views, self.n_kp, self.n_proto, self.binned = V, K, P, parts > 1


def view_index(protos) -> ViewIndex:
    """The ViewIndex of a Prototypes, built once and kept on it."""
    idx = protos.__dict__.get("_view_index")
    if idx is None or idx.n_views != protos.n_views:
        D = protos.support_features.shape[1]
        idx = ViewIndex(protos.keypoint_prototypes, protos.prototype_index, D)
        protos.__dict__["_view_index"] = idx
    return idx


def view_votes(z: torch.Tensor, objectness: torch.Tensor | None, protos, nms_radius: int = 3) -> np.ndarray:
    """(V,) float vote of each support view for this frame's features z (D, G, G): the summed exact similarities of
    the keypoint peaks whose best prototype lies in it."""
    idx = view_index(protos)
    V, K = idx.n_views, idx.n_kp
    D, G, _ = z.shape
    fg = None if objectness is None else (objectness.reshape(-1) > 0)
    if fg is not None and int(fg.sum()) >= 16:
        cells = torch.nonzero(fg).flatten()
    else:
        cells = torch.arange(G * G, device=z.device)
    zp = (idx.projection.T @ z.reshape(D, -1)).view(-1, G, G)  # (d, G, G)
    ys, xs = cells // G, cells % G
    q = binned_vectors(zp, ys, xs) if idx.binned else zp[:, ys, xs].T
    s = torch.addmm(idx.bias, F.normalize(q, dim=1), idx.vectors_t).view(len(cells), V, K)
    best = s.amax(dim=1)  # (n, K): each cell's best response per identity
    full = torch.full((K, G * G), -2.0, device=z.device)
    full[:, cells] = best.T
    pooled = F.max_pool2d(full.view(K, 1, G, G), 2 * nms_radius + 1, stride=1, padding=nms_radius).view(K, -1)
    peak = (full == pooled) & (full > -1.5) & (full >= full.amax(dim=1, keepdim=True) - PEAK_MARGIN)
    kk, pp = torch.nonzero(peak, as_tuple=True)
    votes = torch.zeros(V, dtype=torch.float64)
    if not len(kk):
        return votes.numpy()
    val = full[kk, pp]
    order = torch.argsort(kk.double() * 4.0 - val.double())  # by identity, strongest first
    kk, pp = kk[order], pp[order]
    kn = kk.cpu().numpy()
    keep = torch.from_numpy(np.arange(len(kn)) - np.searchsorted(kn, kn) < PEAKS_PER_KEYPOINT).to(kk.device)
    kk, pp = kk[keep], pp[keep]
    # the exact binned cosine of each peak cell with every prototype of its identity, in every view
    qb = binned_vectors(z, pp // G, pp % G) if idx.binned else z[:, pp // G, pp % G].T
    qb = F.normalize(qb, dim=1)
    allp = protos.keypoint_prototypes.reshape(V * K * idx.n_proto, -1)
    sim = ((qb @ allp.T) * idx.inv_norms).view(len(kk), V, K, idx.n_proto)
    sim = sim.masked_fill((idx.inv_norms == 0).view(1, V, K, idx.n_proto), -2.0).amax(dim=3)
    sim = sim[torch.arange(len(kk), device=kk.device), :, kk]  # (P, V): each peak against its own identity's prototypes
    tv, ti = sim.topk(min(VOTES_PER_PEAK, V), dim=1)
    votes.index_add_(0, ti.reshape(-1).cpu(), tv.reshape(-1).double().clamp_min(0).cpu())
    return votes.numpy()


def select_views(z: torch.Tensor, objectness: torch.Tensor | None, protos, k: int, nms_radius: int = 3) -> list[int]:
    """The k support views to search densely for this frame, in ascending index (all of them when k >= V)."""
    V = protos.n_views
    if k >= V:
        return list(range(V))
    votes = view_votes(z, objectness, protos, nms_radius)
    order = np.lexsort((np.arange(V), -votes))  # most votes first, ties by index
    return sorted(int(v) for v in order[:k])


def parse_views(text: str | int | None) -> int | None:
    """'all' -> None (every view, the full search); 'K' -> K >= 1; a CLI helper with a one-line error."""
    from .errors import AnyOKPError

    if text is None:
        return None
    if isinstance(text, int) and not isinstance(text, bool):
        n = text
    else:
        t = str(text).strip().lower()
        if t == "all":
            return None
        try:
            n = int(t)
        except ValueError:
            raise AnyOKPError(f"--views '{text}': give 'all' or a number of support views >= 1") from None
    if n < 1:
        raise AnyOKPError(f"--views {n}: give 'all' or a number of support views >= 1")
    return n
