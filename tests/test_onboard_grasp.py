"""Grasps from the object's own surface (robot.tasks.onboard_grasp): the level-plane sweep's heights on a synthetic
textured slab, and the flat, large-enough patches nearest the centre-of-mass estimate (a hammer-like head and handle)."""
import cv2
import numpy as np

from robot.geometry.frames import look_at
from robot.tasks.onboard_grasp import PATCH_M, height_sweep, propose_grasps, surface_points

K = np.array([[250.0, 0, 160], [0, 250.0, 120], [0, 0, 1]])  # a 320 x 240 camera: small images, fast tests


def _render(T_base_camera: np.ndarray, texture: np.ndarray, slab_z: float) -> np.ndarray:
    """A grey image of a textured level slab at slab_z (texture 1 px = 0.5 mm, centred at the origin) over a
    differently textured table at z 0 (the same texture, shifted): each pixel's ray meets the slab's plane or the
    table's, whichever it hits first."""
    h, w = 240, 320
    v, u = np.mgrid[0:h, 0:w].astype(float)
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ T_base_camera[:3, :3].T
    C = T_base_camera[:3, 3]
    X = C + ((slab_z - C[2]) / d[..., 2])[..., None] * d
    on = (np.abs(X[..., 0]) < 0.04) & (np.abs(X[..., 1]) < 0.04)
    Xt = C + ((0.0 - C[2]) / d[..., 2])[..., None] * d
    X = np.where(on[..., None], X, Xt + [0.3, 0.2, 0.0])
    mx = (X[..., 0] / 0.0005 + texture.shape[1] / 2).astype(np.float32)
    my = (X[..., 1] / 0.0005 + texture.shape[0] / 2).astype(np.float32)
    return cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _slab_views(seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Four views (rendered image, camera pose) of a textured slab 3 cm high, 0.3 m away at 60 deg elevation."""
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.random((2000, 2000)).astype(np.float32), (0, 0), 2.0)
    views = []
    for az in (0, 25, -25, 50):
        a = np.radians(az)
        eye = 0.3 * np.array([-np.cos(a) * np.cos(np.radians(60)), np.sin(a) * np.cos(np.radians(60)),
                              np.sin(np.radians(60))])
        T = look_at(eye, np.zeros(3))
        views.append((_render(T, texture, 0.03), T))
    return views


def test_the_level_plane_sweep_finds_a_textured_slabs_height():
    views = _slab_views(0)
    zmap, score, margin = height_sweep(K, views, np.arange(0.015, 0.045, 0.001))
    assert abs(float(zmap[120, 160]) - 0.03) <= 0.001 and score[120, 160] > 0.9 and margin[120, 160] > 0.05
    P = surface_points(K, views, np.array([0, 0, 319, 239]), (0.006, 0.045), step_px=2)
    top = P[(np.abs(P[:, 0]) < 0.035) & (np.abs(P[:, 1]) < 0.035)]
    assert len(top) > 200 and np.median(np.abs(top[:, 2] - 0.03)) <= 0.001
    assert (np.abs(P[:, 2] - 0.03) < 0.002).mean() > 0.9  # the table (below the range) gives no points


def _grid(x0, x1, y0, y1, z, step=0.003):
    x, y = np.meshgrid(np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step))
    return np.c_[x.ravel(), y.ravel(), np.full(x.size, z)]


def test_grasps_go_on_flat_patches_wider_than_the_pad_nearest_the_mass():
    head = _grid(0.054, 0.110, -0.06, 0.06, 0.040)  # 5.6 x 12 cm, the hammer's head
    handle = _grid(-0.115, 0.050, -0.013, 0.013, 0.031)  # 2.6 cm wide (the sim hammer's): narrower than the pad
    g = propose_grasps(np.r_[head, handle], 0.0, 0.003)
    assert g and all(0.054 <= q.point[0] <= 0.110 and abs(q.point[2] - 0.040) < 1e-6 for q in g)
    assert all(np.linalg.norm(a.point[:2] - b.point[:2]) >= 0.02 for i, a in enumerate(g) for b in g[:i])
    assert [q.com_m for q in g] == sorted(q.com_m for q in g)
    assert propose_grasps(handle, 0.0, 0.003) == []  # a strip narrower than the pad holds no grasp


def test_a_bumpy_or_tilted_surface_holds_no_grasp():
    flat = _grid(-0.04, 0.04, -0.04, 0.04, 0.03)
    bumpy = flat + [0, 0, 0] + np.c_[np.zeros((len(flat), 2)), 0.004 * np.sin(flat[:, 0] / 0.006)]
    assert propose_grasps(bumpy, 0.0, 0.003) == []
    tilted = flat.copy()
    tilted[:, 2] += np.tan(np.radians(25)) * tilted[:, 0]
    assert propose_grasps(tilted, 0.0, 0.003) == []
    g = propose_grasps(flat, 0.0, 0.003)
    assert g and np.linalg.norm(g[0].point[:2]) < 0.005 and abs(g[0].point[2] - 0.03) < 1e-9  # the centre of a level slab
    assert PATCH_M >= 0.015  # the sim's pad is 3 x 3 cm


def test_an_onboardings_views_give_its_grasps_in_the_object_frame():
    from robot.backends.base import CameraInfo
    from robot.tasks.onboard import View
    from robot.tasks.onboard_grasp import grasps_from_views

    views = []
    for img, T in _slab_views(1):
        g = np.clip(255 * img, 0, 255).astype(np.uint8)
        views.append(View(np.repeat(g[..., None], 3, axis=2), T, np.zeros(6), {}, "detected"))
    T_bo = np.eye(4)
    T_bo[:3, 3] = [0.01, -0.005, 0.0]  # the card's frame: on the table, shifted
    result = {"views": views, "T_base_object": T_bo, "keypoints_3d": np.array([[0.0, 0.0, 0.015]] * 4)}
    g = grasps_from_views(result, CameraInfo(320, 240, K, np.zeros(5)), table_z=0.0)
    assert 1 <= len(g) <= 3 and abs(g[0].point[2] - 0.03) <= 0.001
    on_slab = g[0].point[:2] + T_bo[:2, 3]  # back in the base frame: the whole pad on the 8 x 8 cm slab
    assert np.abs(on_slab).max() <= 0.04 - 0.014
    assert grasps_from_views({**result, "views": views[:2]}, CameraInfo(320, 240, K, np.zeros(5)), 0.0) == []
