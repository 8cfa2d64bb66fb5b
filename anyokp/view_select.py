"""View selection: rank a frame's support views cheaply, so the dense best-prototype search runs on the few it needs.

Each support view's keypoint prototypes are held as one binned vector per keypoint (at its pixel), each of its 17
parts projected to RANK_DIM channels (a PCA of the prototypes). Per frame, the foreground query cells (every
STRIDE-th) are compared with all of them in one matmul; per keypoint identity the
strongest responses (local maxima over the query grid, one per object region) each vote for the views that
matched them best. The views with the most votes are searched densely (`AnyOKP.detect`, `views=`); the others
are skipped. A retrieval step in the spirit of FoundPose / CNOS template retrieval, over features the frame has
already computed, so its cost (a few ms) does not grow with the backbone.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .prototypes import binned_vectors

#: Default number of support views searched densely per frame (`AnyOKP(views=...)`; None or "all": every view).
#: Chosen from bench/view_selection.py's ranking recall on the tuning seed (docs/benchmarks.md).
DEFAULT_VIEWS = 8
#: Response peaks kept per keypoint identity (instances in a frame, plus look-alikes).
PEAKS_PER_KEYPOINT = 8
#: Views each peak votes for (its best few: a turned or scaled copy next to the best matches as well).
VOTES_PER_PEAK = 2
#: A peak votes only when its response is within this of its identity's strongest one (weak peaks are background).
PEAK_MARGIN = 0.25


#: The query grid is read every STRIDE cells for ranking (a 32 x 32 grid of the 64 x 64 map: a quarter of the cost).
STRIDE = 2


#: Channels kept per binned part for ranking (a PCA of the prototypes' features): 17 x 32 instead of 17 x D.
RANK_DIM = 32


class ViewIndex:
    """The support views' binned keypoint vectors, projected to RANK_DIM channels per part and normalised, for
    ranking: (17 d, V*K), a bias of -2 for the absent ones, and the projection (D, d)."""

    def __init__(self, keypoint_prototypes: torch.Tensor, prototype_index: torch.Tensor, feature_dim: int):
        V, K, _, DB = keypoint_prototypes.shape
        D = feature_dim
        parts = DB // D
        present = (prototype_index[:, :, 0] >= 0).reshape(-1)
        x = keypoint_prototypes.float().reshape(-1, parts, D)
        sample = x[(prototype_index >= 0).reshape(-1)].reshape(-1, D)  # every part of every existing prototype
        d = min(RANK_DIM, D)
        _, _, vt = torch.linalg.svd(sample - sample.mean(0), full_matrices=False)
        self.projection = vt[:d].T.contiguous()  # (D, d)
        vec = x.view(V, K, 5, parts, D)[:, :, 0] @ self.projection  # the keypoint pixel's own binned vector
        self.vectors_t = F.normalize(vec.reshape(V * K, parts * d), dim=1).T.contiguous()
        self.bias = torch.where(present, 0.0, -2.0).to(self.vectors_t.dtype)[None]
        self.n_views, self.n_kp, self.binned = V, K, parts > 1


def view_index(protos) -> ViewIndex:
    """The ViewIndex of a Prototypes, built once and kept on it."""
    idx = protos.__dict__.get("_view_index")
    if idx is None or idx.n_views != protos.n_views:
        D = protos.support_features.shape[1]
        idx = ViewIndex(protos.keypoint_prototypes, protos.prototype_index, D)
        protos.__dict__["_view_index"] = idx
    return idx


def view_votes(z: torch.Tensor, objectness: torch.Tensor | None, protos, nms_radius: int = 3) -> np.ndarray:
    """(V,) float vote of each support view for this frame's features z (D, G, G): the summed responses of the
    keypoint peaks that matched it among their best VOTES_PER_PEAK views."""
    idx = view_index(protos)
    V, K = idx.n_views, idx.n_kp
    D, G, _ = z.shape
    g = -(-G // STRIDE)
    fg = None if objectness is None else (objectness[::STRIDE, ::STRIDE].reshape(-1) > 0)
    cells = torch.nonzero(fg).flatten() if fg is not None and int(fg.sum()) >= 16 else torch.arange(g * g)
    zp = (idx.projection.T @ z.reshape(D, -1)).view(-1, G, G)  # (d, G, G)
    ys, xs = (cells // g) * STRIDE, (cells % g) * STRIDE
    q = binned_vectors(zp, ys, xs) if idx.binned else zp[:, ys, xs].T
    s = torch.addmm(idx.bias, F.normalize(q, dim=1), idx.vectors_t).view(len(cells), V, K)
    best = s.amax(dim=1)  # (n, K): each cell's best response per identity
    full = torch.full((K, g * g), -2.0)
    full[:, cells] = best.T
    r = max(1, -(-nms_radius // STRIDE))
    pooled = F.max_pool2d(full.view(K, 1, g, g), 2 * r + 1, stride=1, padding=r).view(K, -1)
    peak = (full == pooled) & (full > -1.5) & (full >= full.amax(dim=1, keepdim=True) - PEAK_MARGIN)
    pos_of = torch.full((g * g,), -1, dtype=torch.long)
    pos_of[cells] = torch.arange(len(cells))
    kk, pp = torch.nonzero(peak, as_tuple=True)
    votes = torch.zeros(V, dtype=torch.float64)
    if not len(kk):
        return votes.numpy()
    # at most PEAKS_PER_KEYPOINT strongest peaks per identity
    val = full[kk, pp]
    order = torch.argsort(kk.double() * 4.0 - val.double())  # by identity, strongest first
    kk, pp, val = kk[order], pp[order], val[order]
    kn = kk.numpy()
    rank = torch.from_numpy(np.arange(len(kn)) - np.searchsorted(kn, kn))  # rank within the identity
    keep = rank < PEAKS_PER_KEYPOINT
    kk, pp = kk[keep], pp[keep]
    rows = s[pos_of[pp], :, kk]  # (P, V)
    tv, ti = rows.topk(min(VOTES_PER_PEAK, V), dim=1)
    votes.index_add_(0, ti.reshape(-1), tv.reshape(-1).double().clamp_min(0))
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
