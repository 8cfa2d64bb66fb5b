"""Cards that can be posed (robot.tasks.onboard_posability) and the frame-consistent pick errors of an onboarded card
(robot.tasks.onboard.rigid_alignment, frame_consistent_error): known answers, the calibration, the CLI's refusal."""
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robot.backends.base import CameraInfo
from robot.tasks import onboard_cli
from robot.tasks.onboard import frame_consistent_error, rigid_alignment
from robot.tasks.onboard_posability import (MAX_ROTATION_DEG, card_posability, information, posability,
                                            rotation_conditioning, servo_distance)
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
def test_every_built_in_card_can_be_posed(name):
    m = object_model(name)
    d = servo_distance(np.asarray(m.size), K, (480, 640))
    r = posability(np.asarray(m.keypoints_3d), np.asarray(m.grasp_pose)[:3, 3], K, d)
    assert r.ok, r.problem
    assert r.upright_mm < 1.2 and r.rotation_deg < MAX_ROTATION_DEG / 1.9  # measured: at most 1.07 mm, 3.5 deg


def test_the_rotation_conditioning_scales_with_the_pixel_noise_and_falls_with_the_spread():
    m = object_model("drill")
    P = np.asarray(m.keypoints_3d)
    r1, axis = rotation_conditioning(P, K, 0.45)
    assert rotation_conditioning(P, K, 0.45, sigma_px=2.0)[0] == pytest.approx(2 * r1)
    c = P.mean(0)
    assert rotation_conditioning(c + 2 * (P - c), K, 0.45)[0] < 0.6 * r1  # twice the lever arms, at the same range
    assert abs(np.linalg.norm(axis) - 1) < 1e-9


def test_the_hammers_four_handle_keypoints_are_refused_asking_for_one_off_their_line():
    m = object_model("hammer")
    P = np.asarray(m.keypoints_3d)[1:]  # face, head_logo, grip_top, handle_end: nearly one line, one plane
    g = np.r_[P[:, :2].mean(0), P[:, 2].max()]  # onboarding's default grasp
    d = servo_distance(np.asarray(m.size), K, (480, 640))
    r = posability(P, g, K, d)
    assert r.upright_mm < 1.5 and r.upright_deg < 1.0  # the upright fit alone would pass: 1.08 mm / 0.65 deg
    assert not r.ok and r.rotation_deg > 1.9 * MAX_ROTATION_DEG  # measured 14.0 deg per px about the handle
    assert abs(r.weak_axis[0]) > 0.95  # the handle runs along x
    assert abs(r.add_direction @ r.weak_axis) < 1e-9 and abs(np.linalg.norm(r.add_direction) - 1) < 1e-9
    assert "nearly on one line" in r.problem and "click at least one more keypoint well off that line" in r.problem
    assert "above the others" in r.problem  # a keypoint higher up turns sideways in the views when it rolls
    five = posability(np.asarray(m.keypoints_3d), g, K, d)  # with the claw_tip, off the line to the side
    assert five.ok and five.rotation_deg < 3.0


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
    assert onboard_cli.main(["--object", "hammer", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: the card cannot be posed reliably") and "nothing written" in err[-1]
    assert not out.exists() and not list(tmp_path.iterdir())
    card = {"keypoints_3d": P.tolist(), "size": list(m.size), "grasp": {"position": P.mean(0).tolist()}}
    assert not card_posability(card, cam).ok
    card5 = {**card, "keypoints_3d": np.asarray(m.keypoints_3d).tolist()}
    assert card_posability(card5, cam).ok and card_posability({**card5, "max_lean_deg": 20}, cam).ok


def test_where_the_placed_keypoints_lie_on_a_line_the_onboarding_adds_the_one_clicked_off_it():
    from robot.geometry.frames import look_at
    from robot.tasks.onboard import OnboardConfig, Onboarder, Placement, View

    m = object_model("hammer")
    names = list(m.keypoint_names)
    P = np.asarray(m.keypoints_3d) + [0.5, 0.0, 0.0]  # base frame, the table at z = 0
    c = P.mean(0)
    views = [View(np.zeros((480, 640, 3), np.uint8),
                  look_at(c + 0.4 * np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)]), c),
                  np.zeros(6), {}, "detected") for a, e in ((0.0, 1.1), (1.0, 1.0), (2.5, 1.1))]
    ob = Onboarder.__new__(Onboarder)  # only what more_keypoints needs: intrinsics, config, the setup's clicks
    ob.K, ob.cfg, ob.log = K, OnboardConfig(), lambda s: None
    extra = {"claw_tip": P[0], "on_line": 0.5 * (P[2] + P[3])}  # off the line, and one that lies on it
    asked = []

    def more_clicks(placed, vs, direction):
        asked.append(direction)
        out = {n: [(i, ob.project_distorted(Y[None], v.T_base_camera)[0]) for i, v in enumerate(vs)]
               for n, Y in extra.items()}
        return {**out, "once": out["claw_tip"][:1]}  # clicked in one view only: no ray to meet

    ob.s = SimpleNamespace(camera=CameraInfo(640, 480, K, np.zeros(5)), table_z=0.0, more_clicks=more_clicks)

    def placement():
        pts = {n: P[i] for i, n in enumerate(names) if i}
        return Placement(names[1:], views, [], pts, {n: [0] for n in pts}, {n: {} for n in pts}, [], [])

    pl = placement()
    placed = dict(pl.points)
    ob.more_keypoints(pl, placed)
    assert len(asked) == 1 and abs(np.linalg.norm(asked[0]) - 1) < 1e-9  # asked once: five keypoints suffice
    assert pl.names[-1] == "claw_tip" and np.linalg.norm(pl.points["claw_tip"] - P[0]) < 1e-6
    assert "on_line" not in pl.points and "claw_tip" in placed
    rep = pl.report["claw_tip"]
    assert rep["method"] == "added off the line" and rep["views"] == [0, 1, 2] and rep["detected_in"] == []
    assert rep["rotation_deg_1px_after"] < MAX_ROTATION_DEG and "deg per px only" in rep["asked_because"]
    ob.s.more_clicks = None  # a setup that cannot ask (the robot's): nothing added, the posability check refuses
    pl = placement()
    ob.more_keypoints(pl, dict(pl.points))
    assert "claw_tip" not in pl.points
