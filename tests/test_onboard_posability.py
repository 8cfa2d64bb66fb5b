"""Cards that can be posed (robot.tasks.onboard_posability) and the frame-consistent pick errors of an onboarded card
(robot.tasks.onboard.rigid_alignment, frame_consistent_error): known answers, the calibration, the CLI's refusal."""
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robot.backends.base import CameraInfo
from robot.tasks import onboard_cli
from robot.tasks.onboard import frame_consistent_error, rigid_alignment
from robot.tasks.onboard_posability import (MAX_FULL_DEG, card_posability, information, posability,
                                            servo_distance)
from robot.tasks.sim_setup import object_model

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
OBJECTS = ("drill", "watering_can", "paper_box", "screwdriver", "extinguisher", "hammer")


def _T(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_rotvec(rotvec).as_matrix(), t
    return T


def _project(P, T_object_camera):
    T_co = np.linalg.inv(T_object_camera)
    X = P @ T_co[:3, :3].T + T_co[:3, 3]
    return (X[:, :2] / X[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]).ravel()


def test_the_information_is_the_projection_jacobians_square():
    P = np.array([[0.05, 0.01, 0.02], [-0.04, 0.03, 0.0], [0.0, -0.05, 0.06], [0.02, 0.02, -0.01]])
    T_oc = _T([2.6, 0.3, -0.2], [0.1, -0.05, 0.4])
    J = np.zeros((8, 6))
    for i in range(6):  # a perturbation of the object pose in its own frame: X -> exp(w) X + v
        d = np.zeros(6)
        d[i] = 1e-6
        Pp = P @ Rotation.from_rotvec(d[:3]).as_matrix().T + d[3:]
        J[:, i] = (_project(Pp, T_oc) - _project(P, T_oc)) / 1e-6
    assert np.allclose(information(P, K, T_oc), J.T @ J, rtol=1e-4, atol=1e-3)


def test_servo_distance_follows_the_pick_rule():
    assert servo_distance(np.array([0.15, 0.05, 0.04]), K, (480, 640)) == pytest.approx(0.15 * 500 / (0.55 * 480) + 0.02)
    assert servo_distance(np.array([0.1, 0.05, 0.04]), K, (480, 640)) == 0.25
    assert servo_distance(np.array([0.5, 0.1, 0.1]), K, (480, 640)) == 0.45  # clipped like the servo's


@pytest.mark.parametrize("name", OBJECTS)
def test_every_built_in_card_can_be_posed_even_with_lean(name):
    m = object_model(name)
    d = servo_distance(np.asarray(m.size), K, (480, 640))
    r = posability(np.asarray(m.keypoints_3d), np.asarray(m.grasp_pose)[:3, 3], K, d, lean=True)
    assert r.ok, r.problem
    assert r.upright_mm < 1.2 and r.full_deg < MAX_FULL_DEG / 1.9  # measured: at most 1.07 mm, 7.0 deg


def test_the_hammers_four_handle_keypoints_fix_an_upright_pose_but_not_a_leaning_one():
    m = object_model("hammer")
    P = np.asarray(m.keypoints_3d)[1:]  # face, head_logo, grip_top, handle_end: nearly one line, one plane
    g = np.r_[P[:, :2].mean(0), P[:, 2].max()]  # onboarding's default grasp
    d = servo_distance(np.asarray(m.size), K, (480, 640))
    up = posability(P, g, K, d)
    assert up.ok and up.upright_mm < 1.5  # the pick's own (upright) fit: measured 1.08 mm / 0.65 deg
    lean = posability(P, g, K, d, lean=True)
    assert not lean.ok and lean.full_deg > 1.9 * MAX_FULL_DEG  # measured 27.9 deg about the handle's axis
    assert abs(lean.weak_axis[0]) > 0.95  # the handle runs along x
    assert "nearly on one line" in lean.problem and "click at least one more keypoint" in lean.problem


def test_too_few_or_too_close_keypoints_are_refused():
    P = np.array([[0.05, 0, 0.02], [-0.05, 0, 0.03], [0, 0.04, 0.05]])
    r = posability(P, np.zeros(3), K, 0.3)
    assert not r.ok and "only 3 keypoints" in r.problem
    tiny = 0.004 * np.array([[1, 0, 0], [-1, 0, 0.5], [0, 1, 1], [0, -1, 0.2]])  # 8 mm across, seen from 0.45 m
    r = posability(tiny, np.array([0.0, 0.0, 0.004]), K, 0.45)
    assert not r.ok and r.upright_deg > 2.0 and "upright fit" in r.problem


def test_rigid_alignment_recovers_a_known_transform():
    rng = np.random.default_rng(1)
    true = rng.normal(size=(5, 3)) * 0.05
    T = _T([0.1, -0.4, 1.2], [0.3, -0.1, 0.02])
    est = (true - T[:3, 3]) @ T[:3, :3]  # true = T est
    assert np.allclose(rigid_alignment(est, true), T, atol=1e-9)


def test_frame_consistent_error_compares_like_with_like():
    T_true_card = _T([0, 0, 0.8], [0.01, -0.02, 0.0])  # the onboarded frame: turned 46 deg, shifted
    T_base_true = _T([0, 0, 0.3], [0.5, 0.1, 0.0])
    g = np.array([0.02, 0.0, 0.05])
    exact = frame_consistent_error(T_base_true @ T_true_card, T_base_true, T_true_card, g)
    assert max(exact.values()) < 1e-9  # a perfect estimate of the card's frame is no error, whatever that frame is
    off = frame_consistent_error(_T([0, 0, 0], [0.003, 0, 0]) @ T_base_true @ T_true_card, T_base_true, T_true_card, g)
    assert off["position_mm"] == pytest.approx(3.0) and off["grasp_mm"] == pytest.approx(3.0)
    assert off["rotation_deg"] == pytest.approx(0.0, abs=1e-6)
    yaw = frame_consistent_error(T_base_true @ T_true_card @ _T([0, 0, np.radians(2.0)], [0, 0, 0]), T_base_true,
                                 T_true_card, g)
    assert yaw["rotation_deg"] == pytest.approx(2.0) and yaw["grasp_mm"] == pytest.approx(
        1000 * 2 * 0.02 * np.sin(np.radians(1.0)))  # the grasp 2 cm off the turn's axis


def test_the_onboarding_refuses_a_card_it_cannot_pose_writes_nothing_exit_2(tmp_path, monkeypatch, capsys):
    m = object_model("hammer")
    P = np.asarray(m.keypoints_3d)[1:]
    cam = CameraInfo(640, 480, K, np.zeros(5))
    setup = SimpleNamespace(camera=cam, truth_keypoints=None, closers=[], table_z=0.0, backend=SimpleNamespace(stop=lambda: None))
    result = {"names": list(m.keypoint_names[1:]), "keypoints_3d": P, "views": [], "report": {}, "placements": [],
              "view_pose": np.eye(4)}
    monkeypatch.setattr(onboard_cli, "setup_sim", lambda args, log, frame=None: setup)
    monkeypatch.setattr(onboard_cli.Onboarder, "run", lambda self: result)
    monkeypatch.setattr(onboard_cli.Onboarder, "__init__", lambda self, *a, **k: None)
    import anyokp

    monkeypatch.setattr(anyokp, "AnyOKP", lambda backbone: None)
    out = tmp_path / "hammer"
    assert onboard_cli.main(["--object", "hammer", "--out", str(out), "--max-lean-deg", "20"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: the card cannot be posed reliably") and "nothing written" in err[-1]
    assert not out.exists() and not list(tmp_path.iterdir())
    card = {"keypoints_3d": P.tolist(), "size": list(m.size), "grasp": {"position": P.mean(0).tolist()}}
    assert card_posability(card, cam).ok and not card_posability({**card, "max_lean_deg": 20}, cam).ok
