"""The pick's tracked target: each servo look keeps the chosen instance (by its projected keypoints) instead of
taking the nearest pose, which may be a neighbouring duplicate's."""
from types import SimpleNamespace

import numpy as np

from anyokp.types import Instance
from robot.backends.base import CameraInfo
from robot.pbvs import PBVSConfig
from robot.perceive import Observation
from robot.pose import PoseEstimate
from robot.select import Candidate
from robot.target_track import TrackedTarget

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
    from robot.perceive import Perception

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
