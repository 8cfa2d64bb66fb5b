"""A second click (robot.tasks.onboard.Onboarder.second_click): where one view cannot fix a keypoint's depth, its
position in another view places it by the two exact rays; which views are asked, and what a missing answer does."""
from types import SimpleNamespace

import numpy as np

from robot.backends.base import CameraInfo
from robot.geometry.frames import look_at
from robot.tasks.onboard import OnboardConfig, Onboarder, View

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
X = np.array([0.5, 0.05, 0.06])  # the keypoint, base frame; the table at z = 0


def _onboarder(answer, asked: list) -> Onboarder:
    ob = Onboarder.__new__(Onboarder)  # only what second_click needs: intrinsics, the setup's answer, the config
    ob.K = K
    ob.cfg = OnboardConfig()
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
