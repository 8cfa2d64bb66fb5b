"""Support views (anyokp.views): rotated copies of the one support image learned as extra prototypes."""
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from anyokp import AnyOKP, AnyOKPError, Prototypes
from anyokp.matching import best_prototypes, best_prototypes_reference
from anyokp.metrics import image_metrics, mean_metrics
from anyokp.views import normalise_rotations, normalise_scales, parse_rotations, parse_scales, rotate_support

sys.path.insert(0, str(Path(__file__).parent))
from photo_scenes import KEYPOINTS, NAMES, _background, _paste, object_crop, support_scene  # noqa: E402


def test_rotations_are_normalised_with_the_clicked_view_first():
    assert normalise_rotations(None) == (0.0,)
    assert normalise_rotations([45, -45, 0, 405, 180, -180]) == (0.0, 45.0, -45.0, 180.0)
    assert parse_rotations("0,-30, 30") == (0.0, -30.0, 30.0)
    with pytest.raises(AnyOKPError, match="comma-separated"):
        parse_rotations("0,abc")
    with pytest.raises(AnyOKPError, match="finite"):
        normalise_rotations([float("nan")])
    with pytest.raises(AnyOKPError, match="at most 16"):
        normalise_rotations(range(0, 360, 10))


def test_rotate_support_moves_image_and_keypoints_together():
    rgb = np.zeros((120, 200, 3), np.uint8)
    kps = np.array([[100.0, 30.0], [140.0, 60.0], [60.0, 60.0]])
    for u, v in kps:
        cv2.circle(rgb, (int(u), int(v)), 3, (255, 255, 255), -1)
    mask = np.zeros((120, 200), bool)
    mask[30:91, 60:141] = True  # centroid (100, 60)
    out, uv, m, inside = rotate_support(rgb, kps, mask, 90.0)
    # counter-clockwise on screen about (100, 60): (100, 30) -> (70, 60), (140, 60) -> (100, 20), (60, 60) -> (100, 100)
    assert np.allclose(uv, [[70.0, 60.0], [100.0, 20.0], [100.0, 100.0]], atol=1e-6) and inside.all()
    for u, v in uv:
        assert out[int(round(v)), int(round(u))].min() > 200  # the dots went with their keypoints
    assert m.sum() == pytest.approx(mask.sum(), rel=0.05)
    # no mask: about the keypoints' centroid (52.5, 32.5); (100, 60) -> (80, -15) leaves the image: no prototype there
    _, uv, _, inside = rotate_support(rgb, np.array([[5.0, 5.0], [100.0, 60.0]]), None, 90.0)
    assert np.allclose(uv[0], [25.0, 80.0]) and inside.tolist() == [True, False]


def test_view_stack_search_is_the_best_view_per_query_pixel():
    g = torch.Generator().manual_seed(0)
    zs = torch.randn(3, 16, 64, 64, generator=g)
    zq = torch.randn(16, 64, 64, generator=g)
    idx, sim = best_prototypes(zs, zq, True)
    per = [best_prototypes(zs[v], zq, True) for v in range(3)]
    sims = torch.stack([s for _, s in per])
    best_v = sims.argmax(0)
    assert torch.allclose(sim, sims.max(0).values)
    assert torch.equal(idx // 4096, best_v) and torch.equal(idx % 4096, torch.stack([i for i, _ in per]).gather(0, best_v[None])[0])
    ridx, _ = best_prototypes_reference(zs, zq, True)
    assert (ridx == idx).float().mean() > 0.999


@pytest.mark.parametrize("pooled_by_matmul", [True, False])
def test_cropped_views_search_exactly_their_box_interior(monkeypatch, pooled_by_matmul):
    """The crop's binned cosines equal the full map's on the searched pixels (both Gram routes), and nothing
    outside them is ever returned."""
    import anyokp.matching as M

    g = torch.Generator().manual_seed(1)
    zs = torch.randn(3, 16, 64, 64, generator=g)
    zq = torch.randn(16, 64, 64, generator=g)
    boxes = torch.tensor([[0, 64, 0, 64], [10, 40, 20, 58], [30, 64, 0, 25]])
    real = M.binned_numerator
    monkeypatch.setattr(M, "binned_numerator", lambda *a, **k: real(*a, **k, pooled_by_matmul=pooled_by_matmul))
    idx, sim = best_prototypes(zs, zq, True, None, boxes)
    ridx, rsim = best_prototypes_reference(zs, zq, True, boxes)
    assert (idx == ridx).float().mean() > 0.999 and torch.allclose(sim, rsim, atol=1e-5)
    v, pix = idx // 4096, idx % 4096
    y, x = pix // 64, pix % 64
    for view, (y0, y1, x0, x1) in enumerate(boxes.tolist()):
        sel = v == view
        valid = torch.zeros(64, 64, dtype=torch.bool)
        valid[y0:y1, x0:x1] = M.crop_valid((y0, y1, x0, x1), 64, 64)
        assert valid[y[sel], x[sel]].all()
    assert not M.crop_valid((10, 40, 20, 58), 64, 64)[:4].any() and M.crop_valid((10, 40, 20, 58), 64, 64)[4, 4:-4].all() and M.crop_valid((30, 64, 0, 25), 64, 64)[-1, 0]


def _rotated_query(seed: int, angle: float):
    """Two copies of the support object turned by +angle and -angle, with their GT keypoints."""
    rng = np.random.default_rng(seed)
    canvas = _background("brick.png", (0.9, 0.7, 0.55), (640, 480))
    gt = []
    for (cx, cy), a in zip([(170, 240), (470, 240)], (angle, -angle)):
        M = _paste(canvas, object_crop(), (cx, cy), a, 0.8, rng.uniform(0.8, 1.2), 1.0, (1, 1, 1))
        uv = KEYPOINTS @ M[:, :2].T + M[:, 2]
        gt.append({k: (float(u), float(v)) for k, (u, v) in enumerate(uv)})
    return canvas, gt


@pytest.mark.slow
def test_rotated_views_find_objects_turned_70_degrees(tmp_path):
    """Measured: one view R_KP 0.62 / R_INS 0.50 on these queries, views 0,+-45 1.0 / 1.0."""
    s, kps = support_scene()
    scores = {}
    for rots in [(0.0,), (0.0, -45.0, 45.0)]:
        okp = AnyOKP("effnet_lite0", device="cpu", rotations=rots)
        protos = okp.learn(s, kps, NAMES)
        if len(rots) > 1:  # the views survive the .okp round trip
            protos = Prototypes.load(protos.save(tmp_path / "cat.okp"))
            assert protos.n_views == 3 and protos.rotations == [0.0, -45.0, 45.0]
        rows = []
        for seed in range(3):
            q, gt = _rotated_query(seed, 70.0)
            det = okp.detect(q, protos)
            rows.append(image_metrics([i.keypoints for i in det.instances], gt, 4, 640))
        scores[len(rots)] = mean_metrics(rows)
    assert scores[3]["R_KP"] >= 0.95 and scores[3]["R_INS"] >= 0.95 and scores[3]["P_INS"] >= 0.95
    assert scores[3]["R_KP"] > scores[1]["R_KP"] + 0.2


def test_version_1_files_load_as_one_view(tmp_path):
    from safetensors.torch import load_file, save_file

    okp = AnyOKP("effnet_lite0", device="cpu")
    s, kps = support_scene()
    protos = okp.learn(s, kps, NAMES)
    path = protos.save(tmp_path / "v2.okp")
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        header = json.loads(f.metadata()["anyokp"])
    tensors = load_file(str(path))
    for k in ("support_features", "support_sq_norms", "prototype_index", "keypoint_prototypes", "edge_prototypes"):
        tensors[k] = tensors[k][0].contiguous()
    header["version"] = 1
    del header["meta"]["rotations"]
    save_file(tensors, str(tmp_path / "v1.okp"), metadata={"anyokp": json.dumps(header)})
    old = Prototypes.load(tmp_path / "v1.okp")
    assert old.n_views == 1 and old.rotations == [0.0]
    a, b = okp.detect(s, old), okp.detect(s, protos)
    assert np.array_equal(a.candidates, b.candidates)


def test_edge_threshold_steps_up_for_several_views_unless_given():
    from anyokp.pipeline import TAU_E_DEFAULT, TAU_E_MULTIVIEW_STEP

    okp = AnyOKP("effnet_lite0", device="cpu")
    assert okp.edge_threshold(1) == TAU_E_DEFAULT["effnet_lite0"]
    assert okp.edge_threshold(3) == pytest.approx(TAU_E_DEFAULT["effnet_lite0"] + TAU_E_MULTIVIEW_STEP)
    assert AnyOKP("effnet_lite0", device="cpu", tau_e=0.3).edge_threshold(3) == 0.3


def test_a_keypoint_turned_out_of_the_image_has_no_prototype_in_that_view():
    s, kps = support_scene()
    kps = np.vstack([kps, [[2.0, 2.0]]])  # a corner keypoint: turning about the object centre pushes it out
    okp = AnyOKP("effnet_lite0", device="cpu", rotations=(0.0, 45.0))
    protos = okp.learn(s, kps, NAMES + ["corner"])
    assert (protos.prototype_index[0, 4] >= 0).any() and (protos.prototype_index[1, 4] < 0).all()
    assert (protos.prototype_index[1, :4] >= 0).any(dim=1).all()
    ident = protos.proto_identity().reshape(2, -1)
    assert (ident[0] == 4).any() and not (ident[1] == 4).any()
    lost = [e for e, (k, l) in enumerate(protos.edges.tolist()) if 4 in (k, l)]
    assert lost and protos.edge_prototypes[1, lost].abs().max() == 0 and protos.edge_prototypes[0, lost].abs().max() > 0
    y0, y1, x0, x1 = protos.support_boxes[1].tolist()
    assert 0 <= y0 < y1 <= 64 and 0 <= x0 < x1 <= 64 and (y1 - y0) * (x1 - x0) < 64 * 64


def test_scales_are_normalised_with_the_image_as_given_first():
    assert normalise_scales(None) == (1.0,) and normalise_scales([]) == (1.0,)
    assert normalise_scales([0.75, 1.0, 0.75]) == (1.0, 0.75)
    assert parse_scales("1, 0.75,0.5") == (1.0, 0.75, 0.5)
    for bad, msg in [("0", "between 0.25 and 4"), ("1,x", "comma-separated"), ("0.3,0.4,0.5,0.6,0.7", "at most 4"),
                     ("nan", "between")]:
        with pytest.raises(AnyOKPError, match=msg):
            parse_scales(bad)


def small_query(seed: int, scale: float):
    """2-3 copies pasted at `scale` (the support's copy is at 0.9: about half its size), turned +-10 deg, on brick."""
    rng = np.random.default_rng(seed)
    canvas = _background("brick.png", (0.8, 0.75, 0.7), (640, 480))
    gt = []
    for c in [(170, 150), (470, 170), (320, 360)][: 2 + seed % 2]:
        M = _paste(canvas, object_crop(), c, float(rng.uniform(-10, 10)), scale, 1.0, 1.0, (1, 1, 1))
        uv = KEYPOINTS @ M[:, :2].T + M[:, 2]
        gt.append({k: tuple(uv[k]) for k in range(4)})
    return canvas, gt


@pytest.mark.slow
def test_scaled_copies_find_objects_seen_half_as_large(tmp_path):
    """Measured: the support alone R_KP 0.75 / 0.82 at query scales 0.5 / 0.42; with a 0.6 copy 1.0 / 1.0."""
    s, kps = support_scene()
    scores = {}
    for scales in [(1.0,), (1.0, 0.6)]:
        okp = AnyOKP("effnet_lite0", device="cpu", scales=scales)
        protos = okp.learn(s, kps, NAMES)
        if len(scales) > 1:  # the copy's keypoints are scaled about the object's centre, and survive the round trip
            c = kps.mean(axis=0)
            assert np.allclose(protos.meta["views"][1]["keypoints"], c + 0.6 * (kps - c), atol=1e-6)
            protos = Prototypes.load(protos.save(tmp_path / "cat.okp"))
            assert protos.n_views == 2 and protos.scales == [1.0, 0.6] and protos.rotations == [0.0, 0.0]
        rows = []
        for seed in range(3):
            q, gt = small_query(seed, 0.5)
            rows.append(image_metrics([i.keypoints for i in okp.detect(q, protos).instances], gt, 4, 640))
        scores[len(scales)] = mean_metrics(rows)
    assert scores[2]["R_KP"] >= 0.95 and scores[2]["P_KP"] >= 0.95 and scores[2]["R_INS"] >= 0.95
    assert scores[2]["R_KP"] > scores[1]["R_KP"] + 0.15


def test_select_views_keeps_the_views_asked_and_the_perception_splits_survey_from_servo(tmp_path):
    """The views turned by at most 45 deg of a (0, -45, 45, 180) learn are the (0, -45, 45) learn itself; the pick's
    Perception detects with all four in the survey and with those three in the servo's close looks."""
    from types import SimpleNamespace

    from robot.perception.perceive import Perception

    s, kps = support_scene()
    all4 = AnyOKP("effnet_lite0", device="cpu", rotations=(0.0, -45.0, 45.0, 180.0)).learn(s, kps, NAMES)
    three = AnyOKP("effnet_lite0", device="cpu", rotations=(0.0, -45.0, 45.0)).learn(s, kps, NAMES)
    assert all4.turned_at_most(45) == [0, 1, 2]
    sub = Prototypes.load(all4.select_views(all4.turned_at_most(45)).save(tmp_path / "sub.okp"))
    assert sub.n_views == 3 and sub.rotations == [0.0, -45.0, 45.0] and len(sub.meta["views"]) == 3
    for k in ("support_features", "prototype_index", "keypoint_prototypes", "edge_prototypes", "support_boxes"):
        assert torch.allclose(getattr(sub, k).float(), getattr(three, k).float()), k
    assert torch.equal(sub.edges, three.edges)
    with pytest.raises(AnyOKPError, match="not among the 4 support views"):
        all4.select_views([0, 4])
    card = SimpleNamespace(keypoint_names=NAMES, keypoints_3d=np.zeros((len(NAMES), 3)))
    cam = SimpleNamespace(width=640, height=480)
    p = Perception(None, all4, card, cam, np.eye(4))
    assert p.survey_protos.n_views == 4 and p.protos.n_views == 3
    assert Perception(None, three, card, cam, np.eye(4)).protos is three


def test_tilt_support_foreshortens_about_the_centre_and_tilted_views_keep_names():
    from anyokp.views import SupportView, normalise_tilts, tilt_support, tilted_views

    rgb = np.zeros((120, 200, 3), np.uint8)
    kps = np.array([[100.0, 30.0], [140.0, 60.0], [190.0, 60.0]])
    for u, v in kps:
        cv2.circle(rgb, (int(u), int(v)), 3, (255, 255, 255), -1)
    mask = np.zeros((120, 200), bool)
    mask[30:91, 60:141] = True  # centroid (100, 60)
    out, uv, m, inside = tilt_support(rgb, kps, mask, 0.5, 1.0)
    # x halved about u = 100: 140 -> 120, 190 -> 145; v unchanged
    assert np.allclose(uv, [[100.0, 30.0], [120.0, 60.0], [145.0, 60.0]]) and inside.all()
    assert out[60, 120].min() > 150 and m.sum() == pytest.approx(mask.sum() / 2, rel=0.05)
    _, uv, _, inside = tilt_support(rgb, kps, mask, 1.0, 2.5)  # v stretched about 60: 30 -> -15 leaves the image
    assert inside.tolist() == [False, True, True] and np.allclose(uv[1:], [[140.0, 60.0], [190.0, 60.0]])
    view = SupportView(rgb, kps, ["a", "b", "c"], mask, np.eye(4), unlabelled=[[60.0, 60.0]])
    a, b = tilted_views(view, [(0.5, 1.0), (1.0, 1.0), (1.0, 2.5), (0.5, 1.0)])  # (1, 1) and the repeat left out
    assert a.names == ["a", "b", "c"] and b.names == ["b", "c"] and np.allclose(a.unlabelled, [[80.0, 60.0]])
    assert np.array_equal(b.T_object_camera, np.eye(4))
    assert normalise_tilts(None) == ()
    with pytest.raises(AnyOKPError, match="between 0.4 and 2.5"):
        normalise_tilts([(0.1, 1.0)])
    with pytest.raises(AnyOKPError, match=r"\(sx, sy\)"):
        normalise_tilts([(1.0,)])
