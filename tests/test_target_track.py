"""The pick's tracked target: each servo look keeps the chosen instance (by its projected keypoints) instead of
taking the nearest pose, which may be a neighbouring duplicate's."""
from types import SimpleNamespace

import numpy as np

from anyokp.types import Instance
from robot.backends.base import CameraInfo
from robot.tasks.pbvs import PBVSConfig
from robot.perception.perceive import Observation
from robot.geometry.pose import PoseEstimate
from robot.perception.select import Candidate
from robot.perception.target_track import TrackedTarget

K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
CAM = CameraInfo(640, 480, K, np.zeros(5))
KP3D = np.array([[0.05, 0, 0.02], [-0.05, 0, 0.02], [0, 0.02, 0.03], [0, -0.02, 0.0]])
T_BASE_CAMERA = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.4], [0, 0, 0, 1]])  # looking down from 0.4 m


def pose_at(x, y):
    T = np.eye(4)
    T[:3, 3] = (x, y, 0.0)
    return T


def seen(T_base_object, pose_ok=True):
    """A candidate whose keypoints are the exact projection of the object at T_base_object."""
    T_co = np.linalg.inv(T_BASE_CAMERA) @ T_base_object
    Xc = KP3D @ T_co[:3, :3].T + T_co[:3, 3]
    uv = (Xc[:, :2] / Xc[:, 2:]) * [600, 600] + [319.5, 239.5]
    inst = Instance({k: (float(u), float(v)) for k, (u, v) in enumerate(uv)}, 1.0)
    est = PoseEstimate(T_co if pose_ok else None, 0.5 if pose_ok else 30.0, reason="" if pose_ok else "reprojection")
    return Candidate(inst, est, T_base_object if pose_ok else None)


def target(cands):
    obs = Observation(np.zeros((480, 640, 3), np.uint8), None, cands, T_BASE_CAMERA)
    perception = SimpleNamespace(camera=CAM, card=SimpleNamespace(keypoints_3d=KP3D))
    return TrackedTarget(lambda: obs, perception)


def test_the_target_is_found_by_its_projected_keypoints():
    A, B = pose_at(0.0, 0.0), pose_at(0.06, 0.01)  # two duplicates 6 cm apart
    tt = target([seen(B), seen(A)])
    est = pose_at(0.012, -0.004)  # the estimate so far: 1.3 cm off
    got = tt.around(est)
    assert len(got) == 1 and np.allclose(got[0], A)
    assert len(tt()) == 2  # called plainly: every valid pose, as before


def test_target_without_a_pose_is_not_replaced_by_its_neighbour():
    A, B = pose_at(0.0, 0.0), pose_at(0.06, 0.01)
    tt = target([seen(B), seen(A, pose_ok=False)])
    est = pose_at(0.01, 0.0)
    assert np.linalg.norm(B[:3, 3] - est[:3, 3]) < PBVSConfig().match_radius_m  # the old nearest-pose match took B
    assert tt.around(est) == [] and tt.last_instance is not None


def test_nothing_near_the_prediction_is_no_target():
    tt = target([seen(pose_at(0.15, 0.0))])
    assert tt.around(pose_at(0.0, 0.0)) == [] and tt.last_instance is None


def test_target_with_a_neighbours_keypoints_mixed_in_is_posed_from_those_near_its_prediction():
    """6 keypoints on the table, 2 of them a neighbour's (36 px off): no pose from all 6 (nor the estimator's own
    subsets), the right one from the 4 near the prediction; a real Perception fits it."""
    from robot.perception.perceive import Perception

    kp3d = np.array([[0.05, 0, 0.02], [-0.05, 0, 0.02], [0, 0.03, 0.04], [0, -0.03, 0.0], [0.03, 0.02, 0.0],
                     [-0.03, -0.02, 0.05]])
    names = [f"k{i}" for i in range(len(kp3d))]
    card = SimpleNamespace(keypoint_names=names, keypoints_3d=kp3d)
    perception = Perception(None, SimpleNamespace(names=names), card, CAM, np.eye(4), upright=True, table_z=0.0)
    A = pose_at(0.01, -0.02)
    T_co = np.linalg.inv(T_BASE_CAMERA) @ A
    Xc = kp3d @ T_co[:3, :3].T + T_co[:3, 3]
    uv = (Xc[:, :2] / Xc[:, 2:]) * [600, 600] + [319.5, 239.5]
    uv[4:] += [30.0, -20.0]  # a touching neighbour's keypoints under the same identities
    inst = Instance({k: (float(u), float(v)) for k, (u, v) in enumerate(uv)}, 1.0)
    est, T = perception.pose_of(inst.keypoints, T_BASE_CAMERA)
    assert T is None  # all six together: no pose
    obs = Observation(np.zeros((480, 640, 3), np.uint8), None, [Candidate(inst, est, None)], T_BASE_CAMERA)
    tt = TrackedTarget(lambda: obs, perception)
    got = tt.around(pose_at(0.015, -0.015))  # the estimate so far: 7 mm off (10 px: the median offset takes it)
    assert len(got) == 1
    np.testing.assert_allclose(got[0][:3, 3], A[:3, 3], atol=1e-4)
    tt.keypoint_gate = 0.1  # 64 px: the neighbour's keypoints pass the gate, and there is no pose again
    assert tt.around(pose_at(0.015, -0.015)) == []


def test_target_mixed_with_its_neighbours_in_every_look_is_posed_by_two_looks_together():
    """No look poses the target (each one's keypoints come mixed with a neighbour's, as in a touching row): its
    keypoints near the prediction from two looks, from two camera poses, fit it together; one look alone does not."""
    import cv2

    from robot.geometry.frames import look_at
    from robot.perception.perceive import Perception

    kp3d = np.array([[0.05, 0, 0.02], [-0.05, 0, 0.02], [0, 0.03, 0.04], [0, -0.03, 0.0], [0.03, 0.02, 0.0]])
    names = [f"k{i}" for i in range(len(kp3d))]
    card = SimpleNamespace(keypoint_names=names, keypoints_3d=kp3d, size=np.array([0.12, 0.07, 0.05]))
    perception = Perception(None, SimpleNamespace(names=names), card, CAM, np.eye(4), upright=True, table_z=0.0)
    A = pose_at(0.01, -0.02)
    A[:2, :2] = [[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]]
    looks = [look_at(np.array([0.0, -0.25, 0.35]), A[:3, 3]), look_at(np.array([0.2, 0.1, 0.3]), A[:3, 3])]

    def obs_from(T_base_camera):
        T_co = np.linalg.inv(T_base_camera) @ A
        uv = cv2.projectPoints(kp3d, cv2.Rodrigues(T_co[:3, :3])[0], T_co[:3, 3], K, np.zeros(5))[0].reshape(-1, 2)
        inst = Instance({k: (float(u), float(v)) for k, (u, v) in enumerate(uv)}, 1.0)
        return Observation(np.zeros((480, 640, 3), np.uint8), None,
                           [Candidate(inst, PoseEstimate(None, 30.0, reason="mixed"), None)], T_base_camera)

    frames = iter([obs_from(T) for T in looks])
    tt = TrackedTarget(lambda: next(frames), perception)
    tt._nearest_pose = lambda obs, pred: None  # no look poses it by itself
    est = A.copy()
    est[:3, 3] += [0.008, -0.005, 0.0]  # the survey's estimate: a centimetre off
    assert tt.around(est) == []  # one camera pose: not enough
    got = tt.around(est)
    assert len(got) == 1
    np.testing.assert_allclose(got[0][:3, 3], A[:3, 3], atol=1e-5)
    np.testing.assert_allclose(got[0][:3, :3], A[:3, :3], atol=1e-5)


def test_the_servo_does_not_take_a_touching_neighbours_pose_for_its_target():
    """A pose 7.8 cm across from the estimate (inside the 8 cm match radius) whose footprint lies beside the
    target's is a neighbour; one 4 cm along a long object's length, its footprint mostly shared, is the target."""
    from robot.tasks.pbvs import PBVSPicker

    picker = PBVSPicker.__new__(PBVSPicker)
    picker.cfg = PBVSConfig()
    picker.card = SimpleNamespace(size=np.array([0.226, 0.076, 0.217]))
    picker.log = lambda _msg: None
    est = pose_at(0.5, 0.0)
    assert picker._match([pose_at(0.5, 0.078)], est) is None
    along = pose_at(0.54, 0.0)
    assert picker._match([pose_at(0.5, 0.078), along], est) is along


def test_a_target_the_close_views_miss_is_sought_in_the_same_frame_with_every_support_view():
    A, B = pose_at(0.0, 0.0), pose_at(0.06, 0.01)
    close = Observation(np.zeros((480, 640, 3), np.uint8), None, [seen(B)], T_BASE_CAMERA)  # only the neighbour
    every = Observation(close.rgb, None, [seen(B), seen(A)], T_BASE_CAMERA)
    asked = []

    def detect_frame(rgb, T_base_camera, max_reproj_px=None, survey=False):
        asked.append((rgb is close.rgb, survey))
        return every if survey else close

    card = SimpleNamespace(keypoints_3d=KP3D, size=np.array([0.12, 0.05, 0.04]))  # B's footprint: beside A's
    perception = SimpleNamespace(camera=CAM, card=card, protos="servo",
                                 survey_protos="all", detect_frame=detect_frame)
    tt = TrackedTarget(lambda: close, perception)
    got = tt.around(pose_at(0.005, 0.0))
    assert asked == [(True, True)]  # the same frame, with every view, once
    assert len(got) == 1 and np.allclose(got[0], A)


def _looks_from(T_base_camera, T_base_object, shift_px=(0.0, 0.0)):
    """A candidate seen from T_base_camera: the object's projection shifted by shift_px, posed upright from it."""
    from robot.geometry.multiview_pose import Sighting, refine_from

    T_co = np.linalg.inv(T_base_camera) @ T_base_object
    Xc = KP3D @ T_co[:3, :3].T + T_co[:3, 3]
    uv = (Xc[:, :2] / Xc[:, 2:]) * [600, 600] + [319.5, 239.5] + np.asarray(shift_px)
    inst = Instance({k: (float(u), float(v)) for k, (u, v) in enumerate(uv)}, 1.0)
    x0 = [T_base_object[0, 3], T_base_object[1, 3], np.arctan2(T_base_object[1, 0], T_base_object[0, 0])]
    T = refine_from(x0, [Sighting(inst.keypoints, T_base_camera, 1)], KP3D, K, CAM.dist, 0.0).T_base_object
    return Candidate(inst, PoseEstimate(np.linalg.inv(T_base_camera) @ T, 1.0, inliers=list(range(len(KP3D)))), T)


def test_the_looks_and_the_survey_pose_the_target_together():
    """fused: a close look whose keypoints are all 4 px off, with the survey's exact observation from another place,
    lands nearer the truth than the look alone; a survey observation of an object that has since moved 4 cm is left
    out, and with one viewpoint left there is no fused pose (the servo keeps its own estimate)."""
    from robot.geometry.frames import look_at

    truth = pose_at(0.0, 0.0)
    T_side = look_at(np.array([0.25, 0.0, 0.3]), np.array([0.0, 0.0, 0.0]))
    close = _looks_from(T_BASE_CAMERA, truth, (4.0, 0.0))
    obs = Observation(np.zeros((480, 640, 3), np.uint8), None, [close], T_BASE_CAMERA)
    perception = SimpleNamespace(camera=CAM, card=SimpleNamespace(keypoints_3d=KP3D, size=np.array([0.1, 0.04, 0.03])),
                                 table_z=0.0, upright=True, lean="never", survey_protos=None, protos=None,
                                 pose_of=lambda kps, T: (None, None))
    tt = TrackedTarget(lambda: obs, perception)
    tt.seed([_looks_from(T_side, truth)])
    T_look = tt.around(truth)[0]
    T = tt.fused(T_look)
    assert T is not None
    assert np.linalg.norm(T[:2, 3] - truth[:2, 3]) < 0.7 * np.linalg.norm(T_look[:2, 3] - truth[:2, 3])
    moved = TrackedTarget(lambda: obs, perception)
    moved.seed([_looks_from(T_side, pose_at(0.04, 0.0))])
    assert moved.fused(moved.around(truth)[0]) is None
