"""Sim accuracy benchmark (bench/sim_accuracy.py) and its SIFT baseline (bench/sift_baseline.py)."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import sim_accuracy as B  # noqa: E402
from bench.sift_baseline import SiftBaseline  # noqa: E402

TEST_SEED = 7  # neither the reported seed nor the tuning seed
TEST_OBJECTS = ["hammer", "screwdriver"]
# Measured on this seed and these objects (6 frames each, dataset format 2, effnet_lite0 defaults tau_E 0.4, NMS 3,
# objectness off): R_KP 0.752, P_KP 0.902, R_INS 0.778, P_INS 0.861; Table I with binning R_KP 0.922, P_KP 0.584
# (0.409 without). With support views 0,+-45 (tau_E 0.45): 0.867, 0.971, 0.917, 0.972. The floors leave >= 0.1.
MIN_ANYOKP = {"R_KP": 0.6, "P_KP": 0.8, "R_INS": 0.6, "P_INS": 0.75}
MIN_TABLE1_BINNING_R_KP = 0.8
MIN_VIEWS = {"R_KP": 0.76, "P_KP": 0.87, "R_INS": 0.8, "P_INS": 0.87}


def _textured_patch(rng: np.random.Generator, size: int = 140) -> np.ndarray:
    """A blob texture SIFT can match: smoothed noise at two scales, colour."""
    a = cv2.GaussianBlur(rng.uniform(0, 255, (size, size, 3)).astype(np.float32), (0, 0), 2.0)
    b = cv2.resize(rng.uniform(0, 255, (size // 10, size // 10, 3)).astype(np.float32), (size, size),
                   interpolation=cv2.INTER_NEAREST)
    return np.clip(0.5 * a + 0.5 * b, 0, 255).astype(np.uint8)


def _two_copies():
    """Support: one patch on grey; query: the patch twice (shifted; rotated 25 deg + scaled 0.9), with GT."""
    rng = np.random.default_rng(3)
    patch = _textured_patch(rng)
    support = np.full((300, 300, 3), 128, np.uint8)
    support[80:220, 80:220] = patch
    mask = np.zeros((300, 300), bool)
    mask[80:220, 80:220] = True
    kps = np.array([[100.0, 100.0], [200.0, 110.0], [150.0, 200.0], [110.0, 190.0]])
    query = np.full((480, 640, 3), 100, np.uint8)
    A1 = np.array([[1.0, 0, 260.0 - 80], [0, 1.0, 40.0 - 80]])
    A2 = cv2.getRotationMatrix2D((150.0, 150.0), 25.0, 0.9)
    A2[:, 2] += [300.0, 150.0]
    gts = []
    for A in (A1, A2):
        warped = cv2.warpAffine(support, A, (640, 480), flags=cv2.INTER_LINEAR, borderValue=0)
        wm = cv2.warpAffine(mask.astype(np.uint8), A, (640, 480), flags=cv2.INTER_NEAREST) > 0
        query[wm] = warped[wm]
        uv = kps @ A[:, :2].T + A[:, 2]
        gts.append({k: (float(u), float(v)) for k, (u, v) in enumerate(uv)})
    return support, mask, kps, query, gts


def test_sift_baseline_finds_both_copies():
    support, mask, kps, query, gts = _two_copies()
    sift = SiftBaseline()
    sift.learn(support, kps, mask)
    pred = sift.detect(query)
    assert len(pred) == 2
    for g in gts:
        best = min(pred, key=lambda p: np.mean([np.hypot(*np.subtract(p[k], g[k])) for k in g if k in p]))
        assert set(best) == set(g)
        assert max(np.hypot(*np.subtract(best[k], g[k])) for k in g) < 3.0
    from anyokp.metrics import image_metrics

    m = image_metrics(pred, gts, len(kps), query.shape[1])
    assert m["R_INS"] == 1.0 and m["P_INS"] == 1.0 and m["R_KP"] == 1.0


def test_sift_baseline_empty_query_and_errors():
    support, mask, kps, _, _ = _two_copies()
    sift = SiftBaseline()
    with pytest.raises(ValueError, match="before learn"):
        sift.detect(support)
    sift.learn(support, kps, mask)
    assert sift.detect(np.full((240, 320, 3), 90, np.uint8)) == []
    with pytest.raises(ValueError, match="SIFT features"):
        SiftBaseline().learn(np.full((100, 100, 3), 50, np.uint8), kps)
    with pytest.raises(ValueError, match="ratio"):
        SiftBaseline(ratio=1.5)


def test_remap_gt_keeps_learned_keypoints_only():
    gt = [{0: (1.0, 2.0), 2: (3.0, 4.0), 3: (5.0, 6.0)}, {}]
    assert B.remap_gt(gt, np.array([0, 1, 3])) == [{0: (1.0, 2.0), 2: (5.0, 6.0)}, {}]


def test_rescale_support_moves_pixels_keypoints_and_mask_together():
    rgb = np.zeros((101, 201, 3), np.uint8)
    rgb[10, 20] = 255  # one bright pixel, also a keypoint
    mask = np.zeros((101, 201), bool)
    mask[40:61, 90:111] = True
    sup = B.Support(rgb, np.array([[20.0, 10.0], [100.0, 50.0]]), ["a", "b"], mask, np.array([0, 2]))
    assert B.rescale_support(sup, 1.0) is sup
    half = B.rescale_support(sup, 0.5)
    np.testing.assert_allclose(half.keypoints, [[60.0, 30.0], [100.0, 50.0]])  # about the centre (100, 50)
    v, u = np.unravel_index(np.argmax(half.rgb[..., 0]), half.rgb.shape[:2])
    assert abs(u - 60) <= 1 and abs(v - 30) <= 1
    assert half.mask[50, 100] and half.mask.sum() == pytest.approx(0.25 * mask.sum(), rel=0.25)
    assert half.names == sup.names and list(half.kept) == [0, 2]
    with pytest.raises(ValueError, match="out of the image"):
        B.rescale_support(sup, 2.5)
    with pytest.raises(ValueError, match="between 0.1 and 4"):
        B.rescale_support(sup, 0.0)


def test_format_tables_from_numbers():
    t = {"R_KP": 0.9, "P_KP": 1.0, "R_INS": 1.0, "P_INS": math.nan}
    cat = {"n_kp": 5, "n_ins": 3, "table1": {}, "table2": {"anyokp": t, "sift": t},
           "seconds_per_frame": {"anyokp": 1.5, "sift": 0.1}}
    res = {"backbone": "effnet_lite0", "seed": 5, "frames_per_category": {"drill": 4}, "categories": {"drill": cat},
           "settings": {"objectness": False, "tau_e": 0.4, "tau_kp": 0.0, "nms_radius": 3},
           "table1": {"binning": {"R_KP": 0.95, "P_KP": 0.5}, "no_binning": {"R_KP": 0.7, "P_KP": 0.3}},
           "table2": {"anyokp": t, "sift": t}, "seconds_per_frame": {"anyokp": 1.5, "sift": 0.1}}
    out = B.format_tables(res)
    assert "| effnet_lite0 | × | 0.700 | 0.300 |" in out and "| | NB | 0.950 | 0.500 |" in out
    assert "| drill | 5 | 3 | AnyOKP (effnet_lite0) | 0.900 | 1.000 | 1.000 | n/a | 1.50 |" in out
    assert "| *Mean* | / | / |" in out and "seed 5" in out


def test_cli_bad_input_exits_2(tmp_path, capsys):
    assert B.main(["--data", str(tmp_path / "missing")]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert B.main(["--frames", "0", "--data", str(tmp_path)]) == 2
    assert B.main(["--objects", "teapot"]) == 2
    assert "unknown object 'teapot'" in capsys.readouterr().err
    assert B.main(["--data", str(tmp_path)]) == 2  # empty folder: no dataset.json
    assert "dataset.json" in capsys.readouterr().err


def _average(m: dict) -> float:
    """Mean of the four scores, an undefined (None) one counting as 0."""
    return sum(m[k] or 0.0 for k in MIN_ANYOKP) / len(MIN_ANYOKP)


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    from sim_scenes.dataset import write_dataset

    return write_dataset(tmp_path_factory.mktemp("simacc") / "ds", seed=TEST_SEED, objects=TEST_OBJECTS, frames=6,
                         progress=False)


@pytest.mark.slow
def test_small_benchmark_scores_and_baseline(small_dataset, tmp_path, capsys):
    data = small_dataset
    out = tmp_path / "res.json"
    assert B.main(["--data", str(data), "--json-out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "### Table I" in text and "### Table II" in text and f"seed {TEST_SEED}" in text
    assert "SIFT + RANSAC" in text and "| hammer |" in text and "| screwdriver |" in text
    res = json.loads(out.read_text())
    mean = res["table2"]["anyokp"]
    for k, lo in MIN_ANYOKP.items():
        assert mean[k] >= lo, (k, mean)
    assert res["table1"]["binning"]["R_KP"] >= MIN_TABLE1_BINNING_R_KP
    assert res["table1"]["binning"]["P_KP"] > res["table1"]["no_binning"]["P_KP"]  # what binning buys
    # SIFT runs and finds less: lower recalls and a lower average of the four scores (its precision can be higher).
    sift = res["table2"]["sift"]
    assert all(sift[k] is not None for k in ("R_KP", "R_INS")), sift
    assert sift["R_KP"] <= mean["R_KP"] and sift["R_INS"] <= mean["R_INS"], (sift, mean)
    assert _average(sift) <= _average(mean), (sift, mean)
    # each category scores the keypoints its support image shows (a user clicks only those)
    shown = {n: sum(json.loads((Path(data) / n / "support.json").read_text())["visible"]) for n in TEST_OBJECTS}
    assert {n: c["n_kp"] for n, c in res["categories"].items()} == shown and res["seconds_per_frame"]["sift"] > 0


@pytest.mark.slow
def test_small_benchmark_with_rotated_support_views(small_dataset, tmp_path, capsys):
    out = tmp_path / "views.json"
    assert B.main(["--data", str(small_dataset), "--json-out", str(out), "--quiet", "--no-baseline",
                   "--rotations", "0,-45,45"]) == 0
    assert "support views rotated by 0, -45, 45 deg" in capsys.readouterr().out
    res = json.loads(out.read_text())
    assert res["settings"]["rotations"] == [0.0, -45.0, 45.0] and res["settings"]["tau_e"] == pytest.approx(0.45)
    mean = res["table2"]["anyokp"]
    for k, lo in MIN_VIEWS.items():
        assert mean[k] >= lo, (k, mean)
