"""The survey's multi-view pose (robot.geometry.multiview_pose): an instance no single view poses, posed by several views'
keypoints together; known answers from exact synthetic projections, no rendering."""
import math
from types import SimpleNamespace

import numpy as np
import pytest

from anyokp.types import Instance
from robot.backends.base import CameraInfo
from robot.geometry.multiview_pose import Sighting, fit_instances, lift, pool, refine_from
from robot.geometry.frames import look_at
from robot.geometry.pose import PoseEstimate
from robot.perception.select import Candidate

CAM = CameraInfo(640, 480, np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), np.zeros(5))
# a drill-like card: six keypoints at heights 3-22 cm above the table (object frame, z up, origin on the table)
KP3D = np.array([[0.113, 0.0, 0.185], [-0.028, 0.0, 0.145], [0.002, 0.012, 0.03], [-0.088, -0.01, 0.032],
                 [-0.024, 0.009, 0.217], [-0.088, 0.021, 0.206]])
TABLE_Z = 0.0


def _upright(x, y, yaw_deg):
    T = np.eye(4)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [x, y, TABLE_Z]
    return T


def _view(target, azimuth_deg, elevation_deg=60.0, distance=0.45):
    """A survey-like camera looking down at `target` from `azimuth_deg` about it."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    eye = np.asarray(target, float) + distance * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a),
                                                           math.sin(e)])
    return look_at(eye, np.asarray(target, float))


def _project(T_base_camera, T_base_object, ids):
    X = KP3D[ids] @ T_base_object[:3, :3].T + T_base_object[:3, 3]
    T_cb = np.linalg.inv(T_base_camera)
    Xc = X @ T_cb[:3, :3].T + T_cb[:3, 3]
    K = CAM.K
    return {k: (K[0, 0] * p[0] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]) for k, p in zip(ids, Xc)}


def _scene():
    """The instance at a known pose, its neighbour 8 cm to its side, and three survey views of the pair."""
    T_a, T_b = _upright(0.45, -0.10, 40.0), _upright(0.45, -0.02, 35.0)
    target = np.array([0.45, -0.06, 0.1])
    views = [_view(target, a) for a in (180.0, 140.0, 215.0)]
    return T_a, T_b, views


def test_lifting_puts_each_keypoint_back_at_its_height():
    """An exact observation's ray meets its keypoint's height plane at the keypoint's x-y."""
    T_a, _, views = _scene()
    ids = list(range(6))
    p = pool([Sighting(_project(views[0], T_a, ids), views[0], 1)], CAM.K, CAM.dist)
    truth = (KP3D @ T_a[:3, :3].T + T_a[:3, 3])[:, :2]
    assert np.abs(lift(p, KP3D, CAM.K, TABLE_Z) - truth).max() < 1e-9


def test_three_views_with_a_neighbours_stray_keypoint_give_the_pose():
    """Three views each see some of the instance's keypoints; in one of them the detection holds the touching
    neighbour's keypoint 0 instead of its own (as grouping mixes duplicates): the fit finds the exact pose from all
    three views and leaves the stray keypoint out."""
    T_a, T_b, views = _scene()
    seen = [[0, 1, 4, 5], [1, 2, 4], [0, 3, 4, 5]]
    sightings = [Sighting(_project(T, T_a, ids), T, v + 1, 0.5) for v, (T, ids) in enumerate(zip(views, seen))]
    sightings[2].keypoints[0] = _project(views[2], T_b, [0])[0]  # the neighbour's chuck tip
    poses = fit_instances(sightings, KP3D, CAM.K, CAM.dist, TABLE_Z)
    assert len(poses) == 1
    m = poses[0]
    assert np.abs(m.T_base_object[:3, 3] - T_a[:3, 3]).max() < 1e-6
    assert np.abs(m.T_base_object[:3, :3] - T_a[:3, :3]).max() < 1e-6
    assert m.rms_px < 1e-3 and m.views == [1, 2, 3] and m.keypoint_ids == [0, 1, 2, 3, 4, 5]
    assert (2, 0) not in m.inliers and len(m.inliers) == 10


def test_pixel_noise_gives_millimetres():
    """Two-pixel noise on every keypoint of three views: the pose is within a few millimetres and degrees."""
    T_a, _, views = _scene()
    rng = np.random.default_rng(3)
    sightings = []
    for v, T in enumerate(views):
        kp = _project(T, T_a, [0, 1, 2, 4, 5])
        sightings.append(Sighting({k: tuple(np.add(uv, rng.normal(0, 2.0, 2))) for k, uv in kp.items()}, T, v + 1))
    m = fit_instances(sightings, KP3D, CAM.K, CAM.dist, TABLE_Z)[0]
    assert np.linalg.norm(m.T_base_object[:2, 3] - T_a[:2, 3]) < 0.005
    yaw = math.degrees(math.atan2(m.T_base_object[1, 0], m.T_base_object[0, 0]))
    assert yaw == pytest.approx(40.0, abs=2.0) and m.rms_px < 4.0


def test_a_known_pose_refined_on_several_looks():
    """refine_from: started 4 mm and 3 deg off, the exact looks (one holding the neighbour's keypoint 0) give the exact
    pose and leave the stray keypoint out; with 3 px noise on each look the looks together land nearer the truth than
    the looks' own single-view fits (started at the truth) do on average; too few agreeing observations give None."""
    T_a, T_b, views = _scene()
    seen = [[0, 1, 4, 5], [1, 2, 4], [0, 3, 4, 5]]
    looks = [Sighting(_project(T, T_a, ids), T, v + 1) for v, (T, ids) in enumerate(zip(views, seen))]
    looks[2].keypoints[0] = _project(views[2], T_b, [0])[0]
    x0 = np.array([0.454, -0.098, math.radians(43.0)])
    m = refine_from(x0, looks, KP3D, CAM.K, CAM.dist, TABLE_Z)
    assert np.abs(m.T_base_object - T_a).max() < 1e-6 and m.rms_px < 1e-3
    assert (2, 0) not in m.inliers and len(m.inliers) == 10 and m.views == [1, 2, 3]
    rng = np.random.default_rng(5)
    x_true = np.array([0.45, -0.10, math.radians(40.0)])  # each look's own fit, started at the truth
    errs_fused, errs_single = [], []
    for _ in range(20):
        noisy = [Sighting({k: tuple(np.add(uv, rng.normal(0, 3.0, 2))) for k, uv in _project(T, T_a, range(6)).items()},
                          T, v + 1) for v, T in enumerate(views)]
        errs_fused.append(np.linalg.norm(refine_from(x0, noisy, KP3D, CAM.K, CAM.dist, TABLE_Z).T_base_object[:2, 3]
                                         - T_a[:2, 3]))
        errs_single += [np.linalg.norm(refine_from(x_true, [n], KP3D, CAM.K, CAM.dist, TABLE_Z).T_base_object[:2, 3]
                                       - T_a[:2, 3]) for n in noisy]
    assert np.mean(errs_fused) < 0.8 * np.mean(errs_single)
    assert refine_from(x0, [Sighting(_project(views[0], T_a, [0, 1, 4]), views[0], 1)], KP3D, CAM.K, CAM.dist,
                       TABLE_Z) is None


def test_one_view_or_inconsistent_keypoints_give_no_pose():
    """One view alone is no multi-view pose (the single-view fit already refused it), nor is it looked at twice from
    the same place; keypoints scattered at random over three views agree on nothing."""
    T_a, _, views = _scene()
    one = [Sighting(_project(views[0], T_a, list(range(6))), views[0], 1)]
    assert fit_instances(one, KP3D, CAM.K, CAM.dist, TABLE_Z) == []
    again = one + [Sighting(dict(one[0].keypoints), views[0].copy(), 2)]  # a re-look from the same place
    assert fit_instances(again, KP3D, CAM.K, CAM.dist, TABLE_Z) == []
    assert len(fit_instances(again + [Sighting(_project(views[1], T_a, [0, 4]), views[1], 3)], KP3D, CAM.K,
                             CAM.dist, TABLE_Z)) == 1  # a second place with two keypoints does it
    rng = np.random.default_rng(0)
    scattered = [Sighting({k: tuple(rng.uniform([0, 0], [640, 480])) for k in range(6)}, T, v + 1)
                 for v, T in enumerate(views)]
    assert fit_instances(scattered, KP3D, CAM.K, CAM.dist, TABLE_Z) == []


def test_the_surveyor_adds_the_instance_no_view_posed_and_orders_it():
    """Survey views see a posed neighbour and, each, a refused detection of the instance beside it with some of
    its keypoints right: the survey ends with both, the multi-view one marked, left to right, nothing unresolved;
    the neighbour's own leftovers add no second copy of it."""
    from robot.perception.survey import Surveyor

    T_a, T_b, views = _scene()
    seen = [[0, 1, 4, 5], [1, 2, 4, 5], [0, 3, 4, 5]]
    looks = []
    for T, ids in zip(views, seen):
        kp = _project(T, T_a, ids)
        kp[2] = _project(T, T_b, [2])[2]  # a neighbour's keypoint mixed in: the single view refused the pose
        refused = Candidate(Instance(keypoints=kp, score=0.5), PoseEstimate(None, 25.0, [], "the pose is +6 cm off "
                                                                            "the support surface"), None)
        kb = _project(T, T_b, list(range(6)))
        posed = Candidate(Instance(keypoints=kb, score=0.6), PoseEstimate(np.eye(4), 2.0, [0, 1, 3, 4, 5]), T_b)
        looks.append(SimpleNamespace(candidates=[refused, posed], T_base_camera=T))
    it = iter(looks)
    card = SimpleNamespace(size=np.array([0.226, 0.076, 0.217]), keypoints_3d=KP3D)
    logged = []
    sv = Surveyor(lambda: next(it), lambda q: None, lambda T: None, lambda T_bo, T_ov: [], CAM, None, card, TABLE_Z,
                  log=logged.append)
    res = sv.run([np.zeros(6)] * 3)
    assert len(res.found) == 2 and res.unresolved == []
    b, a = res.found  # T_b (y -0.02) is left of T_a (y -0.10)
    assert b.cand.T_base_object is T_b and not b.multiview
    assert a.multiview and a.views == [1, 2, 3] and not a.partial
    assert np.abs(a.cand.T_base_object[:3, 3] - T_a[:3, 3]).max() < 1e-6
    assert any("posed from 3 views together" in line for line in logged)


def test_relook_poses_that_repeat_one_are_skipped():
    """A steeper re-look variant equal to the support view (already that steep) is not visited twice."""
    from robot.perception.survey import distinct_poses

    T_a, _, views = _scene()
    same = views[0].copy()
    same[:3, 3] += 0.002
    assert [id(T) for T in distinct_poses([views[0], same, views[1], views[0]])] == [id(views[0]), id(views[1])]
    assert distinct_poses([]) == []
