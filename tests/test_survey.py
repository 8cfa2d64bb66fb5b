"""Survey planning, the tool mask, re-look triggers, merging and left-to-right order (known answers, no rendering),
and the sim's clutter placement."""
import math

import numpy as np
import pytest

from anyokp.types import Instance
from robot.backends.base import CameraInfo
from robot.errors import RobotError
from robot.geometry.frames import look_at
from robot.perception.perceive import drop_masked
from robot.geometry.pose import PoseEstimate
from robot.perception.select import Candidate
from robot.perception.survey import (Found, ToolGeometry, ToolPart, Workspace, centred_view, coverage, merge, merge_radius, nearest_view,
                          object_samples, order_left_to_right, partial_reason, plan_survey, pseudo_pose,
                          spot_on_table, survey_distance, tool_mask, valid_region)

CAM = CameraInfo(640, 480, np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), np.zeros(5))


def _sim_mount():
    from sim_scenes.scene import SceneConfig, build_scene

    from robot.tasks.sim_setup import sim_tool_geometry

    scene = build_scene(SceneConfig(object="paper_box", n_instances=1, with_robot=True))
    return scene, sim_tool_geometry()


def _down(x, y, h):
    """A camera h above (x, y, 0) looking (almost) straight down."""
    return look_at(np.array([x, y, h]), np.array([x + 1e-4, y, 0.0]))


def _cand(kps: dict, T_base_object=None, reason="") -> Candidate:
    est = PoseEstimate(None if T_base_object is None else np.eye(4), 3.0, list(kps), reason)
    return Candidate(Instance(keypoints=kps, score=0.5), est, T_base_object)


def test_sim_tool_mask_is_the_pad_at_the_bottom_of_the_image():
    """The wrist camera sees the suction pad at the bottom centre: the mask holds the projection of the pad's
    face centre, stays in the lower part of the image and leaves most of it free."""
    scene, tool = _sim_mount()
    m = tool_mask(tool, CAM, scene.T_tool0_camera, dilate_px=0)
    assert 0.005 < m.mean() < 0.10
    rows = np.nonzero(m.any(axis=1))[0]
    assert rows.min() > 300 and rows.max() == 479
    p = np.linalg.inv(scene.T_tool0_camera) @ np.append(scene.T_tool0_tcp[:3, 3] - [0, 0.01, 0], 1.0)
    u, v = CAM.K[0, 0] * p[0] / p[2] + CAM.K[0, 2], CAM.K[1, 1] * p[1] / p[2] + CAM.K[1, 2]
    if v < 480:
        assert m[int(v), int(u)]
    assert m[470, 320] and not m[470, 20] and not m[240, 320]
    assert tool_mask(tool, CAM, scene.T_tool0_camera, dilate_px=6).sum() > m.sum()


def test_tool_from_tcp_covers_the_line_to_the_tcp():
    """A real robot's tool known only by its TCP offset: the mask holds the points between flange and TCP."""
    T_tcp = np.eye(4)
    T_tcp[2, 3] = 0.15
    T_cam = np.eye(4)
    T_cam[:3, 3] = [0.0, -0.08, 0.0]  # camera beside the flange, looking along the tool axis
    m = tool_mask(ToolGeometry.from_tcp(T_tcp), CAM, T_cam)
    for z in (0.06, 0.10, 0.15):
        v = CAM.K[1, 1] * 0.08 / z + CAM.K[1, 2]
        if v < 480:
            assert m[int(v), 320]
    assert not m[100, 320]
    assert ToolGeometry.from_tcp(np.eye(4)).parts == []
    with pytest.raises(RobotError):
        ToolPart("cone", np.eye(4), (1, 1, 1)).surface_points()


def test_coverage_from_straight_above():
    """A camera 0.5 m above a point sees a small object there whole, not one 0.6 m away nor one under the mask."""
    T = _down(0.5, 0.0, 0.5)[None]
    off = object_samples(np.array([0.1, 0.05, 0.05]))
    pts = np.array([[0.5, 0.0, 0.0], [0.5, 0.6, 0.0], [0.5 - 0.1, 0.0, 0.0]])
    valid = valid_region(CAM, None, 12)
    cov = coverage(T, pts, off, CAM, valid)[0]
    assert cov.tolist() == [True, False, True]
    mask = np.zeros((480, 640), bool)
    X = np.linalg.inv(T[0]) @ np.array([0.4, 0.0, 0.0, 1.0])
    v = int(CAM.K[1, 1] * X[1] / X[2] + CAM.K[1, 2])
    u = int(CAM.K[0, 0] * X[0] / X[2] + CAM.K[0, 2])
    mask[max(0, v - 30):v + 30, max(0, u - 30):u + 30] = True
    assert coverage(T, pts, off, CAM, valid_region(CAM, mask, 12))[0].tolist() == [True, False, False]


def test_survey_distance_matches_the_fill():
    """The bounding sphere's radius over the distance is `fill` of the half field of view's tangent."""
    size = np.array([0.2, 0.1, 0.1])
    d = survey_distance(CAM, size, 0.5)
    assert 0.5 * np.linalg.norm(size) / d == pytest.approx(0.5 * 240 / 500)
    assert survey_distance(CAM, size, 0.25) == pytest.approx(2 * d)


def test_plan_covers_the_workspace_and_skips_unreachable_views():
    """With every view reachable the plan covers the whole workspace; with only the views aimed at y < -0.05
    reachable part of the +y side is left uncovered, and with none reachable it is one clear error."""
    ws = Workspace((0.3, 0.5), (-0.2, 0.2), 0.0)
    size = np.array([0.12, 0.06, 0.06])
    q0 = np.zeros(6)
    reached = []

    def reach_all(T):
        reached.append(T)
        return np.full(6, T[0, 3])

    plan = plan_survey(reach_all, CAM, None, ws, size, q0, step_m=0.05)
    assert plan.covered == 1.0 and 1 <= len(plan.joints) <= 12 and len(plan.joints) == len(plan.T_base_cameras)
    for T in plan.T_base_cameras:  # steep: the optical axis at least 55 deg below the horizon
        assert -T[2, 2] >= math.sin(math.radians(55)) - 1e-9
    def reach_right(T):  # only views whose optical axis meets the table at y < -0.05
        hit = T[:3, 3] - T[2, 3] / T[2, 2] * T[:3, 2]
        return None if hit[1] > -0.05 else np.zeros(6)

    half = plan_survey(reach_right, CAM, None, ws, size, q0, step_m=0.05, fill=0.49)
    assert 0.3 < half.covered < 0.9
    with pytest.raises(RobotError, match="no survey view"):
        plan_survey(lambda T: None, CAM, None, ws, size, q0, step_m=0.05, fill=0.48)
    n = len(reached)
    plan_survey(reach_all, CAM, None, ws, size, q0, step_m=0.05)  # cached: no new reachability checks
    assert len(reached) == n


def test_a_centred_view_looks_at_the_spot_from_the_robots_side():
    """The object's centre projects to the image centre at the given distance, the camera between the robot base
    and the spot, at the elevation asked for."""
    size = np.array([0.1, 0.1, 0.2])
    T = centred_view(np.array([0.5, 0.2]), size, 0.0, 0.45, 55.0)
    centre = np.array([0.5, 0.2, 0.1])
    Xc = np.linalg.inv(T) @ np.append(centre, 1.0)
    assert np.allclose(Xc[:2], 0.0, atol=1e-9) and Xc[2] == pytest.approx(0.45)
    assert np.linalg.norm(T[:2, 3]) < np.linalg.norm(centre[:2])
    assert -T[2, 2] == pytest.approx(math.sin(math.radians(55)))


def _posed(x, y, score=0.5, n_kp=5, partial=""):
    T = np.eye(4)
    T[:2, 3] = x, y
    c = Candidate(Instance(keypoints={k: (100.0 + k, 100.0) for k in range(n_kp)}, score=score),
                  PoseEstimate(np.eye(4), 3.0, list(range(n_kp))), T)
    return Found(c, [1], partial)


def test_merge_keeps_touching_neighbours_apart_and_the_better_estimate():
    size = np.array([0.22, 0.076, 0.2])
    r = merge_radius(size)
    assert 0.02 <= r < 0.076
    found = []
    merge(found, _posed(0.5, 0.0, partial="at the image border"), r)
    merge(found, _posed(0.5, 0.078), r)  # a touching neighbour: a second instance
    kept = merge(found, _posed(0.505, 0.004, score=0.4), r)  # the first one again, seen whole: it replaces
    assert len(found) == 2 and kept is found[0] and not kept.partial
    assert kept.cand.T_base_object[0, 3] == pytest.approx(0.505)
    order = order_left_to_right(found + [_posed(0.4, -0.2)])
    assert [f.cand.T_base_object[1, 3] for f in order] == [0.078, pytest.approx(0.004), -0.2]


def test_partial_reasons():
    valid = valid_region(CAM, None, 12)
    size = np.array([0.1, 0.06, 0.05])
    kp = np.zeros((4, 3))
    T_bc = _down(0.5, 0.0, 0.5)
    assert "border" in partial_reason(_cand({0: (5.0, 200.0), 1: (50, 50), 2: (60, 60), 3: (70, 90)}), valid, kp,
                                      T_bc, CAM.K, size)
    assert "only 3" in partial_reason(_cand({0: (100.0, 100.0), 1: (150, 150), 2: (200, 100)}), valid, kp, T_bc,
                                      CAM.K, size)
    four = {0: (300.0, 200.0), 1: (340, 200), 2: (340, 260), 3: (300, 260)}
    assert "refused" in partial_reason(_cand(four, reason="reprojection error"), valid, kp, T_bc, CAM.K, size)
    T_centre = np.eye(4)
    T_centre[:3, 3] = [0.5, 0.0, 0.0]
    assert partial_reason(_cand(four, T_centre), valid, kp, T_bc, CAM.K, size) == ""
    T_edge = T_centre.copy()
    T_edge[1, 3] = 0.3  # the object sticks out of the image though its keypoints are inside
    assert "out of view" in partial_reason(_cand(four, T_edge), valid, kp, T_bc, CAM.K, size)


def test_spot_on_table_and_relook_viewpoint():
    T_bc = _down(0.5, 0.1, 0.5)
    c = _cand({0: (319.5, 239.5), 1: (319.5, 239.5)})
    assert spot_on_table(c, T_bc, CAM, 0.05) == pytest.approx([0.5, 0.1, 0.05], abs=1e-3)
    up = look_at(np.array([0.5, 0.0, 0.3]), np.array([0.5, 0.0, 0.6]))
    assert spot_on_table(c, up, CAM, 0.0) is None
    views = [look_at(np.array([0.3, 0.0, 0.2]), np.zeros(3)), look_at(np.array([0.0, 0.3, 0.2]), np.zeros(3))]
    T_obj = np.eye(4)
    T_cam = look_at(np.array([0.1, 0.4, 0.3]), np.zeros(3))
    assert nearest_view(views, None, T_obj, T_cam) is not None
    assert np.allclose(nearest_view(views, None, T_obj, T_cam), views[1])
    assert nearest_view(None, views[0], T_obj, T_cam) is views[0]
    assert nearest_view(views, views[0], None, T_cam) is views[0]
    # without a pose the re-look turns the object so that its support view faces the camera's side
    spot = np.array([0.5, 0.0, 0.05])
    T_bc = look_at(np.array([0.2, 0.0, 0.5]), spot)
    T_bo = pseudo_pose(spot, views[1], T_bc, 0.0)
    sup_dir = T_bo[:3, :3] @ np.array([0.0, 1.0, 0.0])
    assert sup_dir[0] < -0.99 and T_bo[2, 3] == 0.0


def test_drop_masked_keypoints():
    mask = np.zeros((480, 640), bool)
    mask[400:, 200:440] = True
    a = Instance(keypoints={0: (300.0, 450.0), 1: (100.0, 100.0), 2: (120.0, 110.0)}, score=0.5,
                 keypoint_scores={0: 0.5, 1: 0.5, 2: 0.5}, edges=[(0, 1), (1, 2)])
    b = Instance(keypoints={0: (300.0, 470.0)}, score=0.4)
    c = Instance(keypoints={0: (10.0, 10.0), 1: (20.0, 20.0)}, score=0.3)
    out = drop_masked([a, b, c], mask)
    assert out == [a, c] and set(a.keypoints) == {1, 2} and a.edges == [(1, 2)] and set(a.keypoint_scores) == {1, 2}


@pytest.mark.parametrize("obj, seed, distractors", [("drill", 3, 0), ("paper_box", 4, 1), ("hammer", 3, 0),
                                                    ("hammer", 51001, 1)])
def test_clutter_places_a_touching_row(obj, seed, distractors):
    """--clutter: 3 instances in a row, neighbours 0-1 cm apart (footprints), none inside another after settling;
    the hammer (an object another can lie across) has 2 in the row and the third across the first one's grip.
    Hammer seed 51001: the row first drawn runs across the workspace's short side and cannot fit; it is turned."""
    from robot.geometry.footprint import footprint_overlap
    from robot.geometry.pose import lean_deg
    from sim_scenes.scene import SceneConfig, build_scene, footprint_rect

    scene = build_scene(SceneConfig(object=obj, n_instances=3, seed=seed, clutter=True, distractors=distractors))
    scene.settle()
    assert not [p for p in scene.penetrations() if p[2] > 0.002]
    row = 2 if scene.object_model.crossing_x is not None else 3
    xy = np.array([scene.instance_pose(i)[:2, 3] for i in range(row)])
    width = float(np.diff(footprint_rect(scene.object_model)[:, 1])[0])
    nearest = [min(np.linalg.norm(xy[i] - xy[j]) for j in range(row) if j != i) for i in range(row)]
    assert all(width - 0.002 < d < width + 0.045 for d in nearest), (nearest, width)
    if row == 2:
        T_top, T_low = scene.instance_pose(2), scene.instance_pose(0)
        assert 8.0 < lean_deg(T_top) < 20.0 and T_top[2, 3] > 0.015 and scene.model.opt.noslip_iterations > 0
        assert footprint_overlap(T_top, T_low, scene.object_model.size) > 0.05
    plain = build_scene(SceneConfig(object=obj, n_instances=3, seed=seed, distractors=distractors))
    assert not np.allclose(xy, [plain.instance_pose(i)[:2, 3] for i in range(row)], atol=0.01)
    assert plain.model.opt.noslip_iterations == 0


def _border_then_whole(empty_looks: int):
    """A camera pose over the table, and the looks a test surveyor sees: an instance cut by the image border (no
    pose), `empty_looks` empty frames, then two whole instances at base y 0.05 and -0.1; and a small test card."""
    from types import SimpleNamespace

    T_bc = _down(0.5, 0.0, 0.5)
    T_a, T_b = np.eye(4), np.eye(4)
    T_a[:3, 3] = [0.5, 0.05, 0.0]
    T_b[:3, 3] = [0.45, -0.1, 0.0]
    whole = {0: (300.0, 200.0), 1: (340, 200), 2: (340, 260), 3: (300, 260)}
    looks = iter([[Candidate(Instance(keypoints={0: (3.0, 240.0), 1: (40.0, 250.0)}, score=0.4),
                             PoseEstimate(None, float("inf"), [], "only 2 keypoints"), None)]]
                 + [[] for _ in range(empty_looks)] + [[_cand(whole, T_a), _cand(whole, T_b)]])
    return T_bc, looks, SimpleNamespace(size=np.array([0.1, 0.06, 0.05]), keypoints_3d=np.zeros((4, 3)))


def test_surveyor_relooks_once_at_a_partial_detection_and_goes_back_up():
    """Survey view 1 sees an instance cut by the image border (no pose), view 2 sees nothing: one re-look from its
    support view finds it whole; the arm returns to a survey view afterwards; instances come out left to right."""
    from types import SimpleNamespace

    from robot.perception.survey import Surveyor

    T_bc, looks, card = _border_then_whole(1)
    moves = []
    sv = Surveyor(lambda: SimpleNamespace(candidates=next(looks), T_base_camera=T_bc), moves.append,
                  lambda T: np.full(6, 9.0), lambda T_bo, T_ov: [T_bc], CAM, None, card, 0.0)
    q1, q2 = np.zeros(6), np.ones(6)
    res = sv.run([q1, q2])
    assert res.views == 2 and res.relooks == 1 and res.detections == 3
    assert [m[0] for m in moves] == [0.0, 1.0, 9.0, 0.0]  # views, the re-look, back up where it was seen
    assert [f.cand.T_base_object[1, 3] for f in res.found] == [0.05, -0.1]
    assert all(f.relooked for f in res.found)


def test_a_relook_whose_way_down_is_blocked_is_skipped_and_the_next_view_tried():
    """The re-look's support view cannot be reached (the guarded way down met something): it is skipped, counted
    as blocked, and the next reachable view finds the instance whole."""
    from types import SimpleNamespace

    from robot.perception.survey import Surveyor

    T_bc, looks, card = _border_then_whole(0)
    moves, logs = [], []

    def move_to(q):
        moves.append(q[0])
        return len(moves) != 2  # the first re-look's pose (the second move): blocked on the way down

    sv = Surveyor(lambda: SimpleNamespace(candidates=next(looks), T_base_camera=T_bc), move_to,
                  lambda T: np.full(6, 8.0 + len(moves)), lambda T_bo, T_ov: [T_bc, _down(0.5, 0.05, 0.45)], CAM, None,
                  card, 0.0, log=logs.append)
    res = sv.run([np.zeros(6)])
    assert res.blocked == 1 and res.relooks == 2 and len(res.found) == 2
    assert len(moves) == 5 and moves[0] == moves[2] == moves[4] == 0.0  # view, blocked re-look, back to the
    assert moves[1] != moves[3]  # view, the next re-look pose (another one), back up
    assert any("re-look 1 skipped: the way down to it is blocked" in m for m in logs)


def test_surveyor_relooks_a_second_time_from_another_view_when_the_first_gives_no_pose():
    """The support view's re-look sees the instance again without a pose (another duplicate's keypoints mixed in):
    one more re-look from the next reachable view finds it whole; then the spot is done."""
    from types import SimpleNamespace

    from robot.perception.survey import Surveyor

    T_bc, T_bc2 = _down(0.5, 0.0, 0.5), _down(0.45, 0.0, 0.5)
    T_a = np.eye(4)
    T_a[:3, 3] = [0.5, 0.05, 0.0]
    whole = {0: (300.0, 200.0), 1: (340, 200), 2: (340, 260), 3: (300, 260)}
    refused = Candidate(Instance(keypoints=whole, score=0.4), PoseEstimate(None, 30.0, [], "the pose is +7 cm off the support surface"), None)
    looks = iter([[refused], [refused], [_cand(whole, T_a)]])
    moves = []
    sv = Surveyor(lambda: SimpleNamespace(candidates=next(looks), T_base_camera=T_bc), moves.append,
                  lambda T: np.full(6, 9.0 if T[0, 3] == 0.5 else 8.0), lambda T_bo, T_ov: [T_bc, T_bc2], CAM, None,
                  SimpleNamespace(size=np.array([0.1, 0.06, 0.05]), keypoints_3d=np.zeros((4, 3))), 0.0)
    res = sv.run([np.zeros(6)])
    assert res.relooks == 2 and len(res.found) == 1 and res.found[0].relooked
    assert [m[0] for m in moves] == [0.0, 9.0, 0.0, 8.0, 0.0]  # survey, support re-look, up, other view, up


def test_relook_views_that_keep_the_upper_arm_out_come_first():
    """The same scene, but the support view's joints (9) would rest the upper arm on objects: the other view (8)
    re-looks first, and the support view after it when that gives no pose."""
    from types import SimpleNamespace

    from robot.perception.survey import Surveyor

    T_bc, T_bc2 = _down(0.5, 0.0, 0.5), _down(0.45, 0.0, 0.5)
    whole = {0: (300.0, 200.0), 1: (340, 200), 2: (340, 260), 3: (300, 260)}
    refused = Candidate(Instance(keypoints=whole, score=0.4), PoseEstimate(None, 30.0, [], "the pose is +7 cm off the support surface"), None)
    looks = iter([[refused], [refused], [refused]])
    moves = []
    sv = Surveyor(lambda: SimpleNamespace(candidates=next(looks), T_base_camera=T_bc), moves.append,
                  lambda T: np.full(6, 9.0 if T[0, 3] == 0.5 else 8.0), lambda T_bo, T_ov: [T_bc, T_bc2], CAM, None,
                  SimpleNamespace(size=np.array([0.1, 0.06, 0.05]), keypoints_3d=np.zeros((4, 3))), 0.0,
                  keeps_out=lambda q: q[0] != 9.0)
    res = sv.run([np.zeros(6)])
    assert res.relooks == 2
    assert [m[0] for m in moves] == [0.0, 8.0, 0.0, 9.0, 0.0]


def test_a_spot_never_posed_is_unresolved_and_warns_an_index_pick_to_its_right():
    """Both re-looks of a spot still give no pose: the survey reports it unresolved, and an index pick whose
    instance lies to its right (smaller base y) gets a warning that the count may be off; one to its left not."""
    from types import SimpleNamespace

    from robot.tasks.pick import PickRun
    from robot.perception.survey import Surveyor

    T_bc, T_bc2 = _down(0.5, 0.0, 0.5), _down(0.45, 0.0, 0.5)
    whole = {0: (300.0, 200.0), 1: (340, 200), 2: (340, 260), 3: (300, 260)}
    refused = Candidate(Instance(keypoints=whole, score=0.4), PoseEstimate(None, 30.0, [], "the pose is +7 cm off the support surface"), None)
    looks = iter([[refused], [refused], [refused]])
    sv = Surveyor(lambda: SimpleNamespace(candidates=next(looks), T_base_camera=T_bc), lambda q: None,
                  lambda T: np.full(6, 9.0 if T[0, 3] == 0.5 else 8.0), lambda T_bo, T_ov: [T_bc, T_bc2], CAM, None,
                  SimpleNamespace(size=np.array([0.1, 0.06, 0.05]), keypoints_3d=np.zeros((4, 3))), 0.0)
    res = sv.run([np.zeros(6)])
    assert res.relooks == 2 and not res.found and len(res.unresolved) == 1
    spot = res.unresolved[0]
    run = SimpleNamespace(s=SimpleNamespace(card=SimpleNamespace(size=np.array([0.1, 0.06, 0.05]))), policy=1)
    right, left = np.eye(4), np.eye(4)
    right[1, 3], left[1, 3] = spot[1] - 0.15, spot[1] + 0.15
    assert "instance index 1 may be off by one: something at" in PickRun._index_warning(run, right, res)
    assert PickRun._index_warning(run, left, res) is None  # nothing unposed to its left: the count holds


def test_an_index_whose_neighbour_stands_behind_it_is_a_tie():
    """Two drills 3 mm apart across (one behind the other): the survey's mm errors can swap them, so the pick warns."""
    from types import SimpleNamespace

    from robot.tasks.pick import PickRun

    def at(x, y):
        T = np.eye(4)
        T[:2, 3] = x, y
        return SimpleNamespace(T_base_object=T)

    ordered = [at(0.45, 0.24), at(0.46, 0.013), at(0.32, -0.001), at(0.63, -0.004)]
    run = SimpleNamespace(policy=3, TIE_M=PickRun.TIE_M)
    assert "instance index 3 is a tie with index 2: they stand 3 mm apart" in PickRun._tie_warning(run, ordered[3], ordered)
    run.policy = 1
    assert PickRun._tie_warning(run, ordered[1], ordered) is None  # 14 mm from the next: the order holds


def test_merge_joins_a_long_objects_estimates_along_its_length_but_not_touching_neighbours():
    """Two estimates of one screwdriver 3 cm apart along its length (over the 2.1 cm merge radius) are one
    instance (their footprints share ~88 %); a neighbour touching it side by side stays a second instance."""
    from robot.perception.survey import Found, merge, merge_radius

    size = np.array([0.24, 0.046, 0.042])
    def found_at(x, y):
        T = np.eye(4)
        T[:3, 3] = [x, y, 0.0]
        return Found(_cand({0: (1.0, 1.0)}, T), [1], "")
    found = []
    merge(found, found_at(0.50, 0.0), merge_radius(size), size)
    merge(found, found_at(0.53, 0.0), merge_radius(size), size)
    assert len(found) == 1 and found[0].views == [1]
    merge(found, found_at(0.50, 0.048), merge_radius(size), size)
    assert len(found) == 2
    merge(found, found_at(0.53, 0.0), merge_radius(size))  # without the footprint: 3 cm apart is two
    assert len(found) == 3


def _screwdriver_estimate(x, y, yaw, views, reproj):
    """A survey entry at base (x, y) turned yaw deg, seen in `views` with that reprojection error."""
    return Found(Candidate(Instance({0: (1.0, 1.0)}, 0.6), PoseEstimate(np.eye(4), reproj, [0], ""),
                           _yawed(x, y, yaw)), views, "")


def test_an_estimate_overlapping_a_better_supported_one_is_dropped():
    """Between two touching screwdrivers (footprints apart) a one-view estimate straddles them, sharing ~48 % of
    its footprint with one: solid objects cannot overlap, so the one-view estimate goes; the neighbours stay."""
    from robot.perception.survey import Found, drop_overlapping

    size = np.array([0.24, 0.046, 0.042])
    est = _screwdriver_estimate
    a, b, c = (est(0.521, -0.015, -75.9, [2, 3, 5], 2.0), est(0.487, -0.040, -85.6, [8], 14.5),
               est(0.466, -0.054, -74.1, [2, 3, 6], 3.4))
    logged = []
    assert drop_overlapping([a, b, c], size, log=logged.append) == [a, c]
    assert "dropped the estimate at (0.49, -0.04) m (1 view(s))" in logged[0]
    assert drop_overlapping([a, c], size) == [a, c]


def test_an_estimate_wedged_between_two_better_supported_ones_is_dropped():
    """Screwdriver 1029's survey: a one-view estimate between two real screwdrivers 7.8 cm apart shares 26 % of its
    footprint with one and 28 % with the other (each under the 30 % limit, together over it): no 4.6 cm wide
    screwdriver fits in the 3.2 cm between them, so it goes; the others stay."""
    from robot.perception.survey import Found, drop_overlapping

    size = np.array([0.24, 0.046, 0.042])
    est = _screwdriver_estimate
    a, b, c = (est(0.602, 0.005, -74.4, [2, 3, 5, 11, 12], 2.9), est(0.565, -0.005, -59.8, [10], 18.2),
               est(0.526, -0.017, -79.9, [2, 3, 5, 8, 9, 11], 3.6))
    far = est(0.372, -0.006, -115.9, [5, 6, 7], 4.0)
    logged = []
    assert drop_overlapping([a, b, c, far], size, log=logged.append) == [a, c, far]
    assert "(0.56, -0.01) m (1 view(s))" in logged[0] and "26 %" in logged[0] and "28 %" in logged[0]


def _yawed(x, y, yaw_deg, z=0.0, lean_deg=0.0):
    """A base-frame pose at (x, y, z) turned yaw_deg, leaning lean_deg about its own y axis."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    cp, sp = np.cos(np.radians(lean_deg)), np.sin(np.radians(lean_deg))
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    T[:3, 3] = x, y, z
    return T


HAMMER_SIZE = np.array([0.248, 0.176, 0.04])


def test_crossing_estimates_of_an_object_that_may_lie_across_stay_two():
    """Two hammer estimates 6 cm apart whose axes cross at 90 deg: for an object that always stands upright they are
    one (centres within the merge radius) and the overlap rule keeps one; for one that may lie across another they
    are two, and both stand once one is known to lie across the other."""
    from robot.geometry.footprint import crossing, same_instance
    from robot.perception.survey import drop_overlapping

    T_a, T_b = _yawed(0.5, 0.0, 30.0), _yawed(0.55, -0.03, 120.0, z=0.025, lean_deg=12.0)
    assert crossing(T_a, T_b) and not crossing(T_a, _yawed(0.5, 0.1, 30.0 + 170.0))
    assert same_instance(T_a, T_b, HAMMER_SIZE) and not same_instance(T_a, T_b, HAMMER_SIZE, may_cross=True)
    r = merge_radius(HAMMER_SIZE)

    def found(T, views):
        c = Candidate(Instance({k: (100.0 + k, 100.0) for k in range(5)}, 0.6), PoseEstimate(np.eye(4), 2.0,
                                                                                       list(range(5))), T)
        return Found(c, views, "")
    one = []
    merge(one, found(T_a, [1, 2]), r, HAMMER_SIZE)
    merge(one, found(T_b, [3]), r, HAMMER_SIZE)
    two = []
    merge(two, found(T_a, [1, 2]), r, HAMMER_SIZE, may_cross=True)
    merge(two, found(T_b, [3]), r, HAMMER_SIZE, may_cross=True)
    assert len(one) == 1 and len(two) == 2
    assert drop_overlapping(list(two), HAMMER_SIZE) == [two[0]]
    two[0].covered_by = two[1]
    assert drop_overlapping(list(two), HAMMER_SIZE) == two


def _crossing_surveyor(*looks_after: list):
    """A surveyor whose one survey view sees two crossing hammers, both upright, then whose close looks see
    `looks_after` in turn (lists of base-frame poses; its looks alternate between the two, two views each)."""
    from types import SimpleNamespace

    from robot.perception.survey import Surveyor

    T_bc = _down(0.5, 0.0, 0.5)
    whole = {0: (300.0, 200.0), 1: (340, 200), 2: (340, 260), 3: (300, 260), 4: (320, 230)}
    looks = iter([[_cand(whole, T) for T in [_yawed(0.5, 0.0, 30.0), _yawed(0.55, -0.03, 120.0)]]]
                 + [[_cand(whole, T) for T in look] for look in looks_after])
    card = SimpleNamespace(size=HAMMER_SIZE, keypoints_3d=np.zeros((5, 3)), max_lean_deg=30.0)
    logged = []
    sv = Surveyor(lambda: SimpleNamespace(candidates=next(looks), T_base_camera=T_bc), lambda q: None,
                  lambda T: np.full(6, 9.0), lambda T_bo, T_ov: [T_bc, _down(0.5, 0.01, 0.45)], CAM, None, card, 0.0,
                  log=logged.append)
    return sv.run([np.zeros(6)]), logged


def test_a_close_look_tells_which_of_two_crossing_instances_lies_on_the_other():
    """The survey view poses two crossing hammers upright; the close look at the first sees it leaning 12 deg, raised
    over the second, and the second upright: the first lies across the second, takes its leaning pose, and the
    second is covered. A lean whose bottom is not raised where it overlaps the other is no lying across."""
    lean_a = _yawed(0.505, 0.002, 31.0, z=0.03, lean_deg=12.0)
    res, logged = _crossing_surveyor([lean_a, _yawed(0.551, -0.031, 121.0)], [_yawed(0.549, -0.029, 119.0)])
    assert len(res.found) == 2 and res.relooks == 1  # told apart by the first look: the second is not taken
    top, low = sorted(res.found, key=lambda f: f.covered_by is not None)
    assert top.covered_by is None and low.covered_by is top
    assert np.allclose(top.cand.T_base_object, lean_a) and low.cand.T_base_object[2, 3] == 0.0
    assert any("lies across the one at (0.55, -0.03) m (seen leaning 12 deg over it in 1 of 2 looks, the other never "
               "in 2)" in line for line in logged)
    # a false lean (a neighbour's keypoints mixed in) whose bottom is 6 mm up where it overlaps the other: no rest
    res, logged = _crossing_surveyor([_yawed(0.5, 0.0, 30.0, z=0.006, lean_deg=8.0), _yawed(0.551, -0.031, 121.0)],
                                     *[[_yawed(0.549, -0.029, 119.0)]] * 3)
    assert len(res.found) == 1 and any("neither is seen lying across" in line for line in logged)


def test_crossing_estimates_no_close_look_sees_lying_across_are_left_to_the_overlap_rule():
    """Neither close look sees a leaning pose (two crossing estimates of one upright hammer, one of them wrong), from
    the support views nor from the next ones (two per instance): the overlap rule keeps one of them."""
    res, logged = _crossing_surveyor(*[[_yawed(0.5, 0.0, 30.0)]] * 4)
    assert len(res.found) == 1 and res.found[0].covered_by is None and res.relooks == 4
    assert any("neither is seen lying across the other" in line for line in logged)


def _box_card():
    """A small test card (10 x 6 x 5 cm, four keypoints on its top) and its keypoints' pixels in a view."""
    from types import SimpleNamespace

    kp3d = np.array([[0.03, 0.02, 0.05], [-0.03, 0.02, 0.05], [-0.03, -0.02, 0.05], [0.03, -0.02, 0.05]])
    card = SimpleNamespace(size=np.array([0.1, 0.06, 0.05]), keypoints_3d=kp3d)

    def project(T_bc, T_bo):
        T = np.linalg.inv(T_bc) @ T_bo
        X = kp3d @ T[:3, :3].T + T[:3, 3]
        return {k: (float(CAM.K[0, 0] * x / z + CAM.K[0, 2]), float(CAM.K[1, 1] * y / z + CAM.K[1, 2]))
                for k, (x, y, z) in enumerate(X)}
    return card, project


def _refused(kps: dict) -> Candidate:
    return Candidate(Instance(keypoints=kps, score=0.5), PoseEstimate(None, 40.0, [], "the pose is -14 cm off the "
                                                                      "support surface"), None)


def test_a_detection_with_two_keypoints_on_a_posed_estimate_and_all_on_its_box_is_explained():
    """Drill seed 0's false spot: a detection of a posed instance with two keypoints where the pose puts them and
    two misplaced (still on its box) is that instance; with one of them off its box, or only one keypoint where
    the pose puts it, it is not."""
    from robot.perception.survey import Surveyor

    card, project = _box_card()
    T_bc, T_a = _down(0.5, 0.0, 0.5), np.eye(4)
    T_a[:3, 3] = [0.5, 0.02, 0.0]
    uv = project(T_bc, T_a)  # the box spans about 111 x 67 px here
    sv = Surveyor(lambda: None, lambda q: None, lambda T: None, lambda T_bo, T_ov: [], CAM, None, card, 0.0)
    found = [Found(_cand(uv, T_a), [1], "")]
    misplaced = {0: uv[0], 1: (uv[1][0] + 3.0, uv[1][1]), 2: (uv[2][0] + 50.0, uv[2][1]), 3: (uv[3][0], uv[3][1] - 40)}
    assert sv._explained(_refused(misplaced), T_bc, found)
    off_box = {**misplaced, 3: (uv[3][0], uv[3][1] + 150.0)}
    assert not sv._explained(_refused(off_box), T_bc, found)
    one = {**misplaced, 1: (uv[1][0] + 30.0, uv[1][1])}
    assert not sv._explained(_refused(one), T_bc, found)


def _evidence_run(again: bool, moves_keep_clear: bool = False):
    """The pick's re-look rules on one unexplained refused detection; the re-look from its support view sees it
    again (`again`) or nothing, one from the other view a whole instance there. Returns (result, joint moves, log)."""
    from types import SimpleNamespace

    from robot.perception.survey import Surveyor

    card, project = _box_card()
    T_bc, T_bc2, T_a = _down(0.5, 0.0, 0.5), _down(0.45, 0.0, 0.5), np.eye(4)
    T_a[:3, 3] = [0.5, 0.0, 0.0]
    looks = iter([[_refused(project(T_bc, T_a))], [_refused(project(T_bc, T_a))] if again else [],
                  [_cand(project(T_bc, T_a), T_a)]])
    moves, lines = [], []
    sv = Surveyor(lambda: SimpleNamespace(candidates=next(looks), T_base_camera=T_bc), lambda q: moves.append(q[0]),
                  lambda T: np.full(6, 9.0 if T[0, 3] == 0.5 else 8.0), lambda T_bo, T_ov: [T_bc, T_bc2], CAM, None,
                  card, 0.0, log=lines.append, relook_posed=False, relook_min_keypoints=3,
                  moves_keep_clear=moves_keep_clear)
    return sv.run([np.zeros(6)]), moves, lines


def test_a_refused_spot_gets_a_second_relook_only_with_new_evidence_there():
    """The first re-look sees nothing at the spot: no second one, the spot stays unresolved; it sees the refused
    detection again: the second re-look from the other view finds the instance."""
    res, moves, lines = _evidence_run(False)
    assert res.relooks == 1 and not res.found and len(res.unresolved) == 1
    assert any("no second re-look at (0.50, 0.00) m" in s for s in lines)
    res, moves, lines = _evidence_run(True)
    assert res.relooks == 2 and len(res.found) == 1
    assert moves == [0.0, 9.0, 0.0, 8.0, 0.0]  # survey, support re-look, up, other view, up


def test_with_moves_that_keep_the_clearance_relooks_do_not_return_to_the_survey_view():
    """move_to keeps the tool above the clearance itself (the pick's move_joints_clear): from one re-look straight
    to the next, and the last one is where the survey ends (the servo's first view follows from there)."""
    res, moves, _ = _evidence_run(True, moves_keep_clear=True)
    assert res.relooks == 2 and len(res.found) == 1
    assert moves == [0.0, 9.0, 8.0]


def test_a_low_survey_view_near_the_base_is_raised_and_still_aimed_at_its_spot():
    """Where backing a low survey view off along its axis is out of reach (near the base the camera would come
    closer to it), PickRun._reach_survey raises the camera instead, looking at the point the view looked at from
    the plan's distance, until the arm keeps clear_z."""
    from types import SimpleNamespace

    from fakes.kinematic_arm import KinematicArm
    from robot.motion.controller import Controller
    from robot.motion.kinematics import URKinematics
    from robot.perception.survey import survey_distance
    from robot.tasks.pbvs import PBVSConfig, PBVSPicker
    from robot.tasks.pick import SURVEY_BACK_M, PickRun

    T_tcp, T_cam = np.eye(4), np.eye(4)
    T_tcp[2, 3] = 0.12
    T_cam[:3, 3] = [0.0, -0.08, 0.03]
    kin = URKinematics(T_tool0_tcp=T_tcp, T_tool0_camera=T_cam)
    ctrl = Controller(kin)

    class Arm(KinematicArm):
        def __init__(self):
            self.kin, self.ctrl, self.q = kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0])

        def move_joints(self, q, speed=0.5, accel=1.0): self.q = np.array(q, float)
        def move_linear(self, T, speed=0.1, accel=0.5): ...
        def camera_frame(self): ...
        def camera_info(self): ...

    camera = CameraInfo(640, 480, np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), np.zeros(5))
    size = np.array([0.16, 0.11, 0.08])
    run = object.__new__(PickRun)
    run.s = SimpleNamespace(backend=Arm(), card=SimpleNamespace(size=size), perception=SimpleNamespace(camera=camera))
    run.ctrl, run.log, run.survey_fill = ctrl, (lambda s: None), 0.55
    run.cfg = PBVSConfig(clear_z=0.30)
    d = survey_distance(camera, size, run.survey_fill)
    aim = np.array([0.55, 0.0, 0.04])
    T = look_at(aim + d * np.array([-np.cos(np.radians(55)), 0.0, np.sin(np.radians(55))]), aim)
    reach = PickRun._reach.__get__(run)
    run._reach = lambda Tc: None if Tc[0, 3] < T[0, 3] - 1e-6 else reach(Tc)  # nothing farther back is reachable
    picker = PBVSPicker(run.s.backend, ctrl, run.s.card, run.cfg, log=run.log)
    q = reach(T)
    assert q is not None and picker.lowest(q) < 0.30
    q2 = run._reach_survey(T)
    assert picker.lowest(q2) >= 0.30
    T2 = kin.fk(q2, "camera")
    assert 0.0 < T2[2, 3] - T[2, 3] <= SURVEY_BACK_M + 1e-9 and np.allclose(T2[:2, 3], T[:2, 3], atol=2e-3)
    ray = aim - T2[:3, 3]
    assert np.linalg.norm(np.cross(ray / np.linalg.norm(ray), T2[:3, 2])) < 3e-3  # still aimed at the same point


def test_a_detection_mixing_two_posed_neighbours_keypoints_is_explained():
    """Two touching boxes, both posed; a third detection groups keypoints of the one with keypoints of the other
    (its pose refused, far off the table: the sim's paper boxes and extinguishers). Every keypoint lies on a posed
    box, so it is those two, not an object of its own; with one keypoint off both boxes it is not explained."""
    from robot.perception.survey import Surveyor

    card, project = _box_card()
    T_bc, T_a, T_b = _down(0.5, 0.03, 0.5), np.eye(4), np.eye(4)
    T_a[:3, 3] = [0.5, 0.0, 0.0]
    T_b[:3, 3] = [0.5, 0.062, 0.0]
    ua, ub = project(T_bc, T_a), project(T_bc, T_b)
    sv = Surveyor(lambda: None, lambda q: None, lambda T: None, lambda T_bo, T_ov: [], CAM, None, card, 0.0)
    found = [Found(_cand(ua, T_a), [1], ""), Found(_cand(ub, T_b), [1], "")]
    mixed = {0: ua[1], 1: ua[2], 2: ub[0], 3: ub[3]}  # ids on the other's corners: no pose explains them by id
    assert sv._explained(_refused(mixed), T_bc, found)
    off = {**mixed, 3: (ub[3][0], ub[3][1] + 200.0)}
    assert not sv._explained(_refused(off), T_bc, found)
    assert not sv._explained(_refused(mixed), T_bc, [found[0]])  # half of it on no posed box


def _empty_view_run(seen_again: bool, max_miss: float = 0.05):
    """Three survey views over a box-card detection at (0.5, 0) beside a whole instance at (0.42, 0.06) that all
    three pose (so these views miss 1 in 5 of what stands in them, with the prior): the first sees the detection
    refused (no pose), the second (10 cm aside) and third (from (0.5, 0.1)) have its spot well in view and see
    nothing there, or (`seen_again`) the third sees it refused again; a fourth, 0.6 m off, never had it in view.
    Returns (surveyor, result, log)."""
    from types import SimpleNamespace

    from robot.perception.survey import Surveyor

    card, project = _box_card()
    T_a, T_b = np.eye(4), np.eye(4)
    T_a[:3, 3], T_b[:3, 3] = [0.5, 0.0, 0.0], [0.42, 0.06, 0.0]
    cams = [_down(0.5, 0.0, 0.5), _down(0.4, 0.0, 0.5), _down(0.5, 0.1, 0.5), _down(0.5, 0.6, 0.5)]
    b = [[_cand(project(T, T_b), T_b)] for T in cams[:3]]
    frames = iter([b[0] + [_refused(project(cams[0], T_a))], b[1],
                   b[2] + ([_refused(project(cams[2], T_a))] if seen_again else []), [], [], [], []])
    cam_it = iter(cams + [cams[0]] * 3)
    lines = []
    sv = Surveyor(lambda: SimpleNamespace(candidates=next(frames), T_base_camera=next(cam_it)), lambda q: None,
                  lambda T: np.zeros(6), lambda T_bo, T_ov: [cams[0]], CAM, None, card, 0.0, log=lines.append,
                  relook_posed=False, relook_min_keypoints=3, max_miss=max_miss, tries_per_spot=1)
    return sv, sv.run([np.zeros(6)] * 4), lines


def test_no_relook_where_other_survey_views_had_the_spot_in_view_and_saw_nothing():
    """One view's refused detection that two other views, with its spot well inside them, did not see at all, in a
    survey whose views missed 1 in 5 (0.2 ** 2 <= 0.05), is a false grouping: no re-look, the spot unresolved; seen
    again (refused) by one of them it is evidence (here the two views pose it together); a stricter bound, or the
    rule off, re-looks; the far view never counts."""
    sv, res, lines = _empty_view_run(False)
    spot = res.unresolved[0]
    assert sv.empty_at(spot, _down(0.5, 0.0, 0.5)) == [2, 3]
    assert sv.miss_rate(res.found) == pytest.approx(0.2)
    assert res.relooks == 0 and len(res.unresolved) == 1 and len(res.found) == 1
    assert any("survey view(s) 2, 3 had it well in view" in s and "4.0 % likely" in s for s in lines)
    sv, res, lines = _empty_view_run(True)
    assert sv.empty_at(spot, _down(0.5, 0.0, 0.5)) == [2]
    assert not any("had it well in view" in s for s in lines)
    assert len(res.found) == 2 and sum(f.multiview for f in res.found) == 1  # the two views' keypoints together
    for bound in (0.03, 0.0):
        _, res, lines = _empty_view_run(False, max_miss=bound)
        assert res.relooks == 1 and any("survey view(s) 2, 3 had it in view, nothing there; they missed 20 %" in s for s in lines)
