"""AnyOKP end to end on real photos (effnet_lite0), coordinate round trips, .okp files, and bad input."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from anyokp import AnyOKP, AnyOKPError, Prototypes
from anyokp.metrics import candidate_metrics, image_metrics, mean_metrics
from anyokp.pipeline import Letterbox

sys.path.insert(0, str(Path(__file__).parent))
from photo_scenes import NAMES, query_scene, support_scene  # noqa: E402


@pytest.fixture(scope="module")
def okp():
    return AnyOKP(backbone="effnet_lite0", device="cpu")


@pytest.fixture(scope="module")
def protos(okp):
    s, kps = support_scene()
    return okp.learn(s, kps, NAMES)


@pytest.mark.parametrize("w,h,size", [(640, 480, 512), (480, 640, 260), (301, 173, 455), (512, 512, 520)])
def test_letterbox_round_trip(w, h, size):
    lb = Letterbox(w, h, size)
    uv = np.array([[0.0, 0.0], [w - 1.0, h - 1.0], [w / 3, h / 2]])
    assert np.allclose(lb.to_image(lb.to_grid(uv)), uv, atol=1e-9)
    g = lb.to_grid(uv)
    assert (g >= 0).all() and (g <= 64).all()
    img = lb.image(np.full((h, w, 3), 200, np.uint8))
    assert img.shape == (size, size, 3)
    # padding is bottom/right: the image content starts at the top-left corner
    assert img[0, 0, 0] == 200 and (img[-1, -1] == 0).all() or (w == h)


def test_letterbox_image_cells_known_answers():
    """The grid cells holding image pixels: a 640x480 frame's top 48 rows (384 of 512 px), a 301x173 frame's
    partly covered last row and column kept; a square frame: every cell (None)."""
    m = Letterbox(640, 480, 512).image_cells().reshape(64, 64)
    assert m[:48].all() and not m[48:].any()
    m = Letterbox(173, 301, 455).image_cells().reshape(64, 64)  # new_w 262 px = 36.8 cells
    assert m[:, :37].all() and not m[:, 37:].any()
    assert Letterbox(512, 512, 520).image_cells() is None
    uv = np.array([[639.0, 479.0], [0.0, 479.0]])  # the frame's last pixels lie in kept cells
    g = np.floor(Letterbox(640, 480, 512).to_grid(uv)).astype(int)
    assert (g[:, 1] == 47).all()


def test_end_to_end_on_rotated_scaled_relit_copies(okp, protos):
    rows, cand_rows = [], []
    for seed in range(4):
        q, gt = query_scene(seed)
        det = okp.detect(q, protos)
        rows.append(image_metrics([i.keypoints for i in det.instances], gt, protos.n_kp, q.shape[1]))
        cand_rows.append(candidate_metrics(det.candidates, gt, q.shape[1]))
        for inst in det.instances:
            assert set(inst.keypoints) <= set(range(4)) and len(inst.keypoints) >= 3
    m, c = mean_metrics(rows), mean_metrics(cand_rows)
    assert m["R_KP"] >= 0.9 and m["P_KP"] >= 0.95, m
    assert m["R_INS"] >= 0.9 and m["P_INS"] >= 0.95, m
    assert c["R_KP"] >= m["R_KP"] - 1e-9  # grouping never adds keypoints
    assert c["P_KP"] <= m["P_KP"] + 1e-9  # ...but removes false ones


def test_fast_and_reference_paths_give_the_same_candidates(okp, protos):
    q, _ = query_scene(5)
    ref = AnyOKP(backbone="effnet_lite0", device="cpu", fast=False)
    a, b = okp.detect(q, protos), ref.detect(q, protos)
    assert a.candidates.shape == b.candidates.shape
    assert np.allclose(a.candidates, b.candidates, atol=1e-3)


def test_detection_json_matches_design(okp, protos):
    q, _ = query_scene(1)
    det = okp.detect(q, protos)
    js = det.to_json("q.png")
    assert js["width"] == 640 and js["height"] == 480 and js["backbone"] == "effnet_lite0"
    kp = js["instances"][0]["keypoints"][0]
    assert set(kp) == {"k", "name", "u", "v", "score"} and kp["name"] == NAMES[kp["k"]]
    json.dumps(js)


def test_prototypes_round_trip(tmp_path, okp, protos):
    path = protos.save(tmp_path / "cat.okp")
    back = Prototypes.load(path)
    assert back.names == NAMES and np.allclose(back.keypoints, protos.keypoints)
    assert torch.equal(back.support_features, protos.support_features)
    assert torch.equal(back.edges, protos.edges) and back.settings == protos.settings
    V = len(okp.rotations)
    assert back.n_views == V and back.rotations == list(okp.rotations) and back.rotations[0] == 0.0
    assert back.keypoint_prototypes.shape == (V, 4, 5, 17 * okp.backbone.feature_dim)
    assert back.edge_prototypes.shape == (V, len(back.edges), 8, okp.backbone.feature_dim)


def test_corrupt_and_truncated_okp(tmp_path, protos):
    path = protos.save(tmp_path / "cat.okp")
    data = path.read_bytes()
    (tmp_path / "trunc.okp").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.okp").write_bytes(b"not a prototype file at all")
    for name in ("trunc.okp", "junk.okp", "missing.okp"):
        with pytest.raises(AnyOKPError, match="prototype file|not found"):
            Prototypes.load(tmp_path / name)


def test_settings_mismatch_is_refused(okp, protos):
    other = AnyOKP(backbone="effnet_lite0", device="cpu", binning=False)
    with pytest.raises(AnyOKPError, match="binning"):
        other.detect(np.zeros((64, 64, 3), np.uint8), protos)
    dino = AnyOKP(backbone="dino_vits8", device="cpu", weights="random")
    with pytest.raises(AnyOKPError, match="effnet_lite0"):
        dino.detect(np.zeros((64, 64, 3), np.uint8), protos)


def test_bad_learning_input(okp):
    s, kps = support_scene()
    with pytest.raises(AnyOKPError, match="at least 2"):
        okp.learn(s, kps[:1])
    with pytest.raises(AnyOKPError, match="outside"):
        okp.learn(s, np.array([[10.0, 10.0], [700.0, 10.0]]))
    with pytest.raises(AnyOKPError, match="duplicate"):
        okp.learn(s, kps[:2], ["a", "a"])
    with pytest.raises(AnyOKPError, match="names for"):
        okp.learn(s, kps[:2], ["a"])
    with pytest.raises(AnyOKPError, match="mask"):
        okp.learn(s, kps, mask=np.ones((10, 10), bool))


def test_gray_and_rgba_images_are_converted(okp, protos):
    q, _ = query_scene(2)
    gray = q.mean(axis=2).astype(np.uint8)
    rgba = np.concatenate([q, np.full(q.shape[:2] + (1,), 255, np.uint8)], axis=2)
    assert okp.detect(gray, protos).width == 640
    d1, d2 = okp.detect(rgba, protos), okp.detect(q, protos)
    assert len(d1.instances) == len(d2.instances)


def test_instance_threshold_keeps_exactly_the_instances_scoring_above_it(okp, protos):
    q, _ = query_scene(1)
    scores = sorted(i.score for i in okp.detect(q, protos).instances)
    assert len(scores) >= 2
    cut = 0.5 * (scores[0] + scores[1])
    strict = AnyOKP(backbone="effnet_lite0", device="cpu", tau_ins=cut)
    kept = strict.detect(q, protos)
    assert sorted(i.score for i in kept.instances) == pytest.approx(scores[1:])
    assert [i.id for i in kept.instances] == list(range(len(scores) - 1))
    assert len(kept.candidates) == len(okp.detect(q, protos).candidates)  # candidates are untouched
    assert AnyOKP(backbone="effnet_lite0", device="cpu", tau_ins=1.01).detect(q, protos).instances == []


def test_search_box_known_answers():
    from anyokp.pipeline import SEARCH_MARGIN, search_box

    assert SEARCH_MARGIN == 0.25
    pidx = torch.tensor([[20 * 64 + 10, -1], [30 * 64 + 41, -1]])  # keypoints at (y, x) = (20, 10) and (30, 41)
    # extents 11 x 32 cells: grown by max(2, ceil(0.25 * extent)) = 3 and 8 cells, plus the binning ring of 4
    assert search_box(pidx, None, 64, True) == (13, 38, 0, 54)
    assert search_box(pidx, None, 64, False) == (17, 34, 2, 50)
    assert search_box(pidx, None, 64, True, margin=0.125) == (14, 37, 2, 50)
    fg = np.zeros((64, 64), bool)
    fg[50:60, 40:44] = True  # the foreground widens the box: 40 x 34 cells (y 20..59, x 10..43) -> grown by 5 + 4
    assert search_box(pidx, fg, 64, True, margin=0.125) == (11, 64, 1, 53)
    assert search_box(torch.full((2, 2), -1), None, 64, True) == (0, 64, 0, 64)  # nothing to crop around
