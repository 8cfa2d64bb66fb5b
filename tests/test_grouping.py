"""Edge-based grouping on crafted graphs: two instances plus a false positive, the pruning rule, min keypoints."""
import numpy as np
import torch

from anyokp.grouping import (connected_components, edge_descriptors, edge_similarity, group_candidates,
                             layout_consistent_split, layout_error, layout_partition, layout_radius, prune_edges,
                             view_layouts)
from anyokp.metrics import min_keypoints


def _all_pairs(ident):
    return np.array([(a, b) for a in range(len(ident)) for b in range(a + 1, len(ident)) if ident[a] != ident[b]])


def test_two_instances_and_a_false_positive():
    # instance A: candidates 0,1,2 (ids 0,1,2); instance B: 3,4,5 (ids 0,1,2); 6 is a false positive of id 1
    ident = np.array([0, 1, 2, 0, 1, 2, 1])
    score = np.array([0.9, 0.8, 0.85, 0.9, 0.7, 0.8, 0.4])
    pairs = _all_pairs(ident)
    inst = {0: "A", 1: "A", 2: "A", 3: "B", 4: "B", 5: "B", 6: "F"}
    phi = np.array([0.8 if inst[a] == inst[b] else (0.2 if "F" in (inst[a], inst[b]) else 0.35) for a, b in pairs])
    groups = group_candidates(ident, score, pairs, phi, tau_e=0.3, min_keypoints=min_keypoints(3))
    got = sorted(sorted(g.vertices) for g in groups)
    assert got == [[0, 1, 2], [3, 4, 5]]
    for g in groups:
        assert all(s >= 0.3 for s in g.edge_scores)


def test_pruning_rule_drops_the_lower_of_two_edges_to_the_same_identity():
    ident = np.array([0, 1, 1])
    pairs = np.array([[0, 1], [0, 2]])
    keep = prune_edges(ident, pairs, np.array([0.5, 0.7]))
    assert keep.tolist() == [False, True]
    # edges to different identities are both kept
    ident2 = np.array([0, 1, 2])
    assert prune_edges(ident2, pairs, np.array([0.5, 0.7])).tolist() == [True, True]


def test_pruning_is_checked_at_both_ends():
    # 0(id0)-2(id1) is 0's best toward id1, but 2 prefers 1(id0)
    ident = np.array([0, 0, 1])
    pairs = np.array([[0, 2], [1, 2]])
    keep = prune_edges(ident, pairs, np.array([0.6, 0.9]))
    assert keep.tolist() == [False, True]


def test_minimum_keypoint_rule_and_one_keypoint_per_identity():
    assert [min_keypoints(n) for n in (2, 3, 4, 5, 8)] == [2, 2, 3, 4, 4]
    # a chain a0-b1-c2-d0 bridges two candidates of identity 0: the weaker (3) is removed
    ident = np.array([0, 1, 2, 0])
    score = np.array([0.9, 0.9, 0.9, 0.3])
    pairs = np.array([[0, 1], [1, 2], [2, 3]])
    groups = group_candidates(ident, score, pairs, np.array([0.9, 0.9, 0.9]), 0.3, min_keypoints=2)
    assert [sorted(g.vertices) for g in groups] == [[0, 1, 2]]
    # with 4 identities, min keypoints is 3: a pair is dropped
    groups = group_candidates(np.array([0, 1]), np.array([1.0, 1.0]), np.array([[0, 1]]), np.array([0.9]), 0.3, min_keypoints(4))
    assert groups == []


def test_connected_components():
    lab = connected_components(5, np.array([[0, 1], [3, 4]]))
    assert lab[0] == lab[1] and lab[3] == lab[4] and len({lab[0], lab[2], lab[3]}) == 3


def test_edge_descriptors_average_each_segment():
    z = torch.zeros(2, 8, 8)
    z[0, :, :4] = 1.0  # left half channel 0
    z[1, :, 4:] = 1.0  # right half channel 1
    d = edge_descriptors(z, torch.tensor([[0.5, 4.0]]), torch.tensor([[7.5, 4.0]]), n_seg=2, samples_per_seg=4)
    assert d.shape == (1, 2, 2)
    assert d[0, 0, 0] > 0.9 and d[0, 0, 1] < 0.1 and d[0, 1, 1] > 0.9
    assert torch.isclose(edge_similarity(d, d), torch.tensor([1.0])).all()


def test_view_consistency_splits_keypoints_never_seen_together():
    # a box: front keypoints 0,1,2 in view 0, back keypoints 3,4 with 1 in view 1; one chain links all five
    presence = np.array([[1, 1, 1, 0, 0], [0, 1, 0, 1, 1]], bool)
    ident = np.array([0, 1, 2, 3, 4])
    score = np.array([0.9, 0.8, 0.85, 0.5, 0.45])
    pairs = np.array([[0, 1], [1, 2], [0, 2], [2, 3], [3, 4]])
    phi = np.full(len(pairs), 0.8)
    plain = group_candidates(ident, score, pairs, phi, tau_e=0.3, min_keypoints=2)
    assert [sorted(g.vertices) for g in plain] == [[0, 1, 2, 3, 4]]
    split = group_candidates(ident, score, pairs, phi, tau_e=0.3, min_keypoints=2, presence=presence)
    got = sorted(sorted(g.vertices) for g in split)
    assert got == [[0, 1, 2], [3, 4]]  # front kept (higher score); back forms its own, view-1-consistent part
    for g in split:  # no edge of a part leaves it
        assert all(a in g.vertices and b in g.vertices for a, b in g.pairs)
    # with min 3 keypoints the filled-in back pair is pruned
    assert [sorted(g.vertices) for g in group_candidates(ident, score, pairs, phi, 0.3, 3, presence)] == [[0, 1, 2]]


def test_view_consistency_is_a_no_op_when_one_view_shows_everything():
    presence = np.array([[1, 1, 1], [1, 0, 1]], bool)
    ident = np.array([0, 1, 2])
    pairs = np.array([[0, 1], [1, 2]])
    groups = group_candidates(ident, np.ones(3), pairs, np.full(2, 0.9), 0.3, 2, presence)
    assert [sorted(g.vertices) for g in groups] == [[0, 1, 2]]


def _posed_prototypes(presence: np.ndarray, azimuths_deg: list) -> "Prototypes":
    """Prototypes with only what covisibility() reads: which keypoints each view labels, and each camera's pose."""
    from anyokp import Prototypes

    V, K = presence.shape
    index = torch.where(torch.as_tensor(presence)[..., None], torch.zeros(V, K, 5, dtype=torch.long), -1)
    poses = []
    for a in azimuths_deg:
        if a is None:
            poses.append(None)
            continue
        T = np.eye(4)
        T[:3, 3] = 0.5 * np.array([np.cos(np.radians(a)), np.sin(np.radians(a)), 1.0])
        poses.append(T.tolist())
    return Prototypes([f"k{k}" for k in range(K)], np.zeros((K, 2)), (64, 64), {}, torch.zeros(V, 1, 4, 4),
                      torch.zeros(V, 4, 4), index, torch.zeros(V, K, 5, 1), torch.zeros(0, 2, dtype=torch.long),
                      torch.zeros(V, 0, 8, 1), meta={"view_poses": poses})


def test_views_from_one_direction_pool_their_labels_and_opposite_sides_stay_apart():
    # views 0 and 1 look from 8 deg apart, each labelling part of the front (2 missed in one, 3 in the other);
    # view 2 looks at the back from 180 deg away
    presence = np.array([[1, 1, 1, 0, 0], [1, 1, 0, 1, 0], [0, 0, 0, 1, 1]], bool)
    p = _posed_prototypes(presence, [0.0, 8.0, 180.0])
    assert p.covisibility().astype(int).tolist() == [[1, 1, 1, 1, 0], [1, 1, 1, 1, 0], [0, 0, 0, 1, 1]]
    assert p.covisibility(within_deg=5.0).tolist() == presence.tolist()
    assert p.max_covisible() == 3  # an instance's keypoint count still comes from the labels
    # a chain 0-1-2-3 holds the front's four keypoints: pooled, no view splits it; by the labels alone it is split
    ident, pairs = np.arange(4), np.array([[0, 1], [1, 2], [2, 3]])
    kw = dict(score=np.ones(4), pairs=pairs, phi=np.full(3, 0.9), tau_e=0.3, min_keypoints=2)
    assert [sorted(g.vertices) for g in group_candidates(ident, presence=p.covisibility()[:, :4], **kw)] == [[0, 1, 2, 3]]
    assert all(len(g.vertices) < 4 for g in group_candidates(ident, presence=presence[:, :4], **kw))


def test_covisibility_without_camera_poses_is_the_labels():
    presence = np.array([[1, 1, 0], [0, 1, 1]], bool)
    assert _posed_prototypes(presence, [None, None]).covisibility().tolist() == presence.tolist()
    assert _posed_prototypes(presence, [0.0, None]).covisibility().tolist() == presence.tolist()


# the watering can's six keypoints in one support view (grid cells), the second view its 90 deg turn
_LAYOUT = np.array([[10.0, 10.0], [14.0, 9.0], [18.0, 12.0], [11.0, 16.0], [15.0, 17.0], [19.0, 15.0]])


def _views() -> np.ndarray:
    turned = np.stack([-_LAYOUT[:, 1], _LAYOUT[:, 0]], axis=1) + 40.0
    return np.stack([_LAYOUT, turned])


def _chain(n: int) -> tuple[np.ndarray, np.ndarray]:
    pairs = np.array([(a, a + 1) for a in range(n - 1)])
    return pairs, np.full(len(pairs), 0.8)


def test_layout_check_splits_two_instances_joined_across_the_gap():
    # ids 0-2 from a can at the view's layout, ids 3-5 from the next can 12 cells to the right, one chain of edges
    xy = _LAYOUT.copy()
    xy[3:] += [12.0, 0.0]
    ident, score = np.arange(6), np.array([0.9, 0.8, 0.85, 0.7, 0.75, 0.8])
    pairs, phi = _chain(6)
    whole = group_candidates(ident, score, pairs, phi, tau_e=0.3, min_keypoints=3)
    assert [sorted(g.vertices) for g in whole] == [[0, 1, 2, 3, 4, 5]]
    split = group_candidates(ident, score, pairs, phi, tau_e=0.3, min_keypoints=3, xy=xy, layouts=_views(),
                             layout_tol=0.3)
    assert sorted(sorted(g.vertices) for g in split) == [[0, 1, 2], [3, 4, 5]]
    assert sorted(map(tuple, split[0].pairs + split[1].pairs)) == [(0, 1), (1, 2), (3, 4), (4, 5)]


def test_layout_check_keeps_one_instance_turned_and_scaled():
    a = np.radians(35.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    rng = np.random.default_rng(0)
    xy = 0.6 * _LAYOUT @ rot.T + [30.0, 5.0] + rng.normal(0, 0.2, (6, 2))
    ident, score = np.arange(6), np.full(6, 0.8)
    pairs, phi = _chain(6)
    groups = group_candidates(ident, score, pairs, phi, tau_e=0.3, min_keypoints=3, xy=xy, layouts=_views(),
                              layout_tol=0.3)
    assert [sorted(g.vertices) for g in groups] == [[0, 1, 2, 3, 4, 5]]


def test_layout_error_is_zero_for_a_similar_layout_and_drops_one_joining_keypoint():
    views = _views()
    views[1, 5] = np.nan  # the turned view lacks keypoint 5
    xy = 2.0 * _views()[1] + [5.0, -3.0]  # the turned view, twice as large
    all6 = np.ones((1, 6), bool)
    assert layout_error(xy, views, layout_radius(views), all6)[0] < 1e-9  # view 0 explains it, turned
    xy[5] += [18.0, 0.0]  # keypoint 5 taken from the next instance
    assert layout_error(xy, views, layout_radius(views), all6)[0] > 0.3
    parts = layout_consistent_split(np.arange(6), np.arange(6), np.full(6, 0.8), xy, views, 0.3)
    assert sorted(p.tolist() for p in parts) == [[0, 1, 2, 3, 4], [5]]
    assert np.isinf(layout_error(xy, views, layout_radius(views), np.eye(6, dtype=bool)[:1]))[0]  # 1 point: no test


def _complete(members) -> np.ndarray:
    return np.array([(a, b) for i, a in enumerate(members) for b in members[i + 1:]])


# the watering can's keypoints in _LAYOUT's order
NOZZLE, FILLER_CAP, HANDLE_TOP, FRONT_BADGE, SCALE_TOP, FLOWER_LABEL = range(6)


def test_layout_check_splits_the_merged_cans_at_the_edge_across_the_gap():
    # the stream's merge: handle_top, front_badge and nozzle from one can, scale_top, filler_cap and flower_label
    # from the can 12 cells to the right, each three joined among themselves, and one front_badge - flower_label edge
    a, b = [NOZZLE, HANDLE_TOP, FRONT_BADGE], [FILLER_CAP, SCALE_TOP, FLOWER_LABEL]
    xy = _LAYOUT.copy()
    xy[b] += [12.0, 0.0]
    ident, score = np.arange(6), np.array([0.9, 0.8, 0.85, 0.7, 0.75, 0.8])
    pairs = np.concatenate([_complete(a), _complete(b), [[FRONT_BADGE, FLOWER_LABEL]]])
    phi = np.full(len(pairs), 0.8)
    assert layout_error(xy, _views(), layout_radius(_views()), np.ones((1, 6), bool))[0] > 0.4
    assert [sorted(g.vertices) for g in group_candidates(ident, score, pairs, phi, 0.3, 3)] == [list(range(6))]
    split = group_candidates(ident, score, pairs, phi, 0.3, 3, xy=xy, layouts=_views(), layout_tol=0.4)
    assert sorted(sorted(g.vertices) for g in split) == [sorted(a), sorted(b)]
    assert (FRONT_BADGE, FLOWER_LABEL) not in [p for g in split for p in g.pairs]
    part = layout_partition(xy, _views(), layout_radius(_views()), score, pairs, 0.4)
    assert sorted(np.flatnonzero(part).tolist()) == sorted(a)  # the part holding point 0 (the nozzle)


def test_layout_check_keeps_a_good_instance_no_single_edge_splits():
    # one can seen off the views (one keypoint 5 cells out: no view's similarity explains it), every pair joined:
    # no split cuts one edge only, so it stays whole
    xy = _LAYOUT.copy()
    xy[SCALE_TOP] += [0.0, 5.0]
    ident, score = np.arange(6), np.full(6, 0.8)
    pairs = _complete(list(range(6)))
    assert layout_error(xy, _views(), layout_radius(_views()), np.ones((1, 6), bool))[0] > 0.4
    groups = group_candidates(ident, score, pairs, np.full(len(pairs), 0.8), 0.3, 3, xy=xy, layouts=_views(),
                              layout_tol=0.4)
    assert [sorted(g.vertices) for g in groups] == [list(range(6))]


def test_layout_check_keeps_a_merge_whose_parts_would_both_be_too_small():
    # two keypoints of each can joined by one edge: splitting would leave no instance, so it is kept as it is
    xy = _LAYOUT[:4].copy()
    xy[2:] += [40.0, 0.0]
    pairs = np.array([[0, 1], [1, 2], [2, 3]])
    parts = layout_consistent_split(np.arange(4), np.arange(4), np.full(4, 0.8), xy, _views()[:, :4], 0.4, None, pairs)
    assert [p.tolist() for p in parts] == [[0, 1, 2, 3]]


def test_view_layouts_are_the_prototype_cells():
    idx = np.array([[[3 * 64 + 5, -1], [-1, -1]]])[..., :1].repeat(5, axis=2)  # (1, 2, 5): keypoint 0 at (x 5, y 3)
    lay = view_layouts(idx, 64)
    assert lay[0, 0].tolist() == [5.5, 3.5] and np.isnan(lay[0, 1]).all()


def test_layout_error_lets_a_view_lack_a_position_its_near_views_show():
    views = _views()
    views[1, 5] = np.nan  # the turned view did not label keypoint 5, a view near it did (covisible)
    xy = 2.0 * _views()[1] + [5.0, -3.0]
    xy[5] += [18.0, 0.0]
    covis = np.ones((2, 6), bool)
    covis[0, 5] = False  # view 0 does not show keypoint 5 at all
    all6 = np.ones((1, 6), bool)
    assert layout_error(xy, views, layout_radius(views), all6, covis)[0] < 1e-9  # view 1 on the five it has
    covis[1, 5] = False
    assert np.isinf(layout_error(xy, views, layout_radius(views), all6, covis))[0]  # no view shows all six


def _slant(xy: np.ndarray, across: float = 0.4) -> np.ndarray:
    """xy as a slanted view sees it: turned 30 deg, foreshortened to `across` (0.4: 66 deg away), turned -20 deg, moved."""
    def rot(deg: float) -> np.ndarray:
        a = np.radians(deg)
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return xy @ (rot(-20.0) @ np.diag([across, 1.0]) @ rot(30.0)).T + [25.0, 8.0]


def test_layout_check_keeps_one_instance_seen_slanted():
    # the demo pick's survey view 4: one drill of 4 keypoints seen slanted, one keypoint on its one edge; split at a
    # whole miss over tol (0.498 > 0.4) the pick lost its pose there; the whole is split only over 1.5 x tol
    rng = np.random.default_rng(1)
    for members, pairs in (([0, 1, 2, 3], np.array([[0, 1], [0, 2], [1, 2], [2, 3]])), (list(range(6)), _chain(6)[0])):
        xy = _slant(_LAYOUT) + rng.normal(0, 0.1, (6, 2))
        ident, score = np.arange(6)[members], np.full(len(members), 0.8)
        miss = layout_error(xy[members], _views()[:, members], layout_radius(_views()), np.ones((1, len(members)), bool))
        assert 0.4 < miss[0] < 0.6
        groups = group_candidates(ident, score, pairs, np.full(len(pairs), 0.8), 0.3, 3, xy=xy[members],
                                  layouts=_views()[:, members], layout_tol=0.4)
        assert [sorted(g.vertices) for g in groups] == [list(range(len(members)))]


def test_layout_check_splits_the_merged_cans_seen_slanted():
    # the stream's merge seen 53 deg slanted: the two cans miss the views' layouts by far more than the slant does,
    # each can's three keypoints still fit a view's similarity, so it is still split
    a, b = [NOZZLE, HANDLE_TOP, FRONT_BADGE], [FILLER_CAP, SCALE_TOP, FLOWER_LABEL]
    xy = _LAYOUT.copy()
    xy[b] += [12.0, 0.0]
    xy = _slant(xy, across=0.6)
    ident, score = np.arange(6), np.array([0.9, 0.8, 0.85, 0.7, 0.75, 0.8])
    pairs = np.concatenate([_complete(a), _complete(b), [[FRONT_BADGE, FLOWER_LABEL]]])
    assert layout_error(xy, _views(), layout_radius(_views()), np.ones((1, 6), bool))[0] > 0.6
    split = group_candidates(ident, score, pairs, np.full(len(pairs), 0.8), 0.3, 3, xy=xy, layouts=_views(),
                             layout_tol=0.4)
    assert sorted(sorted(g.vertices) for g in split) == [sorted(a), sorted(b)]


def test_layout_check_is_on_by_default():
    import inspect

    from anyokp import AnyOKP
    from anyokp.grouping import LAYOUT_TOL, LAYOUT_WHOLE_FACTOR

    assert inspect.signature(AnyOKP.__init__).parameters["layout_tol"].default == LAYOUT_TOL == 0.4
    assert abs(LAYOUT_WHOLE_FACTOR * LAYOUT_TOL - 0.6) < 1e-12  # the whole split above 0.6, the parts within 0.4
