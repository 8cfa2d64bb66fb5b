"""Rendering and ground-truth keypoints: pinhole projection, K vs the rendered image, depth units,
segmentation, visibility under occlusion and out of frame."""
from dataclasses import dataclass

import mujoco
import numpy as np
import pytest

from sim_scenes import scene as S
from sim_scenes import textures
from sim_scenes.render import Renderer, incidence_deg, on_visible_surface, project_keypoints, project_points, visibility


@dataclass
class Ball:
    """A tiny ObjectModel-like sphere of known radius; its one keypoint is its centre's top point."""

    radius: float = 0.02
    name: str = "testball"

    def __post_init__(self):
        r = self.radius
        self.keypoint_names = ["top", "centre"]
        self.keypoints_3d = np.array([[0.0, 0.0, 2 * r], [0.0, 0.0, r]])
        self.size = np.array([2 * r, 2 * r, 2 * r])
        self.footprint_radius = r
        self.mass = 0.1
        self.grasp_pose = S.make_pose(np.diag([1.0, -1.0, -1.0]), [0, 0, 2 * r])
        self.approach_axis = self.grasp_pose[:3, 2].copy()

    def add_to(self, spec, parent, prefix, asset_dir, pose, rng=None):
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(pose[:3, :3]).ravel())
        b = parent.add_body(name=prefix, pos=pose[:3, 3], quat=q)
        b.add_freejoint()
        b.add_geom(name=f"{prefix}_g", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[self.radius, 0, 0],
                   pos=[0, 0, self.radius], rgba=[0.9, 0.1, 0.1, 1], mass=self.mass)
        return b

    def keypoint_surface_distance(self):
        return np.array([0.0, -self.radius])  # the top on the surface, the centre one radius inside


@pytest.fixture(scope="module")
def ball_scene():
    sc = S.build_scene(S.SceneConfig(object=Ball(), n_instances=1, support=True, with_robot=False))
    sc.settle()
    r = Renderer(sc, 320, 240)
    yield sc, r
    r.close()


def _down_view(sc, height=0.5, dx=0.0, dy=0.0):
    c = sc.instance_pose(0)[:3, 3]
    T = S.make_pose(np.diag([1.0, -1.0, -1.0]), [c[0] + dx, c[1] + dy, height])
    sc.set_survey_camera(T)
    return T


def test_projection_matches_hand_pinhole(ball_scene):
    sc, r = ball_scene
    sc.set_survey_camera(S.orbit_pose(sc.instance_pose(0)[:3, 3], 35.0, 55.0, 0.4, roll_deg=10.0))
    kps = project_keypoints(sc, "survey", 320, 240, renderer=r)[0]
    K = sc.camera_K("survey", 320, 240)
    T = sc.camera_pose("survey")
    for X, uv in zip(sc.keypoints_world(0), kps["uv"]):
        Xc = np.linalg.inv(T) @ np.r_[X, 1.0]
        u = K[0, 0] * Xc[0] / Xc[2] + K[0, 2]
        v = K[1, 1] * Xc[1] / Xc[2] + K[1, 2]
        np.testing.assert_allclose(uv, [u, v], atol=1e-9)
    assert kps["visible"].all()


def test_K_agrees_with_the_rendered_image(ball_scene):
    """The sphere's segmentation centroid lands where K projects its centre (sub-pixel), off-centre too."""
    sc, r = ball_scene
    for dx, dy in ((0.0, 0.0), (0.09, -0.05)):
        _down_view(sc, 0.5, dx, dy)
        seg = r.segmentation("survey")
        vs, us = np.nonzero(seg == 0)
        assert len(us) > 50
        uv, _ = project_points(sc.keypoints_world(0)[1:2], sc.camera_pose("survey"), sc.camera_K("survey", 320, 240))
        # a sphere off the axis projects to an ellipse whose centroid shifts slightly outward; 0.35 px suffices
        assert abs(us.mean() - uv[0, 0]) < 0.35 and abs(vs.mean() - uv[0, 1]) < 0.35


def test_depth_is_metres_along_the_optical_axis(ball_scene):
    sc, r = ball_scene
    _down_view(sc, 0.5, dx=0.15)  # the ball out of the way: the centre pixel sees the table top
    d = r.depth("survey")
    assert d.dtype == np.float32 and d.shape == (240, 320)
    assert abs(float(d[120, 160]) - 0.5) < 1e-3
    # off-axis pixels of a flat table are at the same depth (z-depth, not ray length)
    assert abs(float(d[20, 20]) - 0.5) < 2e-3


def test_segmentation_marks_instances_and_background(ball_scene):
    sc, r = ball_scene
    _down_view(sc, 0.4)
    seg = r.segmentation("survey")
    assert seg.dtype == np.int32 and set(np.unique(seg)) == {-1, 0}
    rgb = r.rgb("survey")
    assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8
    assert rgb[seg == 0][:, 0].mean() > 1.5 * rgb[seg == 0][:, 1].mean()  # the red ball


def test_keypoint_hidden_behind_a_board_is_invisible():
    """A small board between the camera and the ball's top keypoint hides it; the camera sees the others."""
    ball = Ball()
    base = S.build_scene(S.SceneConfig(object=ball, n_instances=1, support=True, with_robot=False))
    c = base.instance_pose(0)[:3, 3]
    top = c + np.array([0.0, 0.0, 2 * ball.radius])
    eye = np.array([c[0], c[1] + 0.03, 0.5])
    board = S.TexturedPlane("occluder", textures.noise(np.random.default_rng(0), 32), (0.012, 0.012),
                            S.make_pose(np.eye(3), top + 0.3 * (eye - top)))  # on the ray to the top keypoint
    T = S.make_pose(np.diag([1.0, -1.0, -1.0]), eye)
    results = {}
    for name, planes in (("clear", []), ("occluded", [board])):
        sc = S.build_scene(S.SceneConfig(object=ball, n_instances=1, support=True, with_robot=False, planes=planes))
        sc.set_survey_camera(T)
        results[name] = project_keypoints(sc, "survey", 320, 240)[0]["visible"]
    assert results["clear"][0]
    assert not results["occluded"][0]


def test_out_of_frame_and_behind_camera_are_invisible(ball_scene):
    sc, r = ball_scene
    c = sc.instance_pose(0)[:3, 3]
    sc.set_survey_camera(S.look_at(c + [0.0, 0.0, 0.4], c + [0.5, 0.0, 0.4]))  # looking sideways, ball below
    kps = project_keypoints(sc, "survey", 320, 240, renderer=r)[0]
    assert not kps["visible"].any()
    sc.set_survey_camera(S.look_at(c + [0.0, 0.0, 0.4], c + [0.0, 0.0, 1.0]))  # looking up: ball behind
    kps = project_keypoints(sc, "survey", 320, 240, renderer=r)[0]
    assert (kps["depth"] < 0).all() and not kps["visible"].any()


def test_visibility_rules_on_synthetic_depth():
    depth = np.full((10, 10), 2.0, np.float32)
    depth[:, :5] = 1.0  # instance 3's surface on the left half, the table (no instance) behind
    seg = np.full((10, 10), -1, np.int32)
    seg[:, :5] = 3
    uv = np.array([[1.0, 5.0], [8.0, 5.0], [1.0, 5.0], [1.0, 5.0], [12.0, 5.0], [8.0, 5.0]])
    z = np.array([1.5, 2.0, 1.003, 1.02, 1.0, -1.0])
    # 0: 50 cm behind the near surface; 1: on the table; 2: on the near surface; 3: 2 cm behind it (a mark on a
    # face turned away); 4: out of frame; 5: behind the camera
    assert visibility(uv, z, depth, window=0).tolist() == [False, True, True, False, False, False]
    # with the segmentation only instance 3's own pixels see its points: the table point is not its own
    assert visibility(uv, z, depth, seg, 3, window=0).tolist() == [False, False, True, False, False, False]
    # a point 3 cm inside the body (a ball's centre) is seen through its own 2 cm in front
    under = np.array([0.0, 0.0, 0.0, 0.03, 0.0, 0.0])
    assert visibility(uv, z, depth, seg, 3, window=0, under_surface=under).tolist() == [
        False, False, True, True, False, False]
    # `window` 1: a point at the near surface's depth just past its edge is seen from the edge pixel, not 2 px past
    assert visibility(np.array([[5.0, 5.0]]), np.array([1.0]), depth, seg, 3, window=1).tolist() == [True]
    assert visibility(np.array([[6.0, 5.0]]), np.array([1.0]), depth, seg, 3, window=1).tolist() == [False]


def test_clickable_points_lie_on_the_visible_surface_and_incidence_follows_the_tilt():
    """A plane z_c = 0.4 + 0.4 x_c (tilted 21.8 deg about the camera's y axis): a point on it is on the visible
    surface, one 10 mm behind it is not; the surface normal meets the central ray at the tilt angle."""
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    xn = (u - K[0, 2]) / K[0, 0]
    depth = 0.4 / (1 - 0.4 * xn)  # z = 0.4 + 0.4 x with x = xn z
    uv = np.array([[319.5, 239.5], [319.5, 239.5], [700.0, 10.0]])
    z = np.array([0.4, 0.41, 0.4])
    assert on_visible_surface(uv, z, depth).tolist() == [True, False, False]  # the last is outside the image
    assert abs(incidence_deg(uv[:1], depth, K)[0] - np.degrees(np.arctan(0.4))) < 0.5
    flat = np.full((480, 640), 0.5)
    assert incidence_deg(np.array([[100.0, 100.0]]), flat, K)[0] == pytest.approx(
        np.degrees(np.arctan(np.hypot(100 - 319.5, 100 - 239.5) / 500.0)), abs=0.5)
