"""Tracking instances across frames on constructed keypoint sets (crossing, occlusion, false detections), and the
MOT scores with known answers."""
import numpy as np
import pytest

from anyokp.errors import AnyOKPError
from anyokp.track import Tracker, TrackerConfig, pair_costs
from anyokp.track_metrics import score_sequence
from anyokp.types import Detection, Instance

W = 640
LAYOUT = np.array([(0.0, 0.0), (30.0, 5.0), (15.0, 25.0), (-10.0, 20.0)])  # one object's 4 keypoints (duplicates)


def inst(centre, drop=(), noise=0.0, rng=None) -> Instance:
    p = LAYOUT + np.asarray(centre, float)
    if noise:
        p = p + rng.normal(0, noise, p.shape)
    return Instance({k: (float(u), float(v)) for k, (u, v) in enumerate(p) if k not in drop}, 1.0)


def det(*instances) -> Detection:
    return Detection(list(instances), np.zeros((0, 4)), W, 480, ["a", "b", "c", "d"], "test")


def run(frames, config=None):
    tr = Tracker(4, config)
    return tr, [tr.update(det(*f)) for f in frames]


def test_one_object_gets_an_id_on_its_second_frame_and_keeps_it():
    tr, out = run([[inst((100 + 8 * t, 200))] for t in range(10)])
    assert out[0].ids() == [None] and out[0].instances[0].age == 1
    assert [f.ids() for f in out[1:]] == [[0]] * 9
    assert out[-1].instances[0].age == 10 and out[-1].instances[0].missed == 0
    assert np.allclose(tr.tracks[0].vel, (8, 0))
    # smoothing is off by default: the reported keypoints are the detector's own
    assert out[5].instances[0].instance.keypoints == inst((140, 200)).keypoints


def test_duplicates_crossing_keep_their_ids():
    rng = np.random.default_rng(0)
    frames = []
    for t in range(30):  # A moves right, B left, on nearly one line: they meet at t = 15
        a, b = (100 + 10 * t, 200 + 0.3 * t), (400 - 10 * t, 206 - 0.3 * t)
        if t == 15:  # the detector sees one instance where the two overlap
            frames.append([inst(a, noise=2, rng=rng)])
        else:
            frames.append([inst(b, noise=2, rng=rng), inst(a, noise=2, rng=rng)][:: 1 if t % 2 else -1])
    _, out = run(frames)
    def id_of(f, x_sign):  # the track id of the instance left (-1) or right (+1) of the meeting point
        xs = [(t.instance.keypoints[0][0], t.track_id) for t in out[f].instances]
        return (min if x_sign < 0 else max)(xs)[1]
    a_id, b_id = id_of(5, -1), id_of(5, +1)
    assert {a_id, b_id} == {0, 1}
    for f in range(20, 30):  # after the crossing A is on the right
        assert id_of(f, +1) == a_id and id_of(f, -1) == b_id


@pytest.mark.parametrize("k", [1, 5, 12])
def test_occluded_for_k_frames_is_refound_with_its_id(k):
    rng = np.random.default_rng(k)
    gone = set(range(10, 10 + k))
    frames = []
    for t in range(10 + k + 8):
        other = inst((500 - 3 * t, 100), noise=1.5, rng=rng)  # a second, unrelated instance
        frames.append([other] if t in gone else [inst((100 + 12 * t, 300), noise=1.5, rng=rng), other])
    _, out = run(frames)
    mover = out[9].instances[0].track_id
    assert mover is not None
    for t in gone:
        assert mover not in out[t].ids()
        lost = {lt.track_id: lt for lt in out[t].lost}
        assert lost[mover].missed == t - 9
        u, v = lost[mover].keypoints[0]
        assert abs(u - (100 + 12 * t)) < 25 and abs(v - 300) < 10  # the prediction follows the motion
    back = out[10 + k].find(mover)
    assert back is not None and back.missed == k
    assert all(f.find(mover) is not None for f in out[10 + k:])
    assert len({i for f in out for i in f.ids() if i is not None}) == 2  # no new track for either


def test_track_ends_after_max_missed_and_a_new_one_starts():
    gone = range(5, 5 + 4)
    frames = [[] if t in gone else [inst((100 + 5 * t, 100))] for t in range(14)]
    _, out = run(frames, TrackerConfig(max_missed=3))
    assert out[4].ids() == [0] and out[9].ids() == [None] and out[10].ids() == [1]


def test_false_detection_for_one_frame_never_gets_an_id():
    frames = [[inst((100 + 5 * t, 100))] + ([inst((400, 300), drop=(3,))] if t == 6 else []) for t in range(12)]
    tr, out = run(frames)
    assert out[6].ids() == [0, None]
    assert all(f.ids() == [0] for f in out[7:]) and not any(f.lost for f in out[7:])
    assert len(tr.tracks) == 1


def test_confirmed_after_two_of_three_frames():
    frames = [[inst((200, 200))], [], [inst((200, 200))], [inst((200, 200))]]
    _, out = run(frames)
    assert out[2].ids() == [0] and out[2].instances[0].missed == 1 and out[3].ids() == [0]
    _, out = run([[inst((200, 200))], [], [], [inst((200, 200))]])
    assert out[3].ids() == [None]  # seen 1 of its first 3 frames: dropped, starts again


def test_gate_refuses_a_jump_and_partial_instances_match_by_shared_identities():
    _, out = run([[inst((100, 100))], [inst((102, 100))], [inst((300, 100))]])
    assert out[2].ids() == [None]  # 0.08 x 640 = 51 px gate: a 200 px jump is another object
    _, out = run([[inst((100, 100))], [inst((103, 100), drop=(0, 1))], [inst((106, 100), drop=(2, 3))]])
    assert out[1].ids() == [0] and out[2].ids() == [0]


def test_smoothing_reduces_jitter_but_follows_the_motion():
    rng = np.random.default_rng(3)
    truth = [np.array((100 + 6 * t, 200.0)) + LAYOUT for t in range(40)]
    frames = [[inst(truth[t][0], noise=4, rng=rng)] for t in range(40)]
    err = {}
    for smooth in (0.0, 0.5):
        _, out = run(frames, TrackerConfig(smooth=smooth))
        rep = np.array([[f.instances[0].instance.keypoints[k] for k in range(4)] for f in out[10:]])
        err[smooth] = np.abs(rep - np.array(truth[10:])).mean()
    assert err[0.5] < 0.85 * err[0.0]


def test_pair_costs_are_median_over_shared_identities():
    pred = np.array([[[0, 0], [10, 0], [np.nan, np.nan]]], float)
    dets = np.array([[[3, 4], [10, 0], [50, 50]], [[np.nan, np.nan], [np.nan, np.nan], [1, 1]]], float)
    c = pair_costs(pred, dets)
    assert c.shape == (1, 2) and c[0, 0] == pytest.approx(2.5) and np.isinf(c[0, 1])


def test_bad_settings_are_refused():
    for cfg in (TrackerConfig(gate=0), TrackerConfig(confirm_hits=4), TrackerConfig(smooth=1.0),
                TrackerConfig(max_missed=-1), TrackerConfig(recover_radius=0), TrackerConfig(split_radius=0.5),
                TrackerConfig(recover_min_keypoints=1)):
        with pytest.raises(AnyOKPError):
            Tracker(4, cfg)
    with pytest.raises(AnyOKPError, match="keypoint identity 7"):
        Tracker(4).update(det(Instance({7: (1.0, 1.0)}, 1.0)))
    with pytest.raises(AnyOKPError, match="width"):
        Tracker(4).update([inst((1, 1))])


# ---------------------------------------------------------------- scores


def kps(c):
    return {k: (float(u), float(v)) for k, (u, v) in enumerate(LAYOUT + c)}


def test_scores_perfect_swap_fp_and_miss():
    gt = [{0: kps((100 + t, 100)), 1: kps((300, 100))} for t in range(10)]
    s = score_sequence(gt, [{7: g[0], 9: g[1]} for g in gt], W)
    assert (s.mota, s.idf1, s.id_switches, s.fp, s.fn) == (1.0, 1.0, 0, 0, 0)
    swapped = [{7: g[0], 9: g[1]} if t < 5 else {9: g[0], 7: g[1]} for t, g in enumerate(gt)]
    s = score_sequence(gt, swapped, W)
    assert s.id_switches == 2 and s.mota == pytest.approx(1 - 2 / 20) and s.idf1 == pytest.approx(0.5)
    assert s.switches_per_100 == pytest.approx(20.0)
    extra = [{7: g[0], 9: g[1], 5: kps((500, 400))} if t == 3 else {7: g[0]} for t, g in enumerate(gt)]
    s = score_sequence(gt, extra, W)
    assert (s.fp, s.fn, s.id_switches) == (1, 9, 0)
    assert s.idf1 == pytest.approx(2 * 11 / (20 + 12)) and s.mota == pytest.approx(1 - 10 / 20)
    far = [{7: kps((100 + t + 40, 100))} for t in range(10)]  # 40 px > 5 % of 640 = 32 px: never a match
    s = score_sequence([{0: g[0]} for g in gt], far, W)
    assert s.matches == 0 and s.idf1 == 0.0


def cands(*rows) -> np.ndarray:
    """Candidate rows (k, u, v, score) of the given instances' keypoints (and any loose (k, u, v) triples)."""
    out = []
    for r in rows:
        if isinstance(r, Instance):
            out += [(k, u, v, 0.7) for k, (u, v) in r.keypoints.items()]
        else:
            out.append((*r, 0.6))
    return np.array(out, float).reshape(-1, 4)


def test_track_recovers_an_ungrouped_instance_from_the_candidates_near_its_prediction():
    """Grouping drops B in frames 5-7 (its keypoints are candidates, in no instance): B's track takes them back."""
    tr = Tracker(4)
    for t in range(10):
        a, b = inst((100 + 5 * t, 200)), inst((300 - 5 * t, 260))
        shown = [a, b] if not 5 <= t <= 7 else [a]
        f = tr.update(Detection(shown, cands(a, b), W, 480, list("abcd"), "test"))
        if t >= 1:
            assert sorted(f.ids()) == [0, 1], t
        if 5 <= t <= 7:
            rec = [x for x in f.instances if x.recovered]
            assert len(rec) == 1 and rec[0].missed == 0 and not f.lost
            assert rec[0].instance.keypoints == b.keypoints  # the candidates themselves, not the prediction
            assert f.instances[0].instance is a and not f.instances[0].recovered
    # off: B is lost for those frames
    tr = Tracker(4, TrackerConfig(recover=False))
    for t in range(7):
        a, b = inst((100 + 5 * t, 200)), inst((300 - 5 * t, 260))
        f = tr.update(Detection([a, b] if t < 5 else [a], cands(a, b), W, 480, list("abcd"), "test"))
    assert f.ids() == [0] and [lt.track_id for lt in f.lost] == [1]


def test_recovery_needs_enough_agreeing_candidates_near_the_prediction():
    tr = Tracker(4)
    for t in range(4):
        tr.update(det(inst((100 + 5 * t, 200)), inst((300, 260))))
    far = inst((300, 330))  # 70 px off B's prediction: outside the recovery radius (0.03 x 640 = 19 px)
    two = inst((300, 260), drop=(0, 1))  # two keypoints only: fewer than recover_min_keypoints (3)
    scattered = cands((0, 300, 262), (1, 345, 265), (2, 315, 285), (3, 274, 294))  # near, but 2 of 4 disagree
    for loose in (cands(far), cands(two), scattered):
        t2 = Tracker(4)
        t2.tracks, t2.frame, t2._next_id = [_copy_track(x) for x in tr.tracks], tr.frame, tr._next_id
        a = inst((120, 200))
        f = t2.update(Detection([a], np.concatenate([cands(a), loose]), W, 480, list("abcd"), "test"))
        assert f.ids() == [0] and [lt.track_id for lt in f.lost] == [1]


def _copy_track(t):
    import copy
    return copy.deepcopy(t)


def test_mixed_instance_is_split_and_the_neighbour_recovers_its_keypoints():
    """A and B overlap; in frame 6 grouping joins A's keypoints 0-2 with B's 3 and B is not found: A's track keeps
    its own three, B's 3 goes back to the candidates and B's track recovers all four of its keypoints."""
    tr = Tracker(4)
    for t in range(6):
        tr.update(Detection([inst((200 + 2 * t, 200)), inst((200 + 2 * t, 250))], np.zeros((0, 4)), W, 480, list("abcd"), "test"))
    a, b = inst((212, 200)), inst((212, 250))
    mixed = Instance({0: a.keypoints[0], 1: a.keypoints[1], 2: a.keypoints[2], 3: b.keypoints[3]}, 0.8)
    loose = cands(*[(k, *b.keypoints[k]) for k in (0, 1, 2)])  # B's other keypoints, ungrouped
    f = tr.update(Detection([mixed], np.concatenate([cands(mixed), loose]), W, 480, list("abcd"), "test"))
    got = {x.track_id: x for x in f.instances}
    assert set(got) == {0, 1} and not f.lost
    assert got[0].instance.keypoints == {k: a.keypoints[k] for k in (0, 1, 2)} and not got[0].recovered
    assert got[1].recovered and got[1].instance.keypoints == b.keypoints
    # the same with splitting effectively off (a radius as wide as the gate): the mixed instance stays whole
    tr2 = Tracker(4, TrackerConfig(split_radius=0.2, recover=False))
    for t in range(6):
        tr2.update(Detection([inst((200 + 2 * t, 200)), inst((200 + 2 * t, 250))], np.zeros((0, 4)), W, 480, list("abcd"), "test"))
    f2 = tr2.update(Detection([mixed], cands(mixed), W, 480, list("abcd"), "test"))
    assert len(f2.instances) == 1 and f2.instances[0].instance.keypoints == mixed.keypoints


def test_a_track_on_an_ignored_gt_instance_is_neither_hit_nor_false_positive():
    gt = [{0: {0: (100.0, 100.0), 1: (120.0, 100.0)}}] * 3
    ignored = [{1: {0: (300.0, 100.0), 1: (320.0, 100.0)}}] * 3
    hyp = [{7: gt[0][0], 8: {0: (301.0, 100.0), 1: (321.0, 100.0)}}] * 3
    plain = score_sequence(gt, hyp, W)
    assert plain.fp == 3 and plain.idf1 == pytest.approx(2 * 3 / (3 + 6))
    s = score_sequence(gt, hyp, W, ignore_frames=ignored)
    assert s.fp == 0 and s.fn == 0 and s.idf1 == 1.0 and s.hyp == 3
    with pytest.raises(AnyOKPError, match="ignored-GT frames"):
        score_sequence(gt, hyp, W, ignore_frames=ignored[:2])
