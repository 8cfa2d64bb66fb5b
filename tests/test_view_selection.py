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
from anyokp.view_select import parse_views, select_views, view_votes  # noqa: E402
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
    assert select_views(z, o, protos, 1) == [want]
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
