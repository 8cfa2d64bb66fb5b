"""Far-view renders (sim_scenes.far_views) and bench/far_views.py's per-keypoint scoring and miss causes."""
from __future__ import annotations

import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.far_views import main, miss_flags, parse_config, score_frame  # noqa: E402
from sim_scenes.far_views import angle_deg, direction, offset_direction, query_directions  # noqa: E402
from sim_scenes.render import surface_normals  # noqa: E402


def test_offset_directions_lie_theta_away_in_the_asked_direction():
    d0 = direction(30.0, 50.0)
    for theta in (15.0, 45.0, 60.0):
        for phi in (0.0, 90.0, 180.0, 270.0, 45.0):
            assert angle_deg(offset_direction(d0, theta, phi), d0) == pytest.approx(theta, abs=1e-9)
    up = offset_direction(d0, 20.0, 90.0)  # growing elevation, same azimuth
    assert math.degrees(math.asin(up[2])) == pytest.approx(70.0) and math.degrees(math.atan2(up[1], up[0])) == pytest.approx(30.0)
    side = offset_direction(d0, 20.0, 0.0)  # growing azimuth
    assert math.degrees(math.atan2(side[1], side[0])) > 30.0
    # 60 deg down from 50 deg elevation would be under the table: that direction is left out
    dirs = query_directions(30.0, 50.0, 60.0, 8)
    assert all(math.degrees(math.asin(d[2])) >= 12.0 for _, d in dirs) and 270.0 not in [p for p, _ in dirs]
    assert len(query_directions(30.0, 50.0, 0.0, 4)) == 1


def test_surface_normals_of_a_tilted_plane():
    K = np.array([[500.0, 0, 100], [0, 500.0, 80], [0, 0, 1]])
    h, w = 160, 200
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    # plane z = 1 + 0.5 x (camera frame): on the ray (x', y', 1) * z, z = 1 / (1 - 0.5 x'), x' = (u - cx) / f
    depth = 1.0 / (1.0 - 0.5 * (uu - K[0, 2]) / K[0, 0])
    n = surface_normals(np.array([[100.0, 80.0], [150.0, 40.0]]), depth, K)
    want = np.array([0.5, 0.0, -1.0]) / math.hypot(0.5, 1.0)  # towards the camera
    assert np.allclose(n, want[None], atol=1e-6)


def _truth(uv, visible, normal=(0, 0, 1), ray=(0, 0, 1), depth=0.5, inc=10.0):
    K = len(uv)
    return SimpleNamespace(uv=np.asarray(uv, float), visible=np.asarray(visible, bool), depth=np.full(K, depth),
                           normal_object=np.tile(normal, (K, 1)).astype(float), ray_object=np.tile(ray, (K, 1)).astype(float),
                           incidence_deg=np.full(K, inc))


def test_score_frame_counts_hits_per_instance_and_false_keypoints_on_hidden_ones():
    a = _truth([[100, 100], [200, 100], [300, 100]], [True, True, False])
    b = _truth([[100, 300], [200, 300], [300, 300]], [True, True, True])
    frame = SimpleNamespace(instances=[a, b])
    det = SimpleNamespace(instances=[SimpleNamespace(keypoints={0: (101, 100), 1: (199, 102), 2: (302, 99)}),
                                     SimpleNamespace(keypoints={0: (100, 301), 1: (296, 300), 2: (300, 300)})])
    m, hits, (fp_hidden, fp_other) = score_frame(det, frame, np.arange(3), 640, 3, 32.0)
    assert hits[0].tolist() == [True, True, False] and hits[1].tolist() == [True, False, True]
    assert fp_hidden == 1  # instance a's keypoint 2 is hidden, yet predicted where it projects
    assert fp_other == 1  # instance b's keypoint 1 predicted on its keypoint 2
    assert m["tp_kp"] == 4 and m["n_gt_kp"] == 5 and m["n_pred_kp"] == 6


def test_miss_flags_name_the_face_slant_scale_and_ray():
    sup = SimpleNamespace(truth=_truth([[0, 0]], [True]))
    same = miss_flags(0, _truth([[0, 0]], [True]), [sup], [np.array([True])])
    assert same == {"other face": False, "slant": False, "scale": False, "view ray > 30": False, "none of these": True}
    q = _truth([[0, 0]], [True], normal=(1, 0, 0), ray=(0, math.sin(1.0), math.cos(1.0)), depth=0.25, inc=75.0)
    f = miss_flags(0, q, [sup], [np.array([True])])
    assert f == {"other face": True, "slant": True, "scale": True, "view ray > 30": True, "none of these": False}


def test_configurations_parse():
    assert parse_config("card") == ("card", (1.0,), ())
    assert parse_config("one+0.75@0.7") == ("one", (1.0, 0.75), ((0.7, 1.0), (1.0, 0.7)))
    from anyokp.errors import AnyOKPError

    with pytest.raises(AnyOKPError, match="use one or card"):
        parse_config("three")
    assert parse_config("onboarded") == ("onboarded", (1.0,), ())


def test_onboarded_configuration_needs_its_folder_and_cards(tmp_path, capsys):
    assert main(["--configs", "one,onboarded"]) == 2
    assert "needs --onboarded DIR" in capsys.readouterr().err
    assert main(["--objects", "hammer", "--onboarded", str(tmp_path)]) == 2
    assert "no onboarded card for 'hammer'" in capsys.readouterr().err


@pytest.mark.slow
def test_far_view_render_of_a_box_sees_its_top_face_from_the_asked_angle():
    from sim_scenes.far_views import render_queries, render_supports

    (sup,) = render_supports("paper_box")
    assert sup.truth.view_angle_deg == pytest.approx(0.0, abs=0.5) and sup.truth.visible.sum() >= 3
    f0, f60 = render_queries("paper_box", 3, bins_deg=(0, 60), per_bin=1, zero_frames=1)
    assert (f0.bin_deg, f60.bin_deg) == (0.0, 60.0)
    for t in f0.instances:
        assert t.view_angle_deg < 15.0  # the two boxes stand apart: a few degrees of parallax
    for t in f60.instances:
        assert abs(t.view_angle_deg - 60.0) < 15.0
    # the four corner marks lie on the box's top face (normal +z), side_logo on its +y side, wherever they are seen
    seen = [(t, k) for f in (f0, f60) for t in f.instances for k in np.flatnonzero(t.visible)]
    assert len(seen) >= 6
    for t, k in seen:
        assert t.normal_object[k] @ ([0, 0, 1] if k < 4 else [0, 1, 0]) > 0.9
