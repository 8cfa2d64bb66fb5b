"""Stable instance IDs across frames: each frame's instances are assigned to tracks by their keypoints.

Per frame, every track predicts where its keypoints are now (constant image velocity, one 2-D velocity per track:
the median motion of its keypoints), the cost of a track/instance pair is the median over their shared keypoint
identities k of |detected_k - predicted_k| (pixels), and the pairs are assigned by the Hungarian method
(scipy's linear_sum_assignment) under a gate: a pair farther than `gate` x image width is never assigned, and
the gate widens by `gate_growth` per missed frame (the prediction drifts while a track is unseen), up to
`max_gate`. The confirmed tracks (seen last frame or coasting) are assigned first, then the tentative ones take
what is left; an instance left over starts a tentative track. A track is confirmed (gets
its ID) once seen in `confirm_hits` of its first `confirm_window` frames, else dropped (a false detection for one
frame never gets an ID); a confirmed track survives `max_missed` frames unseen (occlusion, a missed detection),
coasting on its velocity, and is re-found when an instance reappears near its prediction. Two identical-looking
duplicates crossing each other keep their IDs when their predictions are apart where they meet (the motion
decides, never appearance).

Track-guided recovery (on by default, `recover`): a confirmed track that no instance matched looks among the
frame's candidate keypoints that no instance took (a detection's `candidates`: grouping drops an instance whose
sub-graph came out too small or split, typically a duplicate partly hidden behind another). Per identity, the
nearest such candidate within `recover_radius` x image width of the track's prediction; when at least
`recover_min_keypoints` of them agree on one shift from the prediction, they are the track's instance this frame,
reported with `recovered` set. Only candidates of this frame are used, never the prediction itself.

Split of mixed instances (`split_radius`): where duplicates overlap in the image, grouping can join keypoints of
two of them into one instance. Once an instance is assigned to a track, its keypoints that stray from the track's
prediction by more than `split_radius` x width beyond the instance's median shift are taken off it (the rest, at
least `recover_min_keypoints`, stay) and go back to the candidates, where the neighbour's track can recover them.

`smooth` > 0 blends each reported keypoint with its prediction (exponential smoothing, weight `smooth` on the
prediction): steadier drawings and poses, at the cost of lag behind fast motion. Off (0) by default: the
reported keypoints are the detector's.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import linear_sum_assignment

from .errors import AnyOKPError
from .types import Detection, Instance

_NO_MATCH = 1e9  # cost of a pair outside the gate (linear_sum_assignment wants finite costs)


@dataclass
class TrackerConfig:
    """Gates are fractions of the image width, so one setting serves every resolution."""

    gate: float = 0.08  # largest median keypoint distance from the prediction to assign, x image width
    gate_growth: float = 0.25  # the gate grows by this fraction of itself per missed frame
    max_gate: float = 0.2
    confirm_hits: int = 2  # a new track is confirmed once seen in confirm_hits of its first confirm_window frames
    confirm_window: int = 3
    max_missed: int = 15  # a confirmed track unseen for more frames than this ends
    velocity_alpha: float = 0.5  # weight of the newest measured motion in the velocity
    smooth: float = 0.0  # 0: report the detector's keypoints; in (0, 1): weight of the prediction in them
    constant_velocity: bool = True  # False: predict the last position (an ablation: crossings then swap)
    recover: bool = True  # a confirmed, unmatched track takes the ungrouped candidates near its prediction
    recover_radius: float = 0.03  # x image width, around each predicted keypoint
    recover_min_keypoints: int = 3  # candidates (distinct identities, capped at the object's count) needed
    recover_tentative: bool = True  # a tentative track may recover too (an instance grouping finds only now and then)
    split_radius: float = 0.04  # x image width: an assigned instance's keypoint this far off its track's motion is cut

    def check(self) -> "TrackerConfig":
        """Refuse settings that cannot work (one message naming the setting)."""
        if not 0 < self.gate <= self.max_gate:
            raise AnyOKPError(f"tracker gate {self.gate}: give 0 < gate <= max_gate ({self.max_gate}), a fraction of the image width")
        if self.gate_growth < 0:
            raise AnyOKPError(f"tracker gate_growth {self.gate_growth}: give 0 or more")
        if not 1 <= self.confirm_hits <= self.confirm_window:
            raise AnyOKPError(f"tracker confirm_hits {self.confirm_hits} of {self.confirm_window}: give 1 <= hits <= window")
        if self.max_missed < 0:
            raise AnyOKPError(f"tracker max_missed {self.max_missed}: give 0 or more frames")
        if not 0 < self.velocity_alpha <= 1:
            raise AnyOKPError(f"tracker velocity_alpha {self.velocity_alpha}: give a weight in (0, 1]")
        if not 0 <= self.smooth < 1:
            raise AnyOKPError(f"tracker smooth {self.smooth}: give 0 (off) or a weight in (0, 1)")
        if not 0 < self.recover_radius <= self.max_gate:
            raise AnyOKPError(f"tracker recover_radius {self.recover_radius}: give 0 < radius <= max_gate ({self.max_gate}), x image width")
        if not 0 < self.split_radius <= self.max_gate:
            raise AnyOKPError(f"tracker split_radius {self.split_radius}: give 0 < radius <= max_gate ({self.max_gate}), x image width")
        if self.recover_min_keypoints < 2:
            raise AnyOKPError(f"tracker recover_min_keypoints {self.recover_min_keypoints}: give 2 or more")
        return self


@dataclass
class TrackedInstance:
    """One instance of this frame with its track: `track_id` None while the track is tentative; `age` frames since
    the track began (1 on its first frame); `missed` frames it went unseen just before this one (> 0: re-found);
    `recovered` when grouping missed it and the track assembled it from the frame's ungrouped candidates."""

    instance: Instance
    track_id: int | None
    age: int
    missed: int
    recovered: bool = False

    @property
    def confirmed(self) -> bool:
        return self.track_id is not None


@dataclass
class LostTrack:
    """A confirmed track not seen this frame: its predicted keypoints and how many frames in a row it is unseen."""

    track_id: int
    age: int
    missed: int
    keypoints: dict[int, tuple[float, float]]


@dataclass
class TrackFrame:
    """What `Tracker.update` returns: the frame's instances in input order (then the recovered ones), and the
    confirmed tracks coasting."""

    frame: int
    instances: list[TrackedInstance]
    lost: list[LostTrack] = field(default_factory=list)

    def ids(self) -> list[int | None]:
        """Track ID per instance, input order."""
        return [t.track_id for t in self.instances]

    def find(self, track_id: int) -> TrackedInstance | None:
        """This frame's instance of a track, or None when the track was not seen now."""
        return next((t for t in self.instances if t.track_id == track_id), None)


class _Track:
    __slots__ = ("id", "pos", "vel", "first", "hits", "missed", "history")

    def __init__(self, pos: np.ndarray, frame: int) -> None:
        self.id: int | None = None
        self.pos = pos  # (K, 2) last estimate per identity, NaN where never seen
        self.vel = np.zeros(2)  # pixels per frame
        self.first = frame
        self.hits = 1
        self.missed = 0
        self.history = [True]  # seen or not, in each frame of the confirmation window


def instance_array(inst: Instance | dict, n_kp: int) -> np.ndarray:
    """(n_kp, 2) keypoints of an instance by identity, NaN where it has none."""
    kps = inst.keypoints if isinstance(inst, Instance) else inst
    a = np.full((n_kp, 2), np.nan)
    for k, (u, v) in kps.items():
        if not 0 <= int(k) < n_kp:
            raise AnyOKPError(f"keypoint identity {k} outside 0..{n_kp - 1}: give the tracker the prototypes' keypoint count")
        a[int(k)] = (u, v)
    return a


def nan_median(x: np.ndarray) -> np.ndarray:
    """Median over the last axis ignoring NaN (inf where all are NaN): np.nanmedian's result, several times faster
    on the tracker's small arrays."""
    k = x.shape[-1]
    flat = np.sort(x.reshape(-1, k), axis=-1)  # NaN sort last
    n = k - np.isnan(flat).sum(axis=-1)
    rows = np.arange(len(flat))
    med = 0.5 * (flat[rows, np.maximum((n - 1) // 2, 0)] + flat[rows, np.minimum(n // 2, k - 1)])
    return np.where(n > 0, med, np.inf).reshape(x.shape[:-1])


def pair_costs(pred: np.ndarray, det: np.ndarray) -> np.ndarray:
    """(T, N) median over shared identities of |det_k - pred_k| for predictions (T, K, 2) and detections
    (N, K, 2) with NaN for absent keypoints; inf where a pair shares no identity."""
    if len(pred) == 0 or len(det) == 0:
        return np.full((len(pred), len(det)), np.inf)
    e = pred[:, None] - det[None]
    return nan_median(np.sqrt(e[..., 0] ** 2 + e[..., 1] ** 2))  # (T, N, K) distances, NaN where either is absent


def ungrouped_candidates(candidates: np.ndarray, instances: Sequence[Instance], tol: float = 0.01) -> np.ndarray:
    """The rows (k, u, v, score) of a detection's candidates that no instance holds (same identity, same pixel)."""
    c = np.asarray(candidates, float).reshape(-1, 4)
    held = np.array([(k, u, v) for i in instances for k, (u, v) in i.keypoints.items()], float).reshape(-1, 3)
    if not len(c) or not len(held):
        return c
    same = (held[:, None, 0] == c[None, :, 0]) & (np.abs(held[:, None, 1:] - c[None, :, 1:3]).max(axis=-1) < tol)
    return c[~same.any(axis=0)]


def recover_instance(pred: np.ndarray, free: np.ndarray, radius: float, need: int) -> tuple[Instance, np.ndarray] | None:
    """An instance from free candidates (F, 4) near a track's predicted keypoints (K, 2; NaN unknown): per identity
    the nearest within `radius` px, kept when >= `need` of them agree on one shift (within radius / 2 of the median
    shift). Returns (instance, indices of the candidates used) or None."""
    if not len(free):
        return None
    k = free[:, 0].astype(int)
    ok = (k >= 0) & (k < len(pred))
    p = np.where(ok[:, None], pred[np.clip(k, 0, len(pred) - 1)], np.nan)
    d = np.hypot(*(free[:, 1:3] - p).T)
    d = np.where(np.isnan(d), np.inf, d)
    near = np.nonzero(d <= radius)[0]
    if len(near) < need:
        return None
    near = near[np.lexsort((d[near], k[near]))]  # by identity, nearest first
    picked = near[np.unique(k[near], return_index=True)[1]]
    if len(picked) < need:
        return None
    off = free[picked, 1:3] - p[picked]
    agree = np.hypot(*(off - np.median(off, axis=0)).T) <= radius / 2
    picked = picked[agree]
    if len(picked) < need:
        return None
    kps = {int(free[i, 0]): (float(free[i, 1]), float(free[i, 2])) for i in picked}
    ks = {int(free[i, 0]): float(free[i, 3]) for i in picked}
    return Instance(dict(sorted(kps.items())), float(np.mean(list(ks.values()))), ks), picked


def strays(pred: np.ndarray, meas: np.ndarray, radius: float, keep_min: int) -> np.ndarray:
    """(M, K) bool: per pair, the measured keypoints (M, K, 2; NaN absent) that stray from the prediction (M, K, 2)
    by more than `radius` px beyond the pair's median shift; none in a pair that would keep fewer than `keep_min`."""
    off = meas - pred  # NaN where either is absent
    both = ~np.isnan(off[..., 0])
    med = nan_median(off.transpose(0, 2, 1))  # (M, 2)
    dist = np.hypot(*(off - med[:, None]).transpose(2, 0, 1))
    bad = both & (dist > radius)
    ok = both.sum(axis=1) - bad.sum(axis=1) >= keep_min
    return bad & ok[:, None]


class Tracker:
    """Track every instance of one object across a stream's frames (see the module docstring); call `update` per frame."""

    def __init__(self, n_keypoints: int, config: TrackerConfig | None = None) -> None:
        if int(n_keypoints) < 1:
            raise AnyOKPError(f"the tracker needs the number of keypoint identities (>= 1), got {n_keypoints}")
        self.n_kp = int(n_keypoints)
        self.cfg = (config or TrackerConfig()).check()
        self.tracks: list[_Track] = []
        self.frame = -1
        self._next_id = 0

    @staticmethod
    def _assign(rows: list[int], cost: np.ndarray, free: list[int]) -> list[tuple[int, int]]:
        """Hungarian assignment of tracks `rows` to detections `free` on the gated cost matrix (all tracks x all
        detections, _NO_MATCH outside the gates); (track row, detection index) pairs."""
        if not rows or not free:
            return []
        sub = cost[np.ix_(rows, free)]
        r, q = linear_sum_assignment(sub)
        return [(rows[a], free[b]) for a, b in zip(r.tolist(), q.tolist()) if sub[a, b] < _NO_MATCH]

    def _correct(self, tracks: list[_Track], pos: np.ndarray, vel: np.ndarray, pred: np.ndarray, meas: np.ndarray,
                 steps: np.ndarray) -> np.ndarray:
        """Fold measurements (M, K, 2; NaN where absent) into their tracks at once; returns the keypoints to report."""
        c = self.cfg
        seen = ~np.isnan(meas[..., 0])
        known = ~np.isnan(pos[..., 0])
        both = seen & known
        diff = np.where(both[..., None], meas - pos, np.nan)
        shift = nan_median(diff.transpose(0, 2, 1))  # (M, 2): the track's median motion since last seen
        has = both.any(axis=1)
        shift[~has] = vel[~has] * steps[~has, None]
        if c.constant_velocity:
            v = shift / steps[:, None]
            first = np.array([t.hits == 1 for t in tracks])
            new = np.where(first[:, None], v, c.velocity_alpha * v + (1 - c.velocity_alpha) * vel)
            vel = np.where(has[:, None], new, vel)
        report = meas.copy()
        if c.smooth > 0:
            blend = seen & ~np.isnan(pred[..., 0])
            report[blend] = c.smooth * pred[blend] + (1 - c.smooth) * meas[blend]
        new_pos = pos + shift[:, None]  # identities not seen now move with the track
        new_pos[seen] = report[seen]
        for i, t in enumerate(tracks):
            t.pos, t.vel = new_pos[i], vel[i]
            t.hits += 1
        return report

    def update(self, instances: Detection | Sequence[Instance], width: float | None = None) -> TrackFrame:
        """Assign this frame's instances to tracks, start tentative tracks for the rest, age the unseen ones.

        `width` (pixels) scales the gates; it comes from the Detection when one is given. With a Detection, its
        ungrouped candidates also serve the track-guided recovery (see the module docstring)."""
        candidates = None
        if isinstance(instances, Detection):
            width = instances.width if width is None else width
            candidates = instances.candidates
            instances = instances.instances
        if width is None or not width > 0:
            raise AnyOKPError("the tracker needs the image width in pixels (pass a Detection or width=)")
        self.frame += 1
        c = self.cfg
        det = np.stack([instance_array(i, self.n_kp) for i in instances]) if len(instances) else np.zeros((0, self.n_kp, 2))
        free = list(range(len(det)))
        tracks = self.tracks
        out: list[TrackedInstance | None] = [None] * len(det)
        matched: dict[int, int] = {}  # detection index -> track row
        if tracks:
            pos = np.stack([t.pos for t in tracks])
            vel = np.stack([t.vel for t in tracks])
            missed = np.array([t.missed for t in tracks], float)
            pred = pos + vel[:, None] * (missed + 1)[:, None, None]
            gate = float(width) * np.minimum(c.gate * (1 + c.gate_growth * missed), c.max_gate)
            cost = pair_costs(pred, det)
            cost = np.where(cost <= gate[:, None], cost, _NO_MATCH)
            confirmed = [r for r, t in enumerate(tracks) if t.id is not None]
            tentative = [r for r, t in enumerate(tracks) if t.id is None]
            # one assignment over all confirmed tracks, seen or coasting: a recently seen track given priority would
            # take a coasting neighbour's detection when its own is missing (measured: 4 -> 2 switches on tight rows)
            for group in (confirmed, tentative):
                for r, j in self._assign(group, cost, free):
                    matched[j] = r
                free = [j for j in free if j not in matched]
        instances = list(instances)
        n_input = len(instances)
        need = min(c.recover_min_keypoints, self.n_kp)
        cut: list[np.ndarray] = []  # (k, u, v, score) rows split off mixed instances
        pairs = [(j, r) for j, r in matched.items() if tracks[r].id is not None]
        cut_mask = (strays(pred[[r for _, r in pairs]], det[[j for j, _ in pairs]], c.split_radius * float(width), need)
                    if pairs else np.zeros((0, self.n_kp), bool))
        for (j, r), bad in zip(pairs, cut_mask):
            if bad.any():
                inst = instances[j]
                cut += [np.array([k, *inst.keypoints[k], inst.keypoint_scores.get(k, inst.score)]) for k in np.nonzero(bad)[0]]
                kept = {k: uv for k, uv in inst.keypoints.items() if not bad[k]}
                instances[j] = replace(inst, keypoints=kept, keypoint_scores={k: v for k, v in inst.keypoint_scores.items() if k in kept},
                                       edges=[e for e in inst.edges if e[0] in kept and e[1] in kept])
                det[j][bad] = np.nan
        if tracks and c.recover and candidates is not None and (len(candidates) or cut):
            taken = set(matched.values())
            # confirmed tracks first, the most recently seen first (their predictions are the best), then tentative
            rows = sorted((r for r in confirmed if r not in taken), key=lambda r: tracks[r].missed)
            if c.recover_tentative:
                rows += [r for r in tentative if r not in taken]
            pool = np.concatenate([ungrouped_candidates(candidates, instances), np.array(cut).reshape(-1, 4)])
            for r in rows:
                found = recover_instance(pred[r], pool, c.recover_radius * float(width) * (1 + c.gate_growth * missed[r]), need)
                if found is None:
                    continue
                inst, used = found
                inst.id = len(instances)
                matched[len(instances)] = r
                instances.append(inst)
                det = np.concatenate([det, instance_array(inst, self.n_kp)[None]])
                out.append(None)
                pool = np.delete(pool, used, axis=0)
        if matched:
            js = list(matched)
            rs = [matched[j] for j in js]
            report = self._correct([tracks[r] for r in rs], pos[rs], vel[rs], pred[rs], det[js], missed[rs] + 1)
            for i, (j, r) in enumerate(zip(js, rs)):
                t = tracks[r]
                gap = t.missed
                t.missed = 0
                if t.id is None:
                    t.history.append(True)
                    if sum(t.history) >= c.confirm_hits:
                        t.id, self._next_id = self._next_id, self._next_id + 1
                inst = instances[j]
                if c.smooth > 0:
                    inst = replace(inst, keypoints={k: (float(report[i, k, 0]), float(report[i, k, 1])) for k in inst.keypoints})
                out[j] = TrackedInstance(inst, t.id, self.frame - t.first + 1, gap, recovered=j >= n_input)
        seen = {id(tracks[r]) for r in matched.values()}
        keep: list[_Track] = []
        lost: list[LostTrack] = []
        for t in self.tracks:
            if id(t) not in seen:
                t.missed += 1
                if t.id is None:
                    t.history.append(False)
                    if len(t.history) >= c.confirm_window:
                        continue  # never confirmed in its window: a false or fleeting detection
                elif t.missed > c.max_missed:
                    continue
                if t.id is not None:
                    p = t.pos + t.vel * t.missed
                    kps = {k: (float(p[k, 0]), float(p[k, 1])) for k in range(self.n_kp) if not np.isnan(p[k, 0])}
                    lost.append(LostTrack(t.id, self.frame - t.first + 1, t.missed, kps))
            keep.append(t)
        for j in free:
            t = _Track(det[j].copy(), self.frame)
            if c.confirm_hits <= 1:
                t.id, self._next_id = self._next_id, self._next_id + 1
            keep.append(t)
            out[j] = TrackedInstance(instances[j], t.id, 1, 0)
        self.tracks = keep
        return TrackFrame(self.frame, [o for o in out if o is not None], lost)
