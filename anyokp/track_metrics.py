"""Multi-object tracking scores of keypoint instances: CLEAR MOT (MOTA, ID switches) and IDF1 (Ristani et al. 2016).

A tracked instance and a ground-truth instance of one frame *can match* when they share at least `min_shared`
keypoint identities and the median distance over the shared identities is below `radius_frac` x image width
(5 %, the radius of anyokp.metrics). MOTA: per frame, a GT keeps last frame's partner when they can still match,
the rest are paired by the Hungarian method on that distance; MOTA = 1 - (FN + FP + IDSW) / GT, an ID switch
being a GT matched to another track ID than the one it was last matched to. IDF1: one global one-to-one mapping
of GT identities to track IDs maximising the frames where the two can match (IDTP), IDF1 = 2 IDTP / (GT + hyp
instances), IDP = IDTP / hyp, IDR = IDTP / GT.

Ignored GT (`ignore_frames`, optional): instances that exist but do not count, e.g. too few keypoints visible
to be required of a detector. A tracked instance nearer one of them (within the radius) than any counted GT
instance is left out of that frame's scoring, neither a hit nor a false positive (MOTChallenge's rule for its
"don't care" boxes); without them a tracker that keeps a real, mostly hidden instance would be charged an FP.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from .errors import AnyOKPError

Instances = Mapping[int, Mapping[int, tuple[float, float]]]  # id -> {k: (u, v)}


def instance_distances(gt: Instances, hyp: Instances, min_shared: int = 2) -> tuple[list[int], list[int], np.ndarray]:
    """GT ids, hyp ids and the (G, H) median shared-keypoint distances (inf below `min_shared` shared identities)."""
    gi, hi = list(gt), list(hyp)
    d = np.full((len(gi), len(hi)), np.inf)
    for a, g in enumerate(gi):
        for b, h in enumerate(hi):
            ks = [k for k in gt[g] if k in hyp[h]]
            if len(ks) >= min_shared:
                e = [np.hypot(gt[g][k][0] - hyp[h][k][0], gt[g][k][1] - hyp[h][k][1]) for k in ks]
                d[a, b] = float(np.median(e))
    return gi, hi, d


@dataclass
class TrackingScores:
    """Counts and scores over a sequence (or several: `add` them)."""

    frames: int = 0
    gt: int = 0
    hyp: int = 0
    matches: int = 0
    fp: int = 0
    fn: int = 0
    id_switches: int = 0
    idtp: int = 0
    per_gt_switches: dict = field(default_factory=dict)

    @property
    def mota(self) -> float:
        return 1.0 - (self.fn + self.fp + self.id_switches) / self.gt if self.gt else float("nan")

    @property
    def idf1(self) -> float:
        return 2.0 * self.idtp / (self.gt + self.hyp) if self.gt + self.hyp else float("nan")

    @property
    def idp(self) -> float:
        return self.idtp / self.hyp if self.hyp else float("nan")

    @property
    def idr(self) -> float:
        return self.idtp / self.gt if self.gt else float("nan")

    @property
    def switches_per_100(self) -> float:
        return 100.0 * self.id_switches / self.frames if self.frames else float("nan")

    def add(self, other: "TrackingScores") -> "TrackingScores":
        """Sum of two sequences' counts (IDF1 stays per sequence: each has its own identities)."""
        return TrackingScores(self.frames + other.frames, self.gt + other.gt, self.hyp + other.hyp,
                              self.matches + other.matches, self.fp + other.fp, self.fn + other.fn,
                              self.id_switches + other.id_switches, self.idtp + other.idtp)


def drop_ignored(gt: Instances, hyp: Instances, ignored: Instances, r: float, min_shared: int = 2) -> dict:
    """`hyp` less the tracked instances that are nearer an ignored GT instance (within r) than any counted one."""
    if not ignored or not hyp:
        return dict(hyp)
    _, hi, d_ign = instance_distances(ignored, hyp, min_shared)
    _, _, d_gt = instance_distances(gt, hyp, min_shared)
    near_ign = d_ign.min(axis=0)
    near_gt = d_gt.min(axis=0) if len(gt) else np.full(len(hi), np.inf)
    return {h: hyp[h] for b, h in enumerate(hi) if not (near_ign[b] < r and near_ign[b] < near_gt[b])}


def score_sequence(gt_frames: Sequence[Instances], hyp_frames: Sequence[Instances], width: float,
                   radius_frac: float = 0.05, min_shared: int = 2,
                   ignore_frames: Sequence[Instances] | None = None) -> TrackingScores:
    """MOTA counts and IDF1 of one sequence: per frame, GT instances and tracked instances keyed by their IDs
    (and optionally the GT instances that do not count, see the module docstring)."""
    if len(gt_frames) != len(hyp_frames) or (ignore_frames is not None and len(ignore_frames) != len(gt_frames)):
        raise AnyOKPError(f"{len(gt_frames)} GT frames but {len(hyp_frames)} tracked frames"
                          + ("" if ignore_frames is None else f" and {len(ignore_frames)} ignored-GT frames")
                          + ": give one per frame")
    if not width > 0 or not radius_frac > 0:
        raise AnyOKPError("image width and radius_frac must be positive")
    r = radius_frac * float(width)
    s = TrackingScores(frames=len(gt_frames))
    last: dict[int, int] = {}  # GT id -> track id it was last matched to
    prev: dict[int, int] = {}  # last frame's pairs
    co: dict[tuple[int, int], int] = {}  # frames where (GT id, track id) can match
    for f, (gt, hyp) in enumerate(zip(gt_frames, hyp_frames)):
        if ignore_frames is not None:
            hyp = drop_ignored(gt, hyp, ignore_frames[f], r, min_shared)
        gi, hi, d = instance_distances(gt, hyp, min_shared)
        ok = d < r
        for a, b in zip(*np.nonzero(ok)):
            co[(gi[a], hi[b])] = co.get((gi[a], hi[b]), 0) + 1
        pairs: dict[int, int] = {}
        for a, g in enumerate(gi):
            h = prev.get(g)
            if h in hyp and ok[a, hi.index(h)]:
                pairs[g] = h
        rest_g = [a for a, g in enumerate(gi) if g not in pairs]
        used = set(pairs.values())
        rest_h = [b for b, h in enumerate(hi) if h not in used]
        if rest_g and rest_h:
            sub = np.where(ok[np.ix_(rest_g, rest_h)], d[np.ix_(rest_g, rest_h)], 1e9)
            for x, y in zip(*linear_sum_assignment(sub)):
                if sub[x, y] < 1e9:
                    pairs[gi[rest_g[x]]] = hi[rest_h[y]]
        for g, h in pairs.items():
            if g in last and last[g] != h:
                s.id_switches += 1
                s.per_gt_switches[g] = s.per_gt_switches.get(g, 0) + 1
            last[g] = h
        s.gt += len(gi)
        s.hyp += len(hi)
        s.matches += len(pairs)
        s.fn += len(gi) - len(pairs)
        s.fp += len(hi) - len(pairs)
        prev = pairs
    if co:
        gids = sorted({g for g, _ in co})
        hids = sorted({h for _, h in co})
        m = np.zeros((len(gids), len(hids)))
        for (g, h), n in co.items():
            m[gids.index(g), hids.index(h)] = n
        rows, cols = linear_sum_assignment(-m)
        s.idtp = int(m[rows, cols].sum())
    return s
