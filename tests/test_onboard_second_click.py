"""A second click (robot.tasks.onboard.Onboarder.second_click): where one view cannot fix a keypoint's depth, its
position in another view places it by the two exact rays; which views are asked, and what a missing answer does."""
from types import SimpleNamespace

import numpy as np

from robot.backends.base import CameraInfo
from robot.geometry.frames import look_at
from robot.tasks.onboard import OnboardConfig, Onboarder, View

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
X = np.array([0.5, 0.05, 0.06])  # the keypoint, base frame; the table at z = 0


def _onboarder(answer, asked: list, aimed_views: int = 0) -> Onboarder:
    ob = Onboarder.__new__(Onboarder)  # only what second_click needs: intrinsics, the setup's answer, the config
    ob.K = K
    ob.cfg = OnboardConfig(aimed_views=aimed_views)
    ob.log = lambda s: None

    def second_click(name, view, index):
        asked.append(index)
        return answer(view, index)

    ob.s = SimpleNamespace(camera=CameraInfo(640, 480, K, np.zeros(5)), table_z=0.0, second_click=second_click)
    return ob


def _views() -> list[View]:
    """The first view from 60 deg above the keypoint, then views whose rays meet its ray at 8, 40, 28 and 85 deg."""
    from scipy.spatial.transform import Rotation

    u0 = np.array([-np.cos(np.radians(60)), 0.0, np.sin(np.radians(60))])
    out = []
    for ang in (0, 8, 40, -28, 85):
        eye = X + 0.35 * Rotation.from_rotvec([0, np.radians(ang), 0]).apply(u0)
        out.append(View(np.zeros((480, 640, 3), np.uint8), look_at(eye, X), np.zeros(6), {}, "detected"))
    return out


def _pixel(ob: Onboarder, view: View) -> np.ndarray:
    return ob.project_distorted(X[None], view.T_base_camera)[0]


def test_two_exact_rays_place_the_keypoint_from_a_wrong_depth_guess():
    asked: list[int] = []
    ob = _onboarder(lambda v, i: _pixel(ob, v), asked)
    views = _views()
    uv0 = _pixel(ob, views[0])
    d = X - views[0].T_base_camera[:3, 3]
    X0 = X + 0.03 * d / np.linalg.norm(d)  # the ray fit's rival depth, 3 cm behind
    got = ob.second_click("tip", "two depths fit alike", views, uv0, X0)
    assert got is not None and np.linalg.norm(got[0] - X) < 1e-6 and got[2] < 1e-3
    assert asked == [2]  # the view nearest 40 deg of parallax is asked first, and one answer suffices
    assert got[1] == 2


def test_no_answer_no_point_and_only_views_at_a_good_angle_are_asked():
    asked: list[int] = []
    ob = _onboarder(lambda v, i: None, asked)  # the user cannot see it in any view offered
    views = _views()
    got = ob.second_click("tip", "no view confirms", views, _pixel(ob, views[0]), X)
    assert got is None
    # 8 deg of parallax is too little, 85 too much: the 40 deg view, then the 28 deg one
    assert 1 not in asked and 4 not in asked and sorted(asked) == [2, 3]


def test_a_click_off_the_first_ray_is_not_taken():
    asked: list[int] = []
    ob = _onboarder(lambda v, i: _pixel(ob, v) + [25.0, 0.0], asked)  # something else, off the epipolar line
    views = _views()
    assert ob.second_click("tip", "no view confirms", views, _pixel(ob, views[0]), X) is None


def test_without_a_second_click_source_nothing_is_asked():
    ob = _onboarder(lambda v, i: None, [])
    ob.s.second_click = None
    views = _views()
    assert ob.second_click("tip", "why", views, _pixel(ob, views[0]), X) is None


class _Arm:
    """A kinematic arm that is where it was last moved to, and a blank camera: what the aimed views need."""

    def __init__(self, kin, q):
        self.kin, self.q, self.moves = kin, np.asarray(q, float), []

    def move_joints(self, q, speed, acc):
        self.q = np.asarray(q, float)
        self.moves.append(self.q)

    def joint_positions(self):
        return self.q.copy()

    def tcp_pose(self):
        return self.kin.fk(self.q, "tool0")

    def camera_frame(self):
        return np.zeros((480, 640, 3), np.uint8)


def test_where_no_view_taken_shows_it_a_new_view_aimed_at_it_places_it_and_the_arm_comes_back():
    from robot.motion.controller import Controller
    from robot.motion.kinematics import build_kinematics

    T_tool0_camera = np.eye(4)
    T_tool0_camera[:3, 3] = [0.0, -0.05, 0.03]
    kin = build_kinematics("ur5", T_tool0_camera=T_tool0_camera)
    ctrl = Controller(kin)
    target = np.array([0.45, 0.1, 0.05])
    T_first = look_at(target + 0.3 * np.array([-0.5, 0.0, 0.866]), target)
    res = ctrl.solve_ik(np.array([0.0, -1.9, 1.9, -1.6, -1.57, 0.0]), T_first, "camera", max_steps=800)
    assert res.converged
    asked: list[int] = []
    ob = _onboarder(lambda v, i: None if v.source != "aimed" else _pixel(ob, v), asked, aimed_views=2)
    ob.kin, ob.ctrl = kin, ctrl
    arm = _Arm(kin, res.q)
    ob.s.backend, ob.s.T_tool0_camera, ob.s.table_z, ob.s.truth_view = arm, T_tool0_camera, -0.2, None
    ob.cfg.min_elevation_deg = 20.0
    global X
    X_saved, X = X, target
    try:
        first = View(np.zeros((480, 640, 3), np.uint8), T_first, res.q, {}, "user")
        others = [View(first.rgb, look_at(target + 0.3 * np.array([0.0, 0.0, 1.0]) + [0.1, 0.0, 0.0], target),
                       res.q, {}, "detected")]  # a view at a good angle, where the user cannot see it
        uv0 = _pixel(ob, first)
        d = target - T_first[:3, 3]
        X0 = target + 0.02 * d / np.linalg.norm(d)  # the wide fit's guess, 2 cm behind: the new view aims there
        got = ob.second_click("butt_end", "its depth fit is not sharp", [first] + others, uv0, X0)
    finally:
        X = X_saved
    assert got is not None and np.linalg.norm(got[0] - target) < 1e-5
    assert got[1] == 2  # past the views taken: a new one
    assert asked[0] == 1 and asked[-1] == 2
    assert len(arm.moves) >= 2 and np.allclose(arm.q, res.q)  # moved there, and back where it started
    aimed = kin.fk(arm.moves[0], "camera")
    ray = (aimed[:3, 3] - X0) / np.linalg.norm(aimed[:3, 3] - X0)
    back = -d / np.linalg.norm(d)
    assert abs(np.degrees(np.arccos(ray @ back)) - 40.0) < 1.0  # 40 deg from the first view's ray
    # without an answer there, the next views are at 25 and 55 deg, each reachable and looking at the guess
    ob.cfg.aimed_views = 3
    poses = ob.aimed_poses(X0, T_first, d / np.linalg.norm(d))
    tilts = [np.degrees(np.arccos((T[:3, 3] - X0) @ back / np.linalg.norm(T[:3, 3] - X0))) for _, T in poses]
    assert np.allclose(tilts, [40.0, 25.0, 55.0], atol=1.0), tilts
    assert all(np.allclose(kin.fk(q, "camera")[:3, :3] @ [0, 0, 1], (X0 - T[:3, 3]) / np.linalg.norm(X0 - T[:3, 3]),
                           atol=1e-3) for q, T in poses)


def test_a_wide_depth_fit_no_second_click_placed_is_refused_while_enough_keypoints_remain():
    ob = _onboarder(lambda v, i: None, [])
    pts = {n: np.zeros(3) for n in "abcde"}
    seen, report = {n: [0] for n in pts}, {n: {"method": "ray photo-consistency"} for n in pts}
    dropped: list[str] = []
    refused = ob.settle_uncertain({"e": "not sharp"}, pts, seen, report, dropped, need=4)
    assert refused == {"e": "not sharp"} and dropped == ["e"] and "e" not in pts and "e" not in report
    # with only 4 keypoints the card needs it: kept, and the report says its depth is uncertain
    refused = ob.settle_uncertain({"d": "not sharp"}, pts, seen, report, dropped, need=4)
    assert refused == {} and "d" in pts and report["d"]["depth_uncertain"] == "not sharp"


def _fit(**kw):
    from robot.geometry.ray_refine import RayFit

    base = dict(point=X, ncc=0.95, n_views=4, depth_m=0.3, per_view=np.array([0.9, 0.95, 0.9, 0.85]),
                peak_width_m=0.001, small_shift_m=0.0005, small_ncc=0.95)
    return RayFit(**{**base, **kw})


def test_a_fit_is_in_doubt_when_wide_when_its_smaller_patch_fits_elsewhere_or_when_two_views_show_it_inverted():
    # detected in 6 views: the few-detections reason stays out of these
    ob = _onboarder(lambda v, i: None, [])
    assert ob._uncertain_why(_fit(), 6) is None
    assert "not sharp" in ob._uncertain_why(_fit(peak_width_m=0.006), 6)
    assert "smaller patch" in ob._uncertain_why(_fit(small_shift_m=0.0025), 6)
    assert ob._uncertain_why(_fit(small_shift_m=0.0025, small_ncc=0.3), 6) is None  # a plain small patch says nothing
    assert ob._uncertain_why(_fit(small_shift_m=0.0015), 6) is None
    assert "2 views show the inverse" in ob._uncertain_why(_fit(per_view=np.array([0.9, -0.5, 0.9, -0.4])), 6)
    assert ob._uncertain_why(_fit(per_view=np.array([0.9, -0.5, 0.9, 0.2])), 6) is None  # one such view may be occluded
    assert ob._uncertain_why(_fit(per_view=np.array([0.9, -1.0, 0.9, -1.0])), 6) is None  # -1: the patch left the image


def test_a_fit_detected_in_two_views_at_most_is_in_doubt_where_another_view_does_not_see_its_patch():
    ob = _onboarder(lambda v, i: None, [])
    lone = np.array([0.9, -0.13, 0.57, 0.91])  # the screwdriver's butt_end on seed 1515: found in the first view only
    assert "detected in 1 view(s) only" in ob._uncertain_why(_fit(per_view=lone), 1)
    assert "NCC -0.13" in ob._uncertain_why(_fit(per_view=lone), 2)
    assert ob._uncertain_why(_fit(per_view=lone), 3) is None  # three detections: enough evidence
    assert ob._uncertain_why(_fit(per_view=np.array([0.9, 0.16, 0.6, 0.9])), 1) is None  # every view sees it a bit
    assert ob._uncertain_why(_fit(per_view=np.array([0.9, -1.0, 0.6, 0.9])), 1) is None  # -1: the patch left the image
    assert ob._uncertain_why(_fit(), 1) is None


def test_a_far_weaker_small_patch_or_a_soft_fit_its_detections_miss_is_in_doubt():
    ob = _onboarder(lambda v, i: None, [])
    # the screwdriver's butt_end on seed 2121: the small patch 10 mm away, at NCC 0.47 (under the 2 mm rule's 0.5)
    assert "10.0 mm away along the ray (NCC 0.47)" in ob._uncertain_why(_fit(small_shift_m=0.010, small_ncc=0.47), 6)
    assert ob._uncertain_why(_fit(small_shift_m=0.010, small_ncc=0.1), 6) is None  # a plain small patch wanders
    assert ob._uncertain_why(_fit(small_shift_m=0.004, small_ncc=0.47), 6) is None  # near, and weaker: nothing
    # the watering can's handle_top on seed 1919: a 3 mm wide peak 0.27 above a rival, its detections 3.05 px off
    soft = dict(peak_width_m=0.003, rival_ncc=0.95 - 0.27)
    assert "soft (3 mm wide, 0.27 above another depth)" in ob._uncertain_why(_fit(**soft), 5, 3.05)
    assert ob._uncertain_why(_fit(**soft), 5, 2.0) is None  # its detections agree with the fit
    assert ob._uncertain_why(_fit(**soft), 5) is None  # no detections to compare
    assert ob._uncertain_why(_fit(peak_width_m=0.002, rival_ncc=0.68), 5, 3.05) is None  # a sharp peak
    assert ob._uncertain_why(_fit(peak_width_m=0.003, rival_ncc=0.55), 5, 3.05) is None  # clear of its rival


def test_the_detections_rms_against_a_point_is_their_reprojection_error():
    ob = _onboarder(lambda v, i: None, [])
    views = _views()[:2]
    det = [(views[0], _pixel(ob, views[0])), (views[1], _pixel(ob, views[1]) + [3.0, 4.0])]
    assert abs(ob._detections_rms(X, det) - np.sqrt(25.0 / 2)) < 1e-6
    assert ob._detections_rms(X, []) is None


def test_a_rival_depth_nearly_as_good_with_one_view_inverted_is_in_doubt():
    ob = _onboarder(lambda v, i: None, [])
    # the extinguisher's gauge on seed 2626 (8.6 mm off): a rival 0.072 below, one view inverted (-0.38)
    gauge = np.array([0.829, -0.38, 0.75, 0.256, 0.762, 0.149, 0.838])
    why = ob._uncertain_why(_fit(ncc=0.795, rival_ncc=0.723, per_view=gauge), 4)
    assert "nearly as well (0.07 below) and 1 view(s) show the inverse" in why
    assert ob._uncertain_why(_fit(ncc=0.795, rival_ncc=0.675, per_view=gauge), 4) is None  # 0.12 clear of its rival
    calm = gauge.copy()
    calm[1] = 0.2
    assert ob._uncertain_why(_fit(ncc=0.795, rival_ncc=0.723, per_view=calm), 4) is None  # no view sees it inverted
    calm[1] = -1.0
    assert ob._uncertain_why(_fit(ncc=0.795, rival_ncc=0.723, per_view=calm), 4) is None  # -1: the patch left the image


def test_a_fit_the_other_views_detections_disagree_with_is_in_doubt():
    from robot.tasks.onboard_evidence import Evidence

    ob = _onboarder(lambda v, i: None, [])
    D, P = ob.cfg.others_depth_mm, ob.cfg.others_px
    near = Evidence(4, 2.0, -(D + 0.5), D, 0.5, 1.0)  # their triangulation lies beyond the fit: the fit is too high
    assert f"triangulate {D + 0.5:.1f} mm from its depth fit" in ob._uncertain_why(_fit(), 5, 2.0, near)
    assert "nearer the camera (higher)" in ob._uncertain_why(_fit(), 5, 2.0, near)
    far = Evidence(4, 2.0, D + 0.5, -D, 0.5, 1.0)
    assert "farther from the camera (lower)" in ob._uncertain_why(_fit(), 5, 2.0, far)
    assert ob._uncertain_why(_fit(), 5, 2.0, Evidence(4, 2.0, D - 0.5, -1.0, 0.5, 1.0)) is None  # they agree
    assert ob._uncertain_why(_fit(), 5, 2.0, Evidence(4, 2.0, -(D - 0.5), 1.0, 0.5, 1.0)) is None
    off = Evidence(1, P + 0.5, None, None, None, None)  # one other detection, far off the fit's projection
    assert f"lies {P + 0.5:.1f} px off" in ob._uncertain_why(_fit(), 2, 2.0, off)
    assert ob._uncertain_why(_fit(), 3, 2.0, Evidence(2, P - 0.5, None, None, None, None)) is None
    # where the others triangulate, their depth decides: one of them far off is an outlier they outvote
    assert ob._uncertain_why(_fit(), 5, 2.0, Evidence(4, P + 5.0, 1.0, -1.0, 0.5, 1.0)) is None
    assert ob._uncertain_why(_fit(), 5, 2.0) is None  # no evidence passed: the other rules only


def test_the_extinguishers_silent_misses_on_2727_and_2929_are_in_doubt_by_their_other_views():
    from robot.tasks.onboard_evidence import Evidence

    ob = _onboarder(lambda v, i: None, [])
    # the gauge on 2727 (8.4 mm off, 7.2 mm too high): sharp, a rival 0.18 below, one view at -0.54
    gauge = _fit(rival_ncc=0.95 - 0.18, per_view=np.array([0.9, -0.54, 0.8, 0.7]))
    assert ob._uncertain_why(gauge, 5, 2.0) is None  # every rule on the fit alone lets it pass
    assert "triangulate 6.9 mm from its depth fit" in ob._uncertain_why(gauge, 5, 2.0, Evidence(4, 8.0, -6.9, 5.0, 3.1, 1.6))
    # the nozzle on 2929 (14.6 mm off, 13.7 mm too high): a rival 0.07 below, its most inverted view -0.29
    nozzle = _fit(rival_ncc=0.95 - 0.07, per_view=np.array([0.9, -0.29, 0.8, 0.7]))
    assert ob._uncertain_why(nozzle, 4, 2.0) is None
    assert "30.3 mm" in ob._uncertain_why(nozzle, 4, 2.0, Evidence(3, 11.6, -30.3, 29.6, 4.0, 1.4))


def test_a_fit_too_few_other_views_detected_has_no_independent_check_and_is_in_doubt():
    from robot.tasks.onboard_evidence import Evidence

    ob = _onboarder(lambda v, i: None, [])
    P, M = ob.cfg.others_px, ob.cfg.others_min_detections
    assert M == 2  # two other detections are the fewest that triangulate
    # the hammer's face on 3232 (9.3 mm off, 8.9 mm too high): one other detection, 6.3 px off, under P
    face = ob._uncertain_why(_fit(), 2, 2.0, Evidence(1, 6.33, None, None, None, None))
    assert face == ("only one other view detected it (6.3 px off the fit's projection): no independent check of its "
                    "depth, and the fit may have locked on another depth")
    none = ob._uncertain_why(_fit(), 1, None, Evidence(0, None, None, None, None, None))
    assert none.startswith("no other view detected it: no independent check of its depth")
    # one detection far off is still named by the px test first
    assert f"lies {P + 0.5:.1f} px off" in ob._uncertain_why(_fit(), 2, 2.0, Evidence(1, P + 0.5, None, None, None, None))
    # two or more that do not triangulate and lie within P: the px test alone, as before (the paper box's
    # corner_fragile on 3535, three at 7.0 px, 0.5 mm off)
    assert ob._uncertain_why(_fit(), 4, 2.0, Evidence(3, 6.96, None, None, None, None)) is None
    assert ob._uncertain_why(_fit(), 3, 2.0, Evidence(M, 1.0, None, None, None, None)) is None
    # a keypoint detected in the clicked view and two others that triangulate with it: no doubt
    assert ob._uncertain_why(_fit(), 3, 2.0, Evidence(M, 1.0, 0.3, 0.2, 0.1, 0.4)) is None
