"""Hand-computed cases for the Section IV-A metrics: each matching rule and each empty case."""
import math

import numpy as np
import pytest

from anyokp.errors import AnyOKPError
from anyokp.metrics import candidate_metrics, image_metrics, mean_metrics, min_keypoints

W = 100  # radius = 5 px at the default 5 %


def square(x0: float, y0: float, n: int = 4, step: float = 20.0) -> dict[int, tuple[float, float]]:
    """n keypoints 0..n-1 on a row starting at (x0, y0), far apart compared with the 5 px radius."""
    return {k: (x0 + step * k, y0) for k in range(n)}


def shifted(inst: dict, du: float, dv: float = 0.0) -> dict:
    return {k: (u + du, v + dv) for k, (u, v) in inst.items()}


@pytest.mark.parametrize("n_kp, expected", [(1, 2), (2, 2), (3, 2), (4, 3), (5, 4), (17, 4)])
def test_min_keypoints_follows_section_iii_e(n_kp, expected):
    assert min_keypoints(n_kp) == expected


def test_min_keypoints_rejects_non_positive():
    with pytest.raises(AnyOKPError):
        min_keypoints(0)


def test_perfect_detection_of_two_instances():
    gt = [square(0, 0), square(0, 50)]
    m = image_metrics([shifted(gt[1], 1, 1), shifted(gt[0], -2)], gt, n_kp=4, width=W)
    assert (m["R_KP"], m["P_KP"], m["R_INS"], m["P_INS"]) == (1.0, 1.0, 1.0, 1.0)
    assert (m["tp_kp"], m["n_pred_kp"], m["n_gt_kp"]) == (8, 8, 8)
    assert (m["tp_ins"], m["n_pred_ins"], m["n_gt_ins"]) == (2, 2, 2)


def test_radius_is_strict_five_percent_of_width():
    gt = [{0: (10.0, 10.0), 1: (60.0, 10.0)}]
    inside = image_metrics([{0: (14.9, 10.0), 1: (60.0, 10.0)}], gt, n_kp=2, width=W)
    on_edge = image_metrics([{0: (15.0, 10.0), 1: (60.0, 10.0)}], gt, n_kp=2, width=W)
    assert inside["tp_kp"] == 2 and on_edge["tp_kp"] == 1
    # radius scales with the width: 5 px off is inside at width 200 (radius 10)
    assert image_metrics([{0: (15.0, 10.0), 1: (60.0, 10.0)}], gt, n_kp=2, width=200)["tp_kp"] == 2
    assert image_metrics([{0: (15.0, 10.0), 1: (60.0, 10.0)}], gt, n_kp=2, width=W, radius_frac=0.06)["tp_kp"] == 2


def test_identity_must_match():
    gt = [{0: (10.0, 10.0), 1: (60.0, 10.0)}]
    m = image_metrics([{1: (10.0, 10.0), 0: (60.0, 10.0)}], gt, n_kp=2, width=W)
    assert m["tp_kp"] == 0 and m["P_KP"] == 0.0 and m["R_KP"] == 0.0 and m["tp_ins"] == 0


def test_instance_needs_min_keypoints_tp():
    gt = [square(0, 0)]  # n_kp 4 -> at least 3 TP keypoints
    three = {0: (0.0, 0.0), 1: (20.0, 0.0), 2: (40.0, 0.0), 3: (90.0, 90.0)}
    two = {0: (0.0, 0.0), 1: (20.0, 0.0), 2: (70.0, 70.0), 3: (90.0, 90.0)}
    m3 = image_metrics([three], gt, n_kp=4, width=W)
    m2 = image_metrics([two], gt, n_kp=4, width=W)
    assert (m3["tp_kp"], m3["tp_ins"], m3["R_INS"], m3["P_INS"]) == (3, 1, 1.0, 1.0)
    assert m3["P_KP"] == 0.75 and m3["R_KP"] == 0.75
    assert (m2["tp_kp"], m2["tp_ins"], m2["R_INS"], m2["P_INS"]) == (2, 0, 0.0, 0.0)
    # keypoints of several sides, at most 3 seen from one viewpoint: 2 TP keypoints make an instance
    m2v = image_metrics([two], gt, n_kp=4, width=W, covisible=3)
    assert (m2v["tp_ins"], m2v["R_INS"], m2v["P_INS"]) == (1, 1.0, 1.0) and m2v["R_KP"] == m2["R_KP"]


def test_instance_mixing_two_objects_has_tp_keypoints_but_is_no_tp_instance():
    a, b = square(0, 0), square(0, 50)
    mixed = {0: a[0], 1: a[1], 2: b[2], 3: b[3]}
    m = image_metrics([mixed], [a, b], n_kp=4, width=W)
    assert m["tp_kp"] == 4 and m["P_KP"] == 1.0 and m["R_KP"] == 0.5
    assert m["tp_ins"] == 0 and m["R_INS"] == 0.0 and m["P_INS"] == 0.0


def test_duplicate_instance_counts_once():
    gt = [square(0, 0)]
    m = image_metrics([shifted(gt[0], 1), shifted(gt[0], -1)], gt, n_kp=4, width=W)
    assert (m["tp_kp"], m["n_pred_kp"], m["P_KP"], m["R_KP"]) == (4, 8, 0.5, 1.0)
    assert (m["tp_ins"], m["P_INS"], m["R_INS"]) == (1, 0.5, 1.0)


def test_duplicate_keypoint_matches_one_gt_only():
    gt = [square(0, 0, n=2)]
    m = candidate_metrics(np.array([[0, 0.0, 0.0, 0.9], [0, 1.0, 1.0, 0.8], [1, 20.0, 0.0, 0.7]]), gt, width=W)
    assert (m["tp_kp"], m["n_pred_kp"], m["n_gt_kp"]) == (2, 3, 2)
    assert m["R_KP"] == 1.0 and m["P_KP"] == pytest.approx(2 / 3)


def test_pairing_maximises_shared_tp_keypoints():
    # n_kp 6 -> 4 needed. X lies on A entirely; Y has 0-2 on A and 3-5 on B. X must pair with A, Y with B.
    a, b = square(0, 0, n=6, step=15), square(0, 60, n=6, step=15)
    x = dict(a)
    y = {0: a[0], 1: a[1], 2: a[2], 3: b[3], 4: b[4], 5: b[5]}
    m = image_metrics([y, x], [a, b], n_kp=6, width=W)
    assert m["tp_ins"] == 1 and m["tp_kp"] == 9  # Y's keypoints on A are already taken by X
    assert m["R_INS"] == 0.5 and m["P_INS"] == 0.5
    assert m["P_KP"] == 9 / 12 and m["R_KP"] == 9 / 12


def test_close_instances_pair_with_the_nearest():
    a, b = square(0, 0, n=3), square(0, 3, n=3)  # 3 px apart: every keypoint is within the radius of both
    m = image_metrics([dict(b), dict(a)], [a, b], n_kp=3, width=W)
    assert (m["tp_ins"], m["tp_kp"]) == (2, 6)


def test_empty_image_without_predictions_is_undefined():
    m = image_metrics([], [], n_kp=4, width=W)
    assert all(math.isnan(m[k]) for k in ("R_KP", "P_KP", "R_INS", "P_INS"))
    assert (m["tp_kp"], m["n_pred_kp"], m["n_gt_kp"], m["tp_ins"], m["n_pred_ins"], m["n_gt_ins"]) == (0,) * 6


def test_predictions_without_object_have_zero_precision():
    m = image_metrics([square(0, 0)], [], n_kp=4, width=W)
    assert m["P_KP"] == 0.0 and m["P_INS"] == 0.0
    assert math.isnan(m["R_KP"]) and math.isnan(m["R_INS"])


def test_missed_object_has_zero_recall_and_undefined_precision():
    m = image_metrics([], [square(0, 0)], n_kp=4, width=W)
    assert m["R_KP"] == 0.0 and m["R_INS"] == 0.0
    assert math.isnan(m["P_KP"]) and math.isnan(m["P_INS"])


def test_barely_visible_gt_instance_leaves_instance_recall_denominator():
    a = square(0, 0)
    hidden = {0: (0.0, 60.0), 1: (20.0, 60.0)}  # 2 visible < min_keypoints(4) = 3
    m = image_metrics([dict(a)], [a, hidden], n_kp=4, width=W)
    assert m["n_gt_ins"] == 1 and m["R_INS"] == 1.0
    assert m["n_gt_kp"] == 6 and m["R_KP"] == 4 / 6
    only_hidden = image_metrics([], [hidden], n_kp=4, width=W)
    assert only_hidden["n_gt_ins"] == 0 and math.isnan(only_hidden["R_INS"]) and only_hidden["R_KP"] == 0.0


def test_candidate_metrics_empty_cases_and_extra_columns():
    gt = [square(0, 0, n=2)]
    none = candidate_metrics(np.zeros((0, 4)), gt, width=W)
    assert none["R_KP"] == 0.0 and math.isnan(none["P_KP"])
    no_gt = candidate_metrics(np.array([[0, 5.0, 5.0]]), [], width=W)
    assert no_gt["P_KP"] == 0.0 and math.isnan(no_gt["R_KP"])
    wrong_id = candidate_metrics(np.array([[1, 0.0, 0.0, 1.0, 7.0]]), gt, width=W)
    assert wrong_id["tp_kp"] == 0
    # candidates of one identity may match GT keypoints of different instances
    two = [square(0, 0, n=2), square(0, 50, n=2)]
    both = candidate_metrics(np.array([[0, 0.0, 1.0], [0, 0.0, 51.0]]), two, width=W)
    assert both["tp_kp"] == 2 and both["R_KP"] == 0.5 and both["P_KP"] == 1.0


def test_mean_metrics_skips_undefined_scores_and_sums_counts():
    per_image = [
        {"R_KP": 1.0, "P_KP": math.nan, "tp_kp": 2, "n_pred_kp": 0},
        {"R_KP": 0.0, "P_KP": 0.5, "tp_kp": 1, "n_pred_kp": 2},
        {"R_KP": math.nan, "P_KP": math.nan, "tp_kp": 0, "n_pred_kp": 0},
    ]
    m = mean_metrics(per_image)
    assert m["R_KP"] == 0.5 and m["P_KP"] == 0.5
    assert m["tp_kp"] == 3 and m["n_pred_kp"] == 2 and m["n_images"] == 3
    assert math.isnan(mean_metrics([{"R_INS": math.nan}])["R_INS"])
    # per sequence, then per category
    cats = [mean_metrics([{"R_KP": 1.0}, {"R_KP": 0.0}]), mean_metrics([{"R_KP": 1.0}])]
    assert mean_metrics(cats)["R_KP"] == 0.75


@pytest.mark.parametrize(
    "call",
    [
        lambda: image_metrics([{4: (0.0, 0.0)}], [], n_kp=4, width=W),
        lambda: image_metrics([{0: (math.nan, 0.0)}], [], n_kp=4, width=W),
        lambda: image_metrics([{0: (1.0, 2.0, 3.0)}], [], n_kp=4, width=W),
        lambda: image_metrics({0: (1.0, 2.0)}, [], n_kp=4, width=W),
        lambda: image_metrics([], [], n_kp=4, width=0),
        lambda: image_metrics([], [], n_kp=4, width=W, radius_frac=0.0),
        lambda: candidate_metrics(np.zeros((3, 2)), [], width=W),
        lambda: candidate_metrics(np.array([[-1, 0.0, 0.0]]), [], width=W),
        lambda: mean_metrics([]),
    ],
)
def test_bad_input_raises_one_line_error(call):
    with pytest.raises(AnyOKPError) as e:
        call()
    assert "\n" not in str(e.value)
