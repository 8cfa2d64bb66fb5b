"""Drawings: deterministic, identity colours at keypoint pixels, instance colours on edges, heat map sizes."""
import numpy as np
import pytest

from anyokp import viz
from anyokp.errors import AnyOKPError
from anyokp.types import Detection, Instance

H, W = 480, 640
NAMES = ["tip", "chuck", "trigger", "handle"]


def _background() -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    return np.stack([xx * 255 // W, yy * 255 // H, np.full_like(xx, 90)], -1).astype(np.uint8)


def _detection(edges=((0, 1), (1, 2), (2, 3))) -> Detection:
    a = Instance({0: (100, 100), 1: (200, 110), 2: (210, 220), 3: (120, 230)}, 0.9, edges=list(edges), id=0)
    b = Instance({0: (400, 120), 1: (520, 130), 3: (420, 300)}, 0.6, id=1)
    cand = np.array([[0, 100, 100, 0.9], [1, 200, 110, 0.8], [2, 600, 400, 0.2]], float)
    act = np.linspace(-1, 1, 64 * 64).reshape(64, 64)
    return Detection([a, b], cand, W, H, NAMES, "test", objectness=act)


def test_draw_detection_is_deterministic_and_leaves_input_alone():
    img, det = _background(), _detection()
    before = img.copy()
    out1, out2 = viz.draw_detection(img, det), viz.draw_detection(img, det)
    assert out1.shape == img.shape and out1.dtype == np.uint8
    assert np.array_equal(out1, out2)
    assert np.array_equal(img, before)
    assert not np.array_equal(out1, img)


def test_keypoint_pixels_have_identity_colours():
    det = _detection()
    out = viz.draw_detection(_background(), det, names=True)
    for inst in det.instances:
        for k, (u, v) in inst.keypoints.items():
            assert tuple(out[int(v), int(u)]) == viz.identity_color(k)
            assert tuple(out[int(v), int(u) + 2]) == viz.identity_color(k)  # a disc, not a single pixel
    assert len({viz.identity_color(k) for k in range(len(viz.IDENTITY_PALETTE))}) == len(viz.IDENTITY_PALETTE)


def test_edges_are_drawn_in_instance_colour():
    det = _detection()
    out = viz.draw_detection(_background(), det, names=False)
    # midpoint of instance 0's given edge (1, 2)
    assert tuple(out[165, 205]) == viz.instance_color(0)
    # instance 1 has no edges: a spanning tree is drawn; (0, 1) is its shortest pair
    assert tuple(out[125, 460]) == viz.instance_color(1)
    # no edge (0, 2) for instance 0 was asked for: its midpoint stays background
    assert np.array_equal(out[160, 155], _background()[160, 155])


def test_spanning_tree_of_a_line_links_neighbours():
    pts = np.array([[0, 0], [30, 0], [10, 0], [20, 0]], float)
    assert viz.spanning_tree(pts) == [(0, 2), (1, 3), (2, 3)]
    assert viz.spanning_tree(pts[:1]) == []


def test_draw_support_and_side_by_side():
    sup = _background()[:240, :320]
    kps = np.array([[50, 60], [150, 70], [200, 180], [60, 200]], float)
    out = viz.draw_support(sup, kps, NAMES)
    for k, (u, v) in enumerate(kps):
        assert tuple(out[int(v), int(u)]) == viz.identity_color(k)
    sbs = viz.side_by_side(sup, kps, NAMES, _background(), _detection())
    # support scaled 2x to the query height, a separator, then the query
    assert sbs.shape[0] == H and sbs.shape[1] == 640 + 8 + W
    assert tuple(sbs[120, 100]) == viz.identity_color(0)
    assert tuple(sbs[100, 640 + 8 + 100]) == viz.identity_color(0)
    with pytest.raises(AnyOKPError, match="names"):
        viz.draw_support(sup, kps, NAMES[:2])


def test_activation_heat_map_size_and_orientation():
    img = _background()
    act = -np.ones((64, 64))
    act[:8, :8] = 1.0  # top-left corner active
    out = viz.draw_activation(img, act)
    assert out.shape == img.shape and out.dtype == np.uint8
    heat = viz.activation_heat(act, W, H)
    assert heat.shape == (H, W)
    assert heat[5, 5] > 0.99 and heat[-5, -5] < 0.01
    # the 64x64 map covers the 640x640 square padded at the bottom: row 479 is map row 47
    centre = viz.activation_heat(act, W, H, pad="center")
    assert centre[5, 5] < 0.01  # the top 80 rows of the padded square are cut away
    with pytest.raises(AnyOKPError, match="2-D"):
        viz.draw_activation(img, np.zeros(64))


def test_draw_candidates_rings_by_identity():
    det = _detection()
    out = viz.draw_candidates(_background(), det.candidates)
    st = viz._style(out.shape)
    r = st["radius"] + 1
    for k, u, v, _ in det.candidates:
        assert tuple(out[int(v), int(u) + r]) == viz.identity_color(int(k))
    assert np.array_equal(viz.draw_candidates(_background(), np.zeros((0, 4))), _background())
    with pytest.raises(AnyOKPError, match=r"\(M, 4\)"):
        viz.draw_candidates(_background(), np.zeros((3, 3)))


def test_scale_detection_scales_pixels():
    d = viz.scale_detection(_detection(), 0.5)
    assert d.instances[0].keypoints[1] == (100, 55)
    assert d.candidates[0, 1] == 50 and d.width == 320
