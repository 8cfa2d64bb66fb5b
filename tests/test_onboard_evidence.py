"""The other views' evidence on a ray fit (robot.tasks.onboard_evidence): known answers on synthetic cameras."""
import numpy as np
from scipy.spatial.transform import Rotation

from robot.geometry.frames import look_at
from robot.geometry.triangulate import project, projection_matrix
from robot.tasks.onboard_evidence import other_views_evidence, truth_error_mm

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
X = np.array([0.5, 0.05, 0.06])  # the keypoint, base frame


def _cams(n: int = 4) -> list[np.ndarray]:
    """The first camera 60 deg above X, then cameras turned about the vertical through X by 30, 60, ... deg."""
    u0 = np.array([-np.cos(np.radians(60)), 0.0, np.sin(np.radians(60))])
    return [look_at(X + 0.35 * Rotation.from_rotvec([0, 0, np.radians(30 * k)]).apply(u0), X) for k in range(n)]


def _pix(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    return project(projection_matrix(K, T), P[None])[0]


def test_a_fit_nearer_along_the_ray_than_the_others_detections_shows_in_depth_height_and_pixels():
    cams = _cams()
    ray = X - cams[0][:3, 3]
    ray /= np.linalg.norm(ray)
    fit = X - 0.008 * ray  # 8 mm nearer the first camera than the truth: higher, as the extinguisher's misses
    uv = np.array([_pix(T, X) for T in cams[1:]])
    ev = other_views_evidence(K, cams[0], fit, cams[1:], uv)
    assert ev.n_other == 3 and ev.tri_rms_px < 1e-6 and ev.tri_ray_mm < 1e-6
    assert abs(ev.tri_depth_mm + 8.0) < 1e-6
    assert abs(ev.tri_dz_mm - 8.0 * np.sin(np.radians(60))) < 1e-6  # the ray points 60 deg down: nearer is higher
    worst = max(np.linalg.norm(_pix(T, fit) - q) for T, q in zip(cams[1:], uv))
    assert abs(ev.max_px - worst) < 1e-9 and ev.max_px > 5.0
    j = ev.to_json()
    assert j["others_depth_mm"] == -8.0 and j["other_detections"] == 3


def test_agreeing_detections_say_zero_and_one_or_none_cannot_triangulate():
    cams = _cams()
    uv = np.array([_pix(T, X) for T in cams[1:]])
    ev = other_views_evidence(K, cams[0], X, cams[1:], uv)
    assert abs(ev.tri_depth_mm) < 1e-6 and abs(ev.tri_dz_mm) < 1e-6 and ev.max_px < 1e-6
    one = other_views_evidence(K, cams[0], X, cams[1:2], uv[:1] + [3.0, 4.0])
    assert one.n_other == 1 and abs(one.max_px - 5.0) < 1e-9 and one.tri_depth_mm is None
    none = other_views_evidence(K, cams[0], X, [], np.zeros((0, 2)))
    assert none.n_other == 0 and none.max_px is None and none.to_json()["others_max_px"] is None


def test_inconsistent_detections_do_not_triangulate_and_the_truth_error_is_direct():
    cams = _cams(3)
    uv = np.array([_pix(cams[1], X), _pix(cams[2], X) + [40.0, 0.0]])  # 40 px apart: no point agrees with both
    ev = other_views_evidence(K, cams[0], X, cams[1:], uv)
    assert ev.tri_depth_mm is None and abs(ev.max_px - 40.0) < 1e-6
    uv_t = np.array([_pix(T, X) for T in cams])
    t = truth_error_mm(K, X + [0, 0, 0.003], cams, uv_t)
    assert t == {"direct_mm": 3.0, "dz_mm": 3.0}
    assert truth_error_mm(K, X, cams[:1], uv_t[:1]) is None
