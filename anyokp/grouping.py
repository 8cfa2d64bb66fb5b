"""Edge-based keypoint grouping (paper III-D): edge descriptors, eq. 8, pruning, sub-graphs -> instances."""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


LAYOUT_TOL = 0.4  # layout check: the worst point's miss / the view's keypoint radius, mapped into the query
LAYOUT_WHOLE_FACTOR = 1.5  # an instance is split only if its whole misses by more than this x tol (parts: tol)
LAYOUT_MAX_POINTS = 14  # larger sub-graphs are not split (2^(n-1) partitions tried)
LAYOUT_MAX_CUT = 1  # the layout check splits a sub-graph only across this many of its edges (a bridge)
LAYOUT_MIN_PART = 3  # a part the layout check splits off is kept with this many keypoints (or min_keypoints if fewer)


def edge_descriptors(z: torch.Tensor, p0: torch.Tensor, p1: torch.Tensor, n_seg: int = 8,
                     samples_per_seg: int = 4) -> torch.Tensor:
    """Mean feature on each of n_seg equal sub-segments of the segments p0 -> p1 (grid coords), (E, n_seg, D).

    z is a (D, H, W) map; points are continuous grid coordinates (cell centres at integer + 0.5); features are
    sampled bilinearly at `samples_per_seg` evenly spaced points inside each sub-segment.
    """
    D, H, W = z.shape
    E = p0.shape[0]
    if E == 0:
        return z.new_zeros((0, n_seg, D))
    n = n_seg * samples_per_seg
    t = (torch.arange(n, device=z.device, dtype=z.dtype) + 0.5) / n
    pts = p0[:, None, :] + (p1 - p0)[:, None, :] * t[None, :, None]  # (E, n, 2) as (x, y)
    grid = torch.stack([pts[..., 0] / W * 2 - 1, pts[..., 1] / H * 2 - 1], dim=-1)
    s = F.grid_sample(z[None], grid[None].to(z.dtype), mode="bilinear", padding_mode="border", align_corners=False)
    return s[0].permute(1, 2, 0).reshape(E, n_seg, samples_per_seg, D).mean(dim=2)


def edge_similarity(desc: torch.Tensor, proto: torch.Tensor) -> torch.Tensor:
    """Eq. 8: mean over segments of the cosine between candidate segment descriptors and their prototype's."""
    return F.cosine_similarity(desc, proto, dim=-1, eps=1e-12).mean(dim=-1)


def prune_edges(ident: np.ndarray, pairs: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """The pruning rule: of two edges sharing a vertex whose other ends have the same identity, drop the lower.

    Equivalently an edge survives only if it is the best edge of each of its two vertices toward the other
    vertex's identity (ties keep the lower edge index). Returns a boolean keep mask over `pairs`.
    """
    P = len(pairs)
    if P == 0:
        return np.zeros(0, bool)
    # both orientations of every edge: (vertex, identity at the other end) -> its best edge
    vert = np.concatenate([pairs[:, 0], pairs[:, 1]])
    other = np.concatenate([ident[pairs[:, 1]], ident[pairs[:, 0]]])
    edge = np.concatenate([np.arange(P), np.arange(P)])
    val = np.concatenate([phi, phi])
    order = np.lexsort((edge, -val, other, vert))  # groups by (vertex, other id), best first, ties by index
    v, o = vert[order], other[order]
    first = np.ones(len(order), bool)
    first[1:] = (v[1:] != v[:-1]) | (o[1:] != o[:-1])
    wins = np.zeros(P, int)
    np.add.at(wins, edge[order][first], 1)
    return wins == 2


def connected_components(n: int, pairs: np.ndarray) -> np.ndarray:
    """Component label of each of n vertices under the undirected edges `pairs` (union-find)."""
    parent = np.arange(n)

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in pairs:
        ra, rb = find(int(a)), find(int(b))
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    return np.array([find(i) for i in range(n)])


@dataclass
class Group:
    """One sub-graph: candidate indices (one per identity) and the surviving edges among them."""

    vertices: list[int]
    pairs: list[tuple[int, int]]
    edge_scores: list[float]


def group_candidates(ident: np.ndarray, score: np.ndarray, pairs: np.ndarray, phi: np.ndarray,
                     tau_e: float, min_keypoints: int, presence: np.ndarray | None = None,
                     xy: np.ndarray | None = None, layouts: np.ndarray | None = None,
                     layout_tol: float | None = None) -> list[Group]:
    """Threshold (tau_E), prune, split into connected sub-graphs, keep one vertex per identity, drop small ones.

    ident/score: (M,) identity and BPP score per candidate; pairs (P, 2) candidate index pairs of different
    identities with edge similarity phi (P,). When a sub-graph holds two candidates of one identity the lower
    scored one is removed and the sub-graph split again, so one wrong bridge cannot merge two instances.
    presence (V, K) bool, the keypoints each support view shows: a sub-graph whose identities appear together in no
    view is split (`view_consistent_split`). xy (M, 2) candidate positions and layouts (V, K, 2) each view's keypoint
    positions (NaN where absent): a sub-graph no view's layout explains within layout_tol is split
    (`layout_consistent_split`) and its parts kept down to LAYOUT_MIN_PART keypoints.
    """
    M = len(ident)
    ok = phi >= tau_e
    pairs, phi = pairs[ok], phi[ok]
    keep = prune_edges(ident, pairs, phi)
    pairs, phi = pairs[keep], phi[keep]
    alive = np.ones(M, bool)
    while True:
        labels = connected_components(M, pairs)
        changed = False
        for lab in np.unique(labels[alive]):
            members = np.flatnonzero((labels == lab) & alive)
            ids = ident[members]
            for k in np.unique(ids):
                dup = members[ids == k]
                if len(dup) > 1:
                    loser = dup[np.argsort(-score[dup], kind="stable")[1:]]
                    alive[loser] = False
                    changed = True
        if not changed:
            break
        live_edge = alive[pairs[:, 0]] & alive[pairs[:, 1]] if len(pairs) else np.zeros(0, bool)
        pairs, phi = pairs[live_edge], phi[live_edge]
    groups = []
    labels = connected_components(M, pairs)
    parts = [np.flatnonzero((labels == lab) & alive) for lab in np.unique(labels[alive])]
    if presence is not None:
        parts = [p for m in parts for p in view_consistent_split(m, ident, score, pairs, presence)]
    need = [min_keypoints] * len(parts)
    if layouts is not None and xy is not None and layout_tol is not None:
        split = [(m, layout_consistent_split(m, ident, score, xy, layouts, layout_tol, presence, pairs)) for m in parts]
        # a sub-graph large enough that splits keeps its parts down to LAYOUT_MIN_PART keypoints
        need = [min(min_keypoints, LAYOUT_MIN_PART) if len(sub) > 1 and len(m) >= min_keypoints else min_keypoints
                for m, sub in split for _ in sub]
        parts = [p for _, sub in split for p in sub]
    for members, n_min in zip(parts, need):
        if len(members) < n_min:
            continue
        inside = (np.isin(pairs[:, 0], members) & np.isin(pairs[:, 1], members)) if len(pairs) else np.zeros(0, bool)
        groups.append(Group(members.tolist(), [tuple(map(int, p)) for p in pairs[inside]], phi[inside].tolist()))
    return groups


def view_consistent_split(members: np.ndarray, ident: np.ndarray, score: np.ndarray, pairs: np.ndarray,
                          presence: np.ndarray) -> list[np.ndarray]:
    """Split a sub-graph until each part's identities co-occur in some support view (presence (V, K) bool).

    Keypoints never seen together (the front and the back of a box) cannot be one instance: keep the members the
    best-covering view shows (most total score), connected; the rest forms its own parts, checked the same way.
    """
    views = np.unique(np.asarray(presence, bool), axis=0)
    out, todo = [], [np.asarray(members, int)]
    while todo:
        m = todo.pop()
        if len(m) == 0:
            continue
        ids = ident[m]
        if views[:, ids].all(axis=1).any():
            out.append(m)
            continue
        cover = views[:, ids] @ score[m]
        keep = m[views[int(np.argmax(cover)), ids]]
        rest = np.setdiff1d(m, keep)
        for sub in (keep, rest):
            if len(sub) == 0:
                continue
            inside = np.isin(pairs[:, 0], sub) & np.isin(pairs[:, 1], sub) if len(pairs) else np.zeros(0, bool)
            lab = connected_components(len(ident), pairs[inside])[sub]
            comps = [sub[lab == c] for c in np.unique(lab)]
            if sub is keep:
                out += comps  # every part of the kept set lies in that one view
            else:
                todo += comps
    return out


def view_layouts(prototype_index: np.ndarray, grid: int) -> np.ndarray:
    """(V, K, 2) each support view's keypoint cell centres (x, y) in grid units, NaN where the view has none."""
    c = np.asarray(prototype_index)[:, :, 0].astype(np.float64)
    out = np.stack([c % grid + 0.5, c // grid + 0.5], axis=-1)
    out[c < 0] = np.nan
    return out


def layout_radius(layouts: np.ndarray) -> np.ndarray:
    """(V,) RMS distance of each view's keypoints (V, K, 2) from their centroid: the object's size in that view."""
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a view without keypoints: NaN, never a hypothesis
        d = layouts - np.nanmean(layouts, axis=1, keepdims=True)
        return np.sqrt(np.nanmean((d ** 2).sum(-1), axis=1))


def layout_error(xy: np.ndarray, w: np.ndarray, radius: np.ndarray, masks: np.ndarray,
                 covisible: np.ndarray | None = None) -> np.ndarray:
    """(S,) for each subset masks (S, n) of an instance's points xy (n, 2): the least worst miss, over the views that
    show every point of it, of the least-squares similarity from the view's layout w (V, n, 2) (NaN absent), relative
    to the view's keypoint radius (V,) mapped into the query. inf where no view shows the subset or it has < 3.
    covisible (V, n) bool: what each view shows, pooled with its near views (a view may lack a position of those);
    None: only the view's own positions."""
    z = xy[:, 0] + 1j * xy[:, 1]
    c = w[..., 0] + 1j * w[..., 1]  # (V, n)
    there = masks[None] & ~np.isnan(c)[:, None]  # (V, S, n) the subset's points each view has a position of
    seen = ~np.isnan(c) if covisible is None else np.asarray(covisible, bool)
    shown = ~(masks[None] & ~seen[:, None]).any(-1) & (there.sum(-1) >= 3)  # (V, S)
    m = there.astype(np.float64)
    c = np.nan_to_num(c)[:, None]  # (V, 1, n)
    cnt = m.sum(-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):  # a view without the subset's points: NaN, never shown
        cw, cz = c - (m * c).sum(-1, keepdims=True) / cnt, z - (m * z).sum(-1, keepdims=True) / cnt
        a = (m * np.conj(cw) * cz).sum(-1, keepdims=True) / (m * np.abs(cw) ** 2).sum(-1, keepdims=True)
        miss = (m * np.abs(a * cw - cz)).max(-1) / (np.abs(a[..., 0]) * radius[:, None])  # (V, S)
    return np.where(shown & np.isfinite(miss), miss, np.inf).min(0)


def layout_partition(xy: np.ndarray, w: np.ndarray, radius: np.ndarray, score: np.ndarray, edges: np.ndarray,
                     tol: float, covisible: np.ndarray | None = None, max_cut: int = LAYOUT_MAX_CUT) -> np.ndarray | None:
    """The two-part split of an instance's points xy (n, 2) that cuts at most max_cut of its edges (E, 2) (local
    indices), leaves a part of LAYOUT_MIN_PART or more, and that some view's layout w (V, n, 2) explains part by part
    (`layout_error` within tol; a part under 3 points is not tested): the lowest worst miss, then the most score in
    parts of LAYOUT_MIN_PART or more. (n,) bool, True for the part with point 0; None if no cut fits."""
    n = len(xy)
    bits = (np.arange(1, 2 ** (n - 1))[:, None] >> np.arange(n - 1)) & 1  # every nonempty subset of points 1..n-1
    b = np.concatenate([np.zeros((len(bits), 1), bool), bits.astype(bool)], axis=1)  # B: never holds point 0
    a = ~b
    cut = (a[:, edges[:, 0]] != a[:, edges[:, 1]]).sum(1) if len(edges) else np.zeros(len(a), int)
    big = (a.sum(1) >= LAYOUT_MIN_PART) | (b.sum(1) >= LAYOUT_MIN_PART)  # a split leaves an instance
    a, b = a[(cut <= max_cut) & big], b[(cut <= max_cut) & big]
    if not len(a):
        return None
    err = np.maximum(*(np.where(p.sum(1) >= 3, layout_error(xy, w, radius, p, covisible), 0.0) for p in (a, b)))
    if not (err <= tol).any():
        return None
    kept = sum(np.where(p.sum(1) >= LAYOUT_MIN_PART, p @ score, 0.0) for p in (a, b))
    best = np.lexsort((-kept, np.round(err, 9)))[0]  # equal misses (exact layouts): the most score kept
    return a[best]


def layout_consistent_split(members: np.ndarray, ident: np.ndarray, score: np.ndarray, xy: np.ndarray,
                            layouts: np.ndarray, tol: float, covisible: np.ndarray | None = None,
                            pairs: np.ndarray | None = None) -> list[np.ndarray]:
    """Split a sub-graph of 4 or more keypoints that no support view's layout explains within LAYOUT_WHOLE_FACTOR x
    tol (`layout_error`; a true instance seen slanted misses the similarity by up to ~0.5, merges by 0.78 or more)
    where one of its edges pairs (P, 2; None: any split) joins two parts the views explain (`layout_partition`); kept
    whole when no such cut fits or no view can test it. Two instances side by side, merged by an edge across the gap,
    fit no single view; their parts do."""
    m = np.asarray(members, int)
    if len(m) < 4 or len(m) > LAYOUT_MAX_POINTS:
        return [m]
    radius = layout_radius(layouts)
    lay = layouts[:, ident[m]]
    cov = None if covisible is None else np.asarray(covisible, bool)[:, ident[m]]
    whole = layout_error(xy[m], lay, radius, np.ones((1, len(m)), bool), cov)[0]
    if whole <= LAYOUT_WHOLE_FACTOR * tol or not np.isfinite(whole):
        return [m]  # a slanted view's foreshortening misses a similarity by up to ~0.5: kept whole
    pairs = np.zeros((0, 2), int) if pairs is None else np.asarray(pairs, int).reshape(-1, 2)
    local = np.full(int(max(m.max(), pairs.max(initial=0))) + 1, -1)
    local[m] = np.arange(len(m))
    inside = pairs[(np.isin(pairs, m)).all(1)] if len(pairs) else pairs
    part = layout_partition(xy[m], lay, radius, score[m], local[inside], tol, cov)
    if part is None:
        return [m]
    return [m[part], m[~part]]
