"""View selection: rank a frame's support views cheaply, so the dense best-prototype search runs on the few it needs.

Two steps over the features the frame has already computed. First, each support view's keypoint vector (the binned
vector at the keypoint pixel, its 17 parts projected to RANK_DIM channels by a PCA of the prototypes) is compared
with every foreground query cell in one matmul; per keypoint identity the strongest local maxima of the best
response (one per object region) are kept. Second, at those few cells the exact binned vector is compared with
every prototype of its own identity in every view (the keypoint pixel and its 4 neighbours, as the search does; one
batched matmul over the identities, read from each cell's 9 x 9 window rather than a pooled map): each peak votes for
the view of its best prototype, with its similarity. The k views with the most votes are searched densely
(`AnyOKP.detect`, `views=`), and with them each keypoint identity's own best-voted view (identities best matched in
different views are all searched). A retrieval step in the spirit of FoundPose / CNOS template retrieval. A tracked
stream searches the views that held the last frame's keypoints instead (`TrackPrior`), ranking afresh now and then.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .matching import candidate_cells
from .prototypes import binned_vectors

#: Default number of support views searched densely per frame (`AnyOKP(views=...)`; None or "all": every view).
#: Chosen from bench/view_selection.py's ranking recall and scores on the tuning seed (docs/benchmarks.md).
DEFAULT_VIEWS = 8
#: Response peaks kept per keypoint identity (instances in a frame, plus look-alikes).
PEAKS_PER_KEYPOINT = 4
#: A peak votes only when its response is within this of its identity's strongest one (weak peaks are background).
PEAK_MARGIN = 0.25
#: Channels kept per binned part for the first step (a PCA of the prototypes' features): 17 x 16 instead of 17 x D (8 to 32 ranked alike on the tuning seed).
RANK_DIM = 16
#: Views searched beyond the top k: each keypoint identity's best-voted view not among them (on the tuning seed 8 + at
#: most 4 searched 8.4 views a frame on average and lifted R_KP 0.920 -> 0.923, R_INS same; 12 by votes alone: 0.921).
IDENTITY_EXTRA = 4
#: A selected search's candidate is dropped when some other identity's prototype, in any view, beats its own
#: identity's best by more than this (the full search would not have given it that identity; tuning seed 101: 0.0
#: lost paper-box recall, 0.1 dropped nothing, 0.05 removed the one false paper-box instance, no other change).
FOREIGN_MARGIN = 0.05
#: The dense search runs only at the query cells within this many cells of the ranking's peaks (every identity's
#: local maxima within PEAK_MARGIN of its strongest): a keypoint elsewhere has no strong response of its identity near.
QUERY_RADIUS = 5
#: The query cells are searched alone only for cards of at least this many views (an onboarding's 120-180: held-out
#: set scores unchanged). The sim pick's 32-view card lost recall with them in the tracked stream (watering can,
#: seed 101: R_KP 0.601 -> 0.533, R_INS 0.490 -> 0.417, the views the track kept changed) and searches few views.
PEAK_CELLS_MIN_VIEWS = 64
#: A tracked stream searches the views that held the previous frame's keypoints and ranks afresh every this many frames.
RERANK_EVERY = 5


class ViewIndex:
    """What ranking needs of a Prototypes, built once: per identity, the views' projected keypoint vectors (K, V,
    17 d) with a bias of -2 for the absent ones, the projection (D, d), and the normalised prototypes (K, V*5, D_B),
    zero where absent (`absent` (K, V*5) True there)."""

    def __init__(self, keypoint_prototypes: torch.Tensor, prototype_index: torch.Tensor, feature_dim: int):
        V, K, P, DB = keypoint_prototypes.shape
        D = feature_dim
        parts = DB // D
        present = prototype_index[:, :, 0] >= 0  # (V, K)
        x = keypoint_prototypes.float().reshape(-1, parts, D)
        sample = x[(prototype_index >= 0).reshape(-1)].reshape(-1, D)  # every part of every existing prototype
        d = min(RANK_DIM, D)
        _, _, vt = torch.linalg.svd(sample - sample.mean(0), full_matrices=False)
        self.projection = vt[:d].T.contiguous()  # (D, d)
        vec = x.view(V, K, P, parts, D)[:, :, 0] @ self.projection  # the keypoint pixel's own binned vector
        self.vectors = F.normalize(vec.reshape(V, K, parts * d), dim=2).transpose(0, 1).contiguous()  # (K, V, 17 d)
        self.bias = torch.where(present.T, 0.0, -2.0).to(self.vectors.dtype)  # (K, V)
        exists = (prototype_index >= 0).permute(1, 0, 2).reshape(K, V * P)
        protos = keypoint_prototypes.float().permute(1, 0, 2, 3).reshape(K, V * P, DB)
        self.prototypes = torch.where(exists[..., None], F.normalize(protos, dim=2), 0.0).contiguous()
        self.absent = ~exists
        self.n_views, self.n_kp, self.n_proto, self.binned = V, K, P, parts > 1


def view_index(protos) -> ViewIndex:
    """The ViewIndex of a Prototypes, built once and kept on it."""
    idx = protos.__dict__.get("_view_index")
    if idx is None or idx.n_views != protos.n_views:
        D = protos.support_features.shape[1]
        idx = ViewIndex(protos.keypoint_prototypes, protos.prototype_index, D)
        protos.__dict__["_view_index"] = idx
    return idx


def binned_at(z: torch.Tensor, ys: torch.Tensor, xs: torch.Tensor) -> torch.Tensor:
    """`binned_vectors(z, ys, xs)` (N, 17 D) from one gather of each pixel's 9 x 9 window, without pooling the map."""
    from .enhance import ADJACENT, SPACING

    D, H, W = z.shape
    r = SPACING + 1
    off = torch.arange(-r, r + 1, device=z.device)
    zpad = F.pad(z, (r, r, r, r))
    win = zpad[:, (ys + r)[:, None, None] + off[None, :, None], (xs + r)[:, None, None] + off[None, None, :]]
    side = 2 * r - 1
    pooled = F.avg_pool2d(win.reshape(1, -1, 2 * r + 1, 2 * r + 1), 3, stride=1)[0].view(D, len(ys), side, side)
    parts = [win[:, :, r, r]] + [win[:, :, r + dy, r + dx] for dy, dx in ADJACENT]
    for dy, dx in ADJACENT:  # a pooled part centred outside the map is zero, as binned_vectors pads the pooled map
        inside = ((ys + SPACING * dy >= 0) & (ys + SPACING * dy < H) & (xs + SPACING * dx >= 0)
                  & (xs + SPACING * dx < W)).to(z.dtype)
        parts.append(pooled[:, :, r - 1 + SPACING * dy, r - 1 + SPACING * dx] * inside)
    return torch.stack(parts).permute(2, 0, 1).reshape(len(ys), -1)


def _per_identity(q: torch.Tensor, kk: torch.Tensor, slot: torch.Tensor, weights: torch.Tensor, n_slots: int
                  ) -> torch.Tensor:
    """(N, C): each row of q (N, F) against its own identity kk's columns weights (K, C, F), one batched matmul."""
    K = weights.shape[0]
    qk = q.new_zeros(K, n_slots, q.shape[1])
    qk[kk, slot] = q
    return torch.bmm(qk, weights.transpose(1, 2))[kk, slot]


def _slots(kk: torch.Tensor) -> torch.Tensor:
    """Each row's rank among the rows of its identity (kk sorted)."""
    kn = kk.cpu().numpy()
    return torch.from_numpy(np.arange(len(kn)) - np.searchsorted(kn, kn)).to(kk.device)


def peak_votes(z: torch.Tensor, objectness: torch.Tensor | None, protos, nms_radius: int = 3
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The keypoint peaks of this frame's features z (D, G, G) and their votes: (identity (P,), best view (P,),
    exact similarity to that view's best prototype of the identity (P,)), strongest peak of each identity first."""
    return _peaks(z, objectness, protos, nms_radius)[:3]


def _response(z: torch.Tensor, objectness: torch.Tensor | None, idx: ViewIndex, nms_radius: int
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """The first step: each cell's best projected response per identity (K, G*G) (-2 off the foreground) and its
    peaks (K, G*G) bool (local maxima within PEAK_MARGIN of the identity's strongest)."""
    V, K = idx.n_views, idx.n_kp
    D, G, _ = z.shape
    fg = torch.ones(G * G, dtype=torch.bool, device=z.device) if objectness is None else objectness.reshape(-1) > 0
    if int(fg.sum()) < 16:
        fg = torch.ones_like(fg)
    cells = torch.nonzero(fg).flatten()
    zp = (idx.projection.T @ z.reshape(D, -1)).view(-1, G, G)  # (d, G, G)
    ys, xs = cells // G, cells % G
    q = binned_vectors(zp, ys, xs) if idx.binned else zp[:, ys, xs].T
    s = (F.normalize(q, dim=1) @ idx.vectors.reshape(K * V, -1).T).view(len(cells), K, V) + idx.bias
    full = torch.full((K, G * G), -2.0, device=z.device)
    full[:, cells] = s.amax(dim=2).T  # each cell's best response per identity
    pooled = F.max_pool2d(full.view(K, 1, G, G), 2 * nms_radius + 1, stride=1, padding=nms_radius).view(K, -1)
    return full, (full == pooled) & (full > -1.5) & (full >= full.amax(dim=1, keepdim=True) - PEAK_MARGIN)


def _cell_radius(radius: int | None, n_views: int) -> int:
    """The query-cell radius in use: `radius` when given, else QUERY_RADIUS, or -1 (every cell) for a card of fewer
    than PEAK_CELLS_MIN_VIEWS views."""
    if radius is not None:
        return int(radius)
    return QUERY_RADIUS if n_views >= PEAK_CELLS_MIN_VIEWS else -1


def search_cells(z: torch.Tensor, objectness: torch.Tensor | None, protos, nms_radius: int = 3,
                 radius: int | None = None) -> torch.Tensor | None:
    """The query cells `select` gives the dense search, from the first step alone (for views chosen otherwise, e.g.
    a track's prior views): (G*G,) bool, or None (every cell) with radius < 0, no peak or, by default, a card of
    fewer than PEAK_CELLS_MIN_VIEWS views."""
    r = _cell_radius(radius, protos.n_views)
    if r < 0:
        return None
    _, peak = _response(z, objectness, view_index(protos), nms_radius)
    every = torch.nonzero(peak.any(dim=0)).flatten()
    return peak_cells(every, z.shape[-1], r, z.device) if len(every) else None


def _peaks(z: torch.Tensor, objectness: torch.Tensor | None, protos, nms_radius: int = 3
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`peak_votes` and the flat grid cells of every peak within PEAK_MARGIN (before the PEAKS_PER_KEYPOINT cap)."""
    idx = view_index(protos)
    V, G = idx.n_views, z.shape[-1]
    empty = (np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros(0, int))
    full, peak = _response(z, objectness, idx, nms_radius)
    kk, pp = torch.nonzero(peak, as_tuple=True)
    if not len(kk):
        return empty
    every = torch.unique(pp).cpu().numpy()
    val = full[kk, pp]
    order = torch.argsort(kk.double() * 4.0 - val.double())  # by identity, strongest first
    kk, pp = kk[order], pp[order]
    keep = _slots(kk) < PEAKS_PER_KEYPOINT
    kk, pp = kk[keep], pp[keep]
    slot = _slots(kk)
    # the exact binned cosine of each peak cell with every prototype of its identity, in every view
    qb = binned_at(z, pp // G, pp % G) if idx.binned else z[:, pp // G, pp % G].T
    sim = _per_identity(F.normalize(qb, dim=1), kk, slot, idx.prototypes, PEAKS_PER_KEYPOINT)
    sim = sim.masked_fill(idx.absent[kk], -2.0).view(len(kk), V, idx.n_proto).amax(dim=2)  # (P, V)
    tv, ti = sim.max(dim=1)
    return kk.cpu().numpy(), ti.cpu().numpy(), tv.double().clamp_min(0).cpu().numpy(), every


def own_identity(z: torch.Tensor, cands: torch.Tensor, protos, margin: float | None = None) -> torch.Tensor:
    """(M,) bool: the candidates ((M, 4) rows k, x, y, score; grid cells) whose exact binned vector matches no other
    identity's prototype, in any view, better than its own identity's best by more than `margin` (FOREIGN_MARGIN)."""
    if not len(cands):
        return torch.ones(0, dtype=torch.bool, device=cands.device)
    idx = view_index(protos)
    K, G = idx.n_kp, z.shape[-1]
    x, y = candidate_cells(cands, G)
    q = F.normalize(binned_at(z, y, x) if idx.binned else z[:, y, x].T, dim=1)
    sim = (q @ idx.prototypes.reshape(-1, q.shape[1]).T).view(len(cands), K, -1)
    sim = sim.masked_fill(idx.absent[None], -2.0).amax(dim=2)  # (M, K): each identity's best over every view
    rows, own = torch.arange(len(cands), device=cands.device), cands[:, 0].long()
    mine = sim[rows, own].clone()
    sim[rows, own] = -2.0
    return sim.amax(dim=1) <= mine + (FOREIGN_MARGIN if margin is None else margin)


def view_votes(z: torch.Tensor, objectness: torch.Tensor | None, protos, nms_radius: int = 3) -> np.ndarray:
    """(V,) float vote of each support view for this frame's features z (D, G, G): the summed exact similarities of
    the keypoint peaks whose best prototype lies in it."""
    _, view, sim = peak_votes(z, objectness, protos, nms_radius)
    return np.bincount(view, weights=sim, minlength=protos.n_views).astype(np.float64)


def select_views(z: torch.Tensor, objectness: torch.Tensor | None, protos, k: int, nms_radius: int = 3,
                 extra: int | None = None) -> list[int]:
    """The support views to search densely for this frame, in ascending index (all of them when k >= V): the k most
    voted views, then each keypoint identity's best-voted view not among them (strongest identity first, at most
    `extra`, default IDENTITY_EXTRA, more), so identities best matched in different views are all searched."""
    return select(z, objectness, protos, k, nms_radius, extra)[0]


def select(z: torch.Tensor, objectness: torch.Tensor | None, protos, k: int, nms_radius: int = 3,
           extra: int | None = None, radius: int | None = None) -> tuple[list[int], torch.Tensor | None]:
    """(`select_views`, the query cells to search: (G*G,) bool, the ranking's peaks grown by `radius`, default
    QUERY_RADIUS; None when every view is searched, or with radius < 0 or, by default, a card of fewer than
    PEAK_CELLS_MIN_VIEWS views: every cell)."""
    V = protos.n_views
    if k >= V:
        return list(range(V)), None
    ident, view, sim, cells = _peaks(z, objectness, protos, nms_radius)
    r = _cell_radius(radius, V)
    near = None if r < 0 or not len(cells) else peak_cells(cells, z.shape[-1], r, z.device)
    votes = np.bincount(view, weights=sim, minlength=V)
    chosen = [int(v) for v in np.lexsort((np.arange(V), -votes))[:k]]
    per_id = np.zeros((protos.n_kp, V))
    np.add.at(per_id, (ident, view), sim)
    strength = per_id.max(axis=1)
    firsts = [int(np.argmax(per_id[i])) for i in np.argsort(-strength, kind="stable") if strength[i] > 0]
    extra = [v for v in dict.fromkeys(firsts) if v not in chosen][:IDENTITY_EXTRA if extra is None else extra]
    return sorted(chosen + extra), near


def peak_cells(cells: np.ndarray, grid: int, radius: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(grid*grid,) bool: the cells within `radius` (Chebyshev) of the given flat cells."""
    m = torch.zeros(1, 1, grid, grid, device=device)
    m.view(-1)[torch.as_tensor(cells, dtype=torch.long, device=device)] = 1.0
    return F.max_pool2d(m, 2 * radius + 1, stride=1, padding=radius).view(-1) > 0


def held_views(det) -> list[int]:
    """The support views whose prototypes gave a Detection's grouped keypoints, those holding the most first."""
    if det.candidate_views is None or not len(det.candidates) or not det.instances:
        return []
    held = np.array([(k, u, v) for inst in det.instances for k, (u, v) in inst.keypoints.items()])
    same = (held[:, None, :] == det.candidates[None, :, :3]).all(axis=2)  # (N, M): exact, both from one array
    rows = same.any(axis=1)
    views = np.asarray(det.candidate_views)[same.argmax(axis=1)[rows]]
    count = np.bincount(views, minlength=1)
    return [int(v) for v in np.lexsort((np.arange(len(count)), -count)) if count[v] > 0]


class TrackPrior:
    """The views a tracked stream searches next (`AnyOKP.detect(prior_views=...)`): those that held the previous
    frame's grouped keypoints; None (rank afresh) every RERANK_EVERY frames and whenever none were grouped."""

    def __init__(self, every: int | None = None) -> None:
        self.every = max(1, int(RERANK_EVERY if every is None else every))
        self.frames, self.views = 0, []

    def next(self) -> list[int] | None:
        """The prior views for the next frame, or None to rank them afresh."""
        return None if self.frames % self.every == 0 or not self.views else list(self.views)

    def update(self, det) -> None:
        """Take the views of this frame's detection."""
        self.frames += 1
        self.views = held_views(det)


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
