"""View selection: rank a frame's support views cheaply, so the dense best-prototype search runs on the few it needs.

Each support view's keypoint prototypes are held as one plain D-vector per keypoint (the feature at its pixel).
Per frame, every foreground query pixel is compared with all of them in one matmul; per keypoint identity the
strongest responses (local maxima over the query grid, one per object region) each vote for the views that
matched them best. The views with the most votes are searched densely (`AnyOKP.detect`, `views=`); the others
are skipped. A retrieval step in the spirit of FoundPose / CNOS template retrieval, over features the frame has
already computed, so its cost (a few ms) does not grow with the backbone.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

#: Default number of support views searched densely per frame (`AnyOKP(views=...)`; None or "all": every view).
#: Chosen from bench/view_selection.py's ranking recall on the tuning seed (docs/benchmarks.md).
DEFAULT_VIEWS = 8
#: Response peaks kept per keypoint identity (instances in a frame, plus look-alikes).
PEAKS_PER_KEYPOINT = 8
#: Views each peak votes for (its best few: a turned or scaled copy next to the best matches as well).
VOTES_PER_PEAK = 2
#: A peak votes only when its response is within this of its identity's strongest one (weak peaks are background).
PEAK_MARGIN = 0.25


class ViewIndex:
    """The support views' keypoint vectors, normalised, for ranking: (V*K, D) and which of them exist."""

    def __init__(self, keypoint_prototypes: torch.Tensor, prototype_index: torch.Tensor, feature_dim: int):
        V, K = prototype_index.shape[:2]
        vec = keypoint_prototypes[:, :, 0, :feature_dim].float()  # the keypoint pixel's own plain feature
        self.present = (prototype_index[:, :, 0] >= 0)  # (V, K)
        self.vectors = F.normalize(vec.reshape(V * K, feature_dim), dim=1)
        self.n_views, self.n_kp = V, K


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
    D, G, _ = z.shape
    V, K = idx.n_views, idx.n_kp
    q = F.normalize(z.reshape(D, -1).T, dim=1)  # (G*G, D)
    fg = None if objectness is None else (objectness.reshape(-1) > 0)
    if fg is not None and int(fg.sum()) >= 16:
        cells = torch.nonzero(fg).flatten()
    else:
        cells = torch.arange(G * G, device=z.device)
    s = (q[cells] @ idx.vectors.T).reshape(len(cells), V, K)
    s = s.masked_fill(~idx.present[None].to(s.device), -2.0)
    best, _ = s.max(dim=1)  # (n, K): each pixel's best response per identity
    full = torch.full((K, G * G), -2.0, device=z.device)
    full[:, cells] = best.T
    full = full.view(K, 1, G, G)
    peak = (full == F.max_pool2d(full, 2 * nms_radius + 1, stride=1, padding=nms_radius)) & (full > -1.5)
    votes = torch.zeros(V, dtype=torch.float64)
    flat = full.view(K, -1)
    top = flat.max(dim=1).values
    pos_of = torch.full((G * G,), -1, dtype=torch.long)
    pos_of[cells.cpu()] = torch.arange(len(cells))
    for k in range(K):
        pk = torch.nonzero(peak[k, 0].reshape(-1)).flatten()
        if not len(pk):
            continue
        val = flat[k, pk]
        order = torch.argsort(val, descending=True)[:PEAKS_PER_KEYPOINT]
        pk, val = pk[order], val[order]
        keep = val >= top[k] - PEAK_MARGIN
        pk, val = pk[keep], val[keep]
        if not len(pk):
            continue
        rows = s[pos_of[pk.cpu()].to(s.device), :, k]  # (P, V)
        m = min(VOTES_PER_PEAK, V)
        tv, ti = rows.topk(m, dim=1)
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
