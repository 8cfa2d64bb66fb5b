"""View selection (anyokp.view_select): the ranking finds the view a query is turned like, the kept views are searched
exactly as a copy holding only them would be, and detect() with k >= the views is the full search."""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from anyokp import AnyOKP  # noqa: E402
from anyokp.errors import AnyOKPError  # noqa: E402
from anyokp.matching import best_prototypes, best_prototypes_reference  # noqa: E402
from anyokp import view_select  # noqa: E402
from anyokp.types import Detection, Instance  # noqa: E402
from anyokp.view_select import TrackPrior, held_views, parse_views, select_views, view_votes  # noqa: E402
from photo_scenes import NAMES, support_scene  # noqa: E402

ROTATIONS = (0.0, 90.0, 180.0, -90.0)


@pytest.fixture(scope="module")
def turned():
    """A model with views turned 0, 90, 180, -90 deg, its prototypes and the support image."""
    okp = AnyOKP("effnet_lite0", device="cpu", rotations=ROTATIONS)
    s, kps = support_scene()
    return okp, okp.learn(s, kps, NAMES), s


def test_parse_views():
    assert parse_views("all") is None and parse_views(None) is None
    assert parse_views("3") == 3 and parse_views(5) == 5
    for bad in ("0", "-2", "many"):
        with pytest.raises(AnyOKPError, match="--views"):
            parse_views(bad)


@pytest.mark.parametrize("turn", [0, 1, 2, 3])
def test_the_view_turned_like_the_query_ranks_first(turned, turn):
    """The support itself turned by 90 deg steps (exact turns of the image): its own view gets the most votes."""
    okp, protos, s = turned
    q = np.ascontiguousarray(np.rot90(s, k=turn))  # counter-clockwise, as the views' rotations
    z, o, _ = okp.features(q)
    votes = view_votes(z, o, protos)
    want = turn  # ROTATIONS[turn] is 90 * turn wrapped to (-180, 180]
    assert int(np.argmax(votes)) == want, votes
    assert select_views(z, o, protos, 1, extra=0) == [want]
    assert select_views(z, o, protos, 1) == [want]  # every identity's best view is that one: nothing added
    assert select_views(z, o, protos, 9) == [0, 1, 2, 3]


@pytest.mark.parametrize("fused", [True, False])
def test_kept_views_are_searched_as_a_copy_of_them_would_be(turned, fused):
    okp, protos, s = turned
    q = cv2.resize(np.ascontiguousarray(np.rot90(s)), (640, 480))
    z, _, _ = okp.features(q)
    keep = [1, 3]
    sub = protos.select_views(keep)
    G2 = z.shape[-1] ** 2
    search = best_prototypes if fused else best_prototypes_reference
    with torch.inference_mode():
        if fused:
            i_in, s_in = search(protos.support_features, z, True, protos.support_sq_norms, protos.support_boxes,
                                views=keep)
            i_sub, s_sub = search(sub.support_features, z, True, sub.support_sq_norms, sub.support_boxes)
        else:
            i_in, s_in = search(protos.support_features, z, True, protos.support_boxes, protos.support_sq_norms,
                                views=keep)
            i_sub, s_sub = search(sub.support_features, z, True, sub.support_boxes, sub.support_sq_norms)
    mapped = torch.as_tensor(keep)[i_sub // G2] * G2 + i_sub % G2
    assert torch.equal(i_in, mapped)
    assert torch.allclose(s_in, s_sub)


def test_detect_with_enough_views_is_the_full_search(turned):
    okp, protos, s = turned
    q = np.ascontiguousarray(np.rot90(s, k=1))
    full = AnyOKP("effnet_lite0", device="cpu", views="all").detect(q, protos)
    same = AnyOKP("effnet_lite0", device="cpu", views=4).detect(q, protos)
    assert full.views is None and same.views is None
    assert np.array_equal(full.candidates, same.candidates)
    two = AnyOKP("effnet_lite0", device="cpu", views=2).detect(q, protos)
    assert len(two.views) == 2 and 1 in two.views
    assert set(two.candidate_views.tolist()) <= set(two.views)
    # the view the query is turned like finds every keypoint of the one instance, as the full search does
    assert len(two.instances) == len(full.instances) == 1
    assert set(two.instances[0].keypoints) == set(full.instances[0].keypoints) == {0, 1, 2, 3}



def test_detect_with_the_layout_check_keeps_the_turned_instance_whole(turned):
    okp, protos, s = turned
    q = np.ascontiguousarray(np.rot90(s, k=1))
    off = AnyOKP("effnet_lite0", device="cpu", views="all", layout_tol=None).detect(q, protos)
    on = AnyOKP("effnet_lite0", device="cpu", views="all", layout_tol=0.4).detect(q, protos)
    assert np.array_equal(on.candidates, off.candidates)
    assert [i.keypoints for i in on.instances] == [i.keypoints for i in off.instances]
    assert set(on.instances[0].keypoints) == {0, 1, 2, 3}

class _Protos:
    """What select_views reads of a Prototypes when the peaks are given."""

    def __init__(self, n_views: int, n_kp: int) -> None:
        self.n_views, self.n_kp = n_views, n_kp


def test_each_identitys_best_view_is_added_to_the_top_k(monkeypatch):
    """Identities 0 and 1 vote for view 2 (1.7 in all), identity 2 for view 5 (0.3) and view 4 (0.2): k = 1 keeps
    view 2 and adds identity 2's best, view 5; at most `extra` views are added, none when extra = 0."""
    peaks = (np.array([0, 1, 2, 2]), np.array([2, 2, 5, 4]), np.array([0.9, 0.8, 0.3, 0.2]), np.zeros(0, int))
    monkeypatch.setattr(view_select, "_peaks", lambda *a, **k: peaks)
    p = _Protos(6, 3)
    assert select_views(None, None, p, 1) == [2, 5]
    assert select_views(None, None, p, 1, extra=0) == [2]
    assert select_views(None, None, p, 2) == [2, 5]  # view 5 is already among the top 2
    assert select_views(None, None, p, 6) == list(range(6))


def _detection(views_of: dict[int, int]) -> Detection:
    """Two instances of keypoints 0-2; candidate c's best view is views_of[c] (candidates 6, 7 are not grouped)."""
    cands = np.array([[k, 10.0 * k + 100 * i, 5.0, 0.9] for i in range(2) for k in range(3)] +
                     [[0, 300.0, 300.0, 0.5], [1, 310.0, 300.0, 0.5]])
    insts = [Instance({k: (10.0 * k + 100 * i, 5.0) for k in range(3)}, 0.9, id=i) for i in range(2)]
    return Detection(insts, cands, 640, 480, ["a", "b", "c"], "test",
                     candidate_views=np.array([views_of.get(c, 9) for c in range(8)]))


def test_held_views_are_those_of_the_grouped_keypoints_most_held_first():
    det = _detection({0: 4, 1: 4, 2: 1, 3: 4, 4: 7, 5: 7, 6: 3, 7: 3})
    assert held_views(det) == [4, 7, 1]  # 3 keypoints, 2, 1; view 3 only held ungrouped candidates
    assert held_views(Detection([], np.zeros((0, 4)), 640, 480, ["a"], "test")) == []


def test_track_prior_ranks_afresh_every_n_frames_and_when_nothing_was_held():
    prior = TrackPrior(every=3)
    det = _detection({c: 2 for c in range(6)})
    seen = []
    for _ in range(7):
        seen.append(prior.next())
        prior.update(det)
    assert seen == [None, [2], [2], None, [2], [2], None]
    prior.update(Detection([], np.zeros((0, 4)), 640, 480, ["a"], "test"))
    assert prior.next() is None


def test_detect_with_prior_views_searches_them_only(turned):
    okp, protos, s = turned
    q = np.ascontiguousarray(np.rot90(s, k=1))
    sel = AnyOKP("effnet_lite0", device="cpu", views=2)
    ranked = sel.detect(q, protos)
    held = held_views(ranked)
    assert held[0] == 1
    det = sel.detect(q, protos, prior_views=held)
    assert det.views == sorted(held[:2]) and set(det.candidate_views.tolist()) <= set(det.views)
    assert [i.keypoints for i in det.instances] == [i.keypoints for i in ranked.instances]
    assert sel.detect(q, protos, prior_views=[3]).views == [3]


def test_tracked_stream_searches_the_views_held_in_the_last_frame(tmp_path):
    """A stand-in detector that selects views: frame 0 and every RERANK_EVERY-th are ranked, the others get the
    views that held the last frame's keypoints; without --track, never."""
    from test_stream import MarkerDetector, write_video

    from anyokp import stream
    from anyokp.track import TrackerConfig

    path = tmp_path / "v.avi"
    write_video(path, 8)

    class Selecting(MarkerDetector):
        views = 2

        def __init__(self):
            super().__init__()
            self.priors = []

        def detect(self, rgb, protos, prior_views=None):
            self.priors.append(prior_views)
            det = super().detect(rgb, protos)
            rows = [[k, u, v, 1.0] for inst in det.instances for k, (u, v) in inst.keypoints.items()]
            cands = np.array(rows).reshape(-1, 4)
            return Detection(det.instances, cands, det.width, det.height, det.names, det.backbone,
                             candidate_views=np.full(len(cands), 3))

    for track in (TrackerConfig(), None):
        d = Selecting()
        src = stream.open_source(str(path))
        try:
            stream.run_stream(src, d, None, status_every=0, track=track)
        finally:
            src.close()
        want = [None if track is None or i % view_select.RERANK_EVERY == 0 else [3] for i in range(8)]
        assert d.priors == want


def test_binned_at_is_binned_vectors_at_the_map_edges_too():
    from anyokp.prototypes import binned_vectors

    z = torch.randn(5, 12, 10, generator=torch.Generator().manual_seed(0))
    ys, xs = torch.tensor([0, 11, 6, 2, 11]), torch.tensor([0, 9, 4, 9, 0])
    assert torch.allclose(view_select.binned_at(z, ys, xs), binned_vectors(z, ys, xs), atol=1e-6)


def test_each_peak_is_compared_with_its_own_identitys_columns_only():
    g = torch.Generator().manual_seed(1)
    w = torch.randn(3, 7, 4, generator=g)  # 3 identities, 7 columns each
    q = torch.randn(5, 4, generator=g)
    kk = torch.tensor([0, 0, 1, 2, 2])
    out = view_select._per_identity(q, kk, view_select._slots(kk), w, 2)
    assert view_select._slots(kk).tolist() == [0, 1, 0, 0, 1]
    assert torch.allclose(out, torch.stack([w[k] @ q[i] for i, k in enumerate(kk.tolist())]), atol=1e-6)


def test_the_ranking_index_holds_unit_prototypes_and_marks_the_absent(turned):
    _, protos, _ = turned
    idx = view_select.view_index(protos)
    norms = idx.prototypes.norm(dim=2)
    assert torch.allclose(norms[~idx.absent], torch.ones(1), atol=1e-5) and bool((norms[idx.absent] == 0).all())
    assert idx.absent.shape == (protos.n_kp, protos.n_views * 5)


def test_a_candidate_another_identitys_prototype_matches_better_is_dropped(turned):
    _, protos, _ = turned
    G = protos.support_features.shape[-1]
    z = protos.support_features[0]
    cells = protos.prototype_index[0, :, 0]
    k = int(torch.nonzero(cells >= 0)[0])
    y, x = divmod(int(cells[k]), G)
    j = (k + 1) % protos.n_kp
    cands = torch.tensor([[k, x + 0.5, y + 0.5, 0.9], [j, x + 0.5, y + 0.5, 0.9]])
    # on k's own prototype pixel, labelled k it stands; labelled j, k's prototype (similarity 1) beats j's best
    assert view_select.own_identity(z, cands, protos).tolist() == [True, False]
    assert view_select.own_identity(z, cands, protos, margin=2.0).tolist() == [True, True]
    assert view_select.own_identity(z, cands[:0], protos).shape == (0,)


def test_peak_cells_are_the_cells_within_the_radius():
    m = view_select.peak_cells(np.array([0, 5 * 10 + 5]), 10, 2).view(10, 10)
    want = torch.zeros(10, 10, dtype=torch.bool)
    want[:3, :3] = True
    want[3:8, 3:8] = True
    assert torch.equal(m, want)


def test_the_selected_search_runs_at_the_cells_near_the_peaks_and_finds_the_same_instance(turned, monkeypatch):
    okp, protos, s = turned
    q = np.ascontiguousarray(np.rot90(s, k=1))
    z, o, _ = okp.features(q)
    with torch.inference_mode():  # a card of few views searches every cell by default
        assert view_select.select(z, o, protos, 2)[1] is None and view_select.search_cells(z, o, protos) is None
    monkeypatch.setattr(view_select, "PEAK_CELLS_MIN_VIEWS", 2)
    with torch.inference_mode():
        views, cells = view_select.select(z, o, protos, 2)
        assert views == select_views(z, o, protos, 2)
        assert cells is not None and 0 < int(cells.sum()) < cells.numel()
        assert view_select.select(z, o, protos, 4) == ([0, 1, 2, 3], None)  # every view: every cell
        assert view_select.select(z, o, protos, 2, radius=-1)[1] is None
        again = view_select.search_cells(z, o, protos)  # the first step alone gives the same cells
        assert torch.equal(again, cells)
    sel = AnyOKP("effnet_lite0", device="cpu", views=2)
    near = sel.detect(q, protos)
    monkeypatch.setattr(view_select, "QUERY_RADIUS", -1)  # the whole map
    whole = sel.detect(q, protos)
    assert near.views == whole.views
    assert [i.keypoints for i in near.instances] == [i.keypoints for i in whole.instances]


def test_few_threads_restores_the_thread_count_once_nested():
    from anyokp import pipeline

    n = torch.get_num_threads()
    with pipeline.few_threads():
        assert torch.get_num_threads() == min(n, pipeline.SMALL_OP_THREADS)
        with pipeline.few_threads():
            assert torch.get_num_threads() == min(n, pipeline.SMALL_OP_THREADS)
        assert torch.get_num_threads() == min(n, pipeline.SMALL_OP_THREADS)
    assert torch.get_num_threads() == n
    with pipeline.few_threads(torch.device("cuda")):  # another device: left as set
        assert torch.get_num_threads() == n


def test_stream_table_lists_each_settings_stage_medians():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from bench.view_selection import STREAM_STAGES, stream_table

    stages = {k: float(i) for i, k in enumerate(STREAM_STAGES)}
    run = {"views_mean": 3.25, "fps_median": 1.5, "latency_median_ms": 400.0, "latency_p95_ms": 900.0,
           "cpu_ms_median": 250.4, "R_KP": 0.6,
           "P_KP": 0.7, "R_INS": 0.5, "P_INS": 0.6, "merged": 1, "instances": 24, "stage_median_ms": stages}
    res = {"object": "can", "frames": 8, "size": "640x480", "views": 32, "load": 1.0,
           "runs": {"all": dict(run, stage_median_ms={k: 10.0 * v for k, v in stages.items()}), "8": run}}
    lines = stream_table(res).splitlines()
    assert "| 8 | 3.2 | 1.50 | 400 | 900 | 250 | 0.600 | 0.700 | 0.500 | 0.600 | 1 / 24 |" in lines
    head = lines.index("| --views | " + " | ".join(STREAM_STAGES) + " |")
    assert lines[head + 2] == "| all | " + " | ".join(f"{10 * i}" for i in range(len(STREAM_STAGES))) + " |"
    assert lines[head + 3] == "| 8 | " + " | ".join(str(i) for i in range(len(STREAM_STAGES))) + " |"
