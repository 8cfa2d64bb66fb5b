"""Pick and place, clear the table, the survey's re-look budget: known answers without rendering, and the command's
refusals (exit 2, one line, before anything is built or moved)."""
import math
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from anyokp.types import Instance
from robot.backends.base import CameraInfo
from robot.errors import RobotError
from robot.geometry.frames import look_at, rot_z
from robot.geometry.pose import PoseEstimate
from robot.perception.select import Candidate, clear_order, parse_policy
from robot.perception.survey import Surveyor, unwrap_joints
from robot.tasks.pbvs import mean_upright_pose
from robot.tasks.place import Place, Placer, load_places, parse_place

CAM = CameraInfo(640, 480, np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), np.zeros(5))


def _jumping_arm(kin, ctrl, q):
    """A kinematic arm whose joint moves jump to the target and whose other motions do nothing."""
    from fakes.kinematic_arm import KinematicArm

    class Arm(KinematicArm):
        def __init__(self, q):
            self.kin, self.ctrl, self.q = kin, ctrl, np.array(q, float)

        def move_joints(self, q, speed=0.5, accel=1.0): self.q = np.array(q, float)
        def move_linear(self, T, speed=0.1, accel=0.5): ...
        def camera_frame(self): ...
        def camera_info(self): ...

    return Arm(q)


def test_place_from_a_pose_or_a_name():
    bin_ = Place("bin", np.array([0.1, -0.5, 0.0]), 0.0, (0.26, 0.32))
    p = parse_place("0.4,0.1,0.02,90", {"bin": bin_})
    assert np.allclose(p.position, [0.4, 0.1, 0.02]) and p.yaw_deg == 90.0 and p.area is None
    assert parse_place("0.4,0.1,0.02", {}).yaw_deg is None
    assert parse_place("bin", {"bin": bin_}) is bin_
    for bad in ("0.4,0.1", "a,b,c", "0.4,0.1,nan", "cupboard"):
        with pytest.raises(RobotError, match="--place"):
            parse_place(bad, {"bin": bin_})


def test_place_pose_keeps_the_yaw_it_stood_at_unless_the_place_names_one():
    free = Place("pose", np.array([0.4, 0.1, 0.02]))
    T = free.pose(math.radians(30))
    assert np.allclose(T[:3, 3], [0.4, 0.1, 0.02]) and math.isclose(math.atan2(T[1, 0], T[0, 0]), math.radians(30))
    assert np.allclose(T[:3, 2], [0, 0, 1])  # upright
    T = Place("p", np.zeros(3), 90.0).pose(math.radians(30))
    assert math.isclose(math.atan2(T[1, 0], T[0, 0]), math.pi / 2)


def test_an_area_takes_objects_side_by_side_in_a_grid():
    bin_ = Place("bin", np.array([0.0, -0.5, 0.0]), 0.0, (0.26, 0.32))
    spots = bin_.slots(np.array([0.226, 0.076, 0.2]))  # drills: one row along x, three along y
    assert len(spots) == 3
    assert np.allclose([s[1] for s in spots], [-0.106, 0.0, 0.106]) and np.allclose([s[0] for s in spots], 0.0)
    turned = Place("bin", np.zeros(3), 90.0, (0.26, 0.32)).slots(np.array([0.226, 0.076, 0.2]))
    assert np.allclose([s[0] for s in turned], [0.106, 0.0, -0.106], atol=1e-9)  # the grid turns with the place
    assert len(Place("p", np.zeros(3)).slots(np.array([0.2, 0.1, 0.1]))) == 1


def test_places_file(tmp_path):
    f = tmp_path / "places.yaml"
    f.write_text("places:\n  tray: {position: [0.3, -0.4, 0.01], yaw_deg: 45, area: [0.3, 0.2]}\n"
                 "  shelf: {position: [0.3, 0.4, 0.1]}\n")
    places = load_places(f)
    assert places["tray"].yaw_deg == 45.0 and places["tray"].area == (0.3, 0.2)
    assert places["shelf"].yaw_deg is None and np.allclose(places["shelf"].position, [0.3, 0.4, 0.1])
    for text, field in (("places:\n  a: {position: [1, 2]}\n", "position"),
                        ("places:\n  a: {position: [1, 2, 3], yaw: 3}\n", "unknown key"),
                        ("places:\n  a: {position: [1, 2, 3], area: [0.1, -1]}\n", "area"),
                        ("nothing: 1\n", "places")):
        f.write_text(text)
        with pytest.raises(RobotError, match=field):
            load_places(f)


def test_the_carry_height_lifts_the_held_object_over_the_clearance_height():
    """The TCP carries a 22 cm tall drill held at its top so that its bottom keeps clear_z; the TCP goal puts the
    object's frame at the place, let go 2 mm above it."""
    picker = SimpleNamespace(cfg=SimpleNamespace(clear_z=0.28), kin=None)
    G = np.diag([1.0, -1.0, -1.0, 1.0])
    G[:3, 3] = [-0.035, 0.0, 0.217]  # the drill card's grasp: the TCP in the object frame, z down into it
    T_tcp_object = np.linalg.inv(G)
    placer = Placer(picker)
    assert placer.carry_z(T_tcp_object) == pytest.approx(0.28 + 0.217)
    T_place = rot_z(0.3)
    T_place[:3, 3] = [0.1, -0.5, 0.0]
    T_goal = placer.tcp_goal(T_place, T_tcp_object)
    T_obj = T_goal @ T_tcp_object
    assert np.allclose(T_obj[:3, 3], [0.1, -0.5, 0.002]) and np.allclose(T_obj[:3, :3], T_place[:3, :3])


def _cand(x: float, y: float, covered_by=None) -> Candidate:
    T = np.eye(4)
    T[:3, 3] = [x, y, 0.0]
    T_rc = np.eye(4)
    T_rc[:3, 3] = [x - 0.3, y, 0.5]  # the reference camera stands at (0.3, 0, 0.5) looking at the table
    c = Candidate(Instance(keypoints={0: (1.0, 1.0)}, score=0.5), PoseEstimate(T_rc, 2.0, [0], ""), T,
                  order_u=-y)
    c.covered_by = covered_by
    return c


def test_clear_orders_and_one_lying_across_goes_first():
    a, b, c = _cand(0.4, 0.2), _cand(0.6, 0.0), _cand(0.35, -0.2)
    assert clear_order([a, b, c]) == [0, 1, 2]  # left to right: decreasing base y
    assert clear_order([a, b, c], "right-to-left") == [2, 1, 0]
    assert clear_order([a, b, c], "nearest") == [2, 0, 1]
    under = _cand(0.5, 0.3, covered_by=c)  # leftmost, but c lies across it
    assert clear_order([under, b, c]) == [1, 2, 0]
    assert parse_policy("all") == "all"
    with pytest.raises(RobotError, match="order"):
        clear_order([a], "random")


def test_unwrapped_joints_take_the_short_way_round():
    q = np.array([0.1, -1.6, 1.6, -1.5, -1.57, 3.0])
    near = np.array([0.0, -1.6, 1.6, -1.5, -1.57, -3.0])
    out = unwrap_joints(q, near)
    assert out[5] == pytest.approx(3.0 - 2 * math.pi) and np.allclose(out[:5], q[:5])
    assert unwrap_joints(np.array([1.0]), np.array([6.2]))[0] == 1.0  # 1 + 2 pi is nearer but past the joint limit
    q = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0])
    assert unwrap_joints(q, np.array([0.0, 0.0, -3.0, 0.0, 0.0, 0.0]))[2] == 2.0  # the elbow turns +-pi only
    assert unwrap_joints(np.array([6.0]), np.array([-0.5]))[0] == pytest.approx(6.0 - 2 * math.pi)


def test_the_mean_of_upright_poses_averages_yaw_on_the_circle():
    a, b = rot_z(math.radians(179.0)), rot_z(math.radians(-177.0))
    a[:3, 3], b[:3, 3] = [0.1, 0.0, 0.0], [0.3, 0.2, 0.0]
    T = mean_upright_pose([a, b])
    assert math.degrees(math.atan2(T[1, 0], T[0, 0])) == pytest.approx(-179.0)
    assert np.allclose(T[:3, 3], [0.2, 0.1, 0.0])


def _down(x, y, h):
    return look_at(np.array([x, y, h]), np.array([x + 1e-4, y, 0.0]))


def test_the_relook_budget_spends_looks_only_on_unexplained_evidence():
    """One view sees: a posed instance cut by the image border, a second detection on that same instance without a
    pose (its keypoints where the posed one's project), a 2-keypoint scrap, and three unposed detections elsewhere. With the pick's rules
    (relook_posed False, 3 keypoints of evidence, budget 2) only two of the three unexplained ones are looked at
    again, once each; the rest are reported unresolved."""
    T_bc = _down(0.5, 0.0, 0.5)
    K = CAM.K
    kp3d = np.array([[0.03, 0.02, 0.0], [-0.03, 0.02, 0.0], [-0.03, -0.02, 0.0], [0.03, -0.02, 0.0]])
    card = SimpleNamespace(size=np.array([0.1, 0.06, 0.05]), keypoints_3d=kp3d)

    def project(T_bo):
        T = np.linalg.inv(T_bc) @ T_bo
        X = kp3d @ T[:3, :3].T + T[:3, 3]
        return {k: (float(K[0, 0] * x / z + K[0, 2]), float(K[1, 1] * y / z + K[1, 2])) for k, (x, y, z) in enumerate(X)}

    T_a = np.eye(4)
    T_a[:3, 3] = [0.5, 0.0, 0.0]
    at_border = {**project(T_a), 0: (4.0, 240.0)}  # posed, but partial: a keypoint at the image border
    posed = Candidate(Instance(keypoints=at_border, score=0.6), PoseEstimate(np.eye(4), 2.0, [1, 2, 3], ""), T_a)

    def unposed(kps):
        return Candidate(Instance(keypoints=kps, score=0.5), PoseEstimate(None, 40.0, [], "the pose is -9 cm off "
                                                                          "the support surface"), None)

    same = unposed({k: (u + 3.0, v - 2.0) for k, (u, v) in project(T_a).items()})
    scrap = unposed({0: (100.0, 100.0), 1: (120.0, 100.0)})
    elsewhere = [unposed({0: (u, 400.0), 1: (u + 30, 400.0), 2: (u + 30, 430.0)}) for u in (60.0, 260.0, 460.0)]
    first = [posed, same, scrap] + elsewhere
    looks = iter([first] + [[] for _ in range(5)])
    moves, lines = [], []
    sv = Surveyor(lambda: SimpleNamespace(candidates=next(looks), T_base_camera=T_bc), moves.append,
                  lambda T: np.full(6, 9.0), lambda T_bo, T_ov: [T_bc], CAM, None, card, 0.0, max_relooks=2,
                  tries_per_spot=1, log=lines.append, relook_posed=False, relook_min_keypoints=3)
    res = sv.run([np.zeros(6)])
    assert res.relooks == 2
    assert sum("a posed estimate explains" in s for s in lines) == 2  # the partial posed one and its duplicate
    assert sum("too little evidence" in s for s in lines) == 1
    assert sum("re-look limit (2) reached" in s for s in lines) == 1
    assert len(res.unresolved) >= 2


def test_place_refusals_exit_2_before_anything_is_built():
    for argv, what in ((["--place", "0.4,0.1"], "--place"), (["--place", "cupboard", "--backend", "rtde"], "rtde"),
                       (["--instance", "all", "--order", "random"], "--order")):
        p = subprocess.run([sys.executable, "-m", "robot.pick", "--object", "drill", *argv], capture_output=True,
                           text=True, timeout=120)
        assert p.returncode == 2, p.stderr[-800:]
        assert what in p.stderr and "Traceback" not in p.stderr and p.stdout == ""


def test_places_joined_by_plus_are_filled_in_turn():
    """'bin+shelf': the bin's three drill spots, then the shelf's; an unknown name in the list is refused."""
    bin_ = Place("bin", np.array([0.0, -0.5, 0.0]), 0.0, (0.26, 0.32))
    shelf = Place("shelf", np.array([0.0, 0.5, 0.1]), 0.0, (0.26, 0.26))
    p = parse_place("bin+shelf", {"bin": bin_, "shelf": shelf})
    spots = p.spots(np.array([0.226, 0.076, 0.2]))
    assert [pl.name for pl, _ in spots] == ["bin"] * 3 + ["shelf"] * 2
    assert np.allclose(spots[3][0].pose(0.0, spots[3][1])[:3, 3], [0.0, 0.5 - 0.053, 0.1])
    assert "then 'shelf'" in p.describe()
    assert [pl.name for pl, _ in bin_.spots(np.array([0.226, 0.076, 0.2]))] == ["bin"] * 3
    with pytest.raises(RobotError, match="joined by"):
        parse_place("bin+cupboard", {"bin": bin_, "shelf": shelf})


def test_the_guard_lag_grows_with_the_speed_over_the_free_motion_lag():
    """At and below 8 cm/s the configured lag; faster, 4 cm more per m/s (the sim's free lag: 4.8 mm at 0.15 m/s,
    7.2 mm at 0.25 m/s, measured), so the margin over the free-motion lag stays about 4-5 mm."""
    from robot.motion.trajectory import guard_lag_m

    assert guard_lag_m(0.05, 0.006) == 0.006 and guard_lag_m(0.08, 0.006) == 0.006
    assert guard_lag_m(0.15, 0.006) == pytest.approx(0.0088)
    assert guard_lag_m(0.25, 0.006) == pytest.approx(0.0128)
    for v, free in ((0.08, 0.0027), (0.15, 0.0048), (0.2, 0.006), (0.25, 0.0072)):
        assert 0.003 <= guard_lag_m(v, 0.006) - free <= 0.006


def test_a_free_yaw_grasp_keeps_wrist_3_where_it_is():
    """A suction grasp's yaw about its approach axis is free: the pre-grasp keeps wrist 3 at its present angle (the
    joint move there spared a wrist swing), with the TCP's position and approach axis as asked."""
    from robot.motion.controller import Controller
    from robot.motion.kinematics import URKinematics
    from robot.tasks.pbvs import PBVSConfig, PBVSPicker

    T_tcp = np.eye(4)
    T_tcp[2, 3] = 0.12
    kin = URKinematics(T_tool0_tcp=T_tcp)
    ctrl = Controller(kin)
    q_now = np.array([np.pi + 0.6, -1.6, 1.6, -1.57, -1.57, 1.3])  # turned left, wrist 3 at 1.3 rad
    picker = PBVSPicker(_jumping_arm(kin, ctrl, q_now), ctrl, SimpleNamespace(size=np.array([0.2, 0.07, 0.05])), PBVSConfig(),
                        log=lambda s: None)
    T_grasp = np.diag([1.0, -1.0, -1.0, 1.0])  # tool down over a point right of the base
    T_grasp[:3, 3] = [0.45, -0.15, 0.05]
    T = picker.least_turn_yaw(T_grasp)
    assert np.allclose(T[:3, 3], T_grasp[:3, 3]) and np.allclose(T[:3, 2], T_grasp[:3, 2])
    T_pre = T.copy()
    T_pre[:3, 3] -= T[:3, 2] * picker.cfg.pregrasp_m
    res = picker.ik(T_pre, "tcp")
    assert res.converged
    turn = abs((res.q[5] - q_now[5] + np.pi) % (2 * np.pi) - np.pi)
    assert turn < 0.01
    T_pre0 = T_grasp.copy()
    T_pre0[:3, 3] -= T_grasp[:3, 2] * picker.cfg.pregrasp_m
    res0 = picker.ik(T_pre0, "tcp")
    assert abs((res0.q[5] - q_now[5] + np.pi) % (2 * np.pi) - np.pi) > 0.5  # the yaw as given: a wrist swing
    picker.cfg.free_yaw = False
    assert picker.least_turn_yaw(T_grasp) is T_grasp


def test_a_chained_joint_path_passes_its_waypoints_without_stopping():
    """robot.motion.trajectory.joint_path: one profile through the waypoints (no stop at them), within speed and
    accel, shorter than stopping at each; the backend default still stops at each."""
    from robot.motion.trajectory import joint_move, joint_path

    q0 = np.zeros(6)
    qs = [np.array([0.3, 0.1, 0, 0, 0, 0]), np.array([0.6, 0.1, 0.1, 0, 0, 0]), np.array([0.9, 0.0, 0.1, 0, 0, 0])]
    traj = joint_path(q0, qs, 2.0, 4.0)
    t = np.linspace(0.0, traj.duration, 2001)
    Q = traj.sample(t)
    assert np.allclose(Q[0], q0) and np.allclose(Q[-1], qs[-1])
    for q in qs[:-1]:  # passes each waypoint
        assert np.linalg.norm(Q - q, axis=1).min() < 2e-3
    v = np.abs(np.diff(Q, axis=0)).max(axis=1) / np.diff(t)
    assert v.max() <= 2.0 + 1e-6
    i = int(np.argmin(np.linalg.norm(Q - qs[0], axis=1)))
    assert v[i] > 0.5  # moving at the first waypoint, not stopped there
    stops = sum(joint_move(a, b, 2.0, 4.0).duration for a, b in zip([q0] + qs[:-1], qs))
    assert traj.duration < 0.75 * stops
    assert joint_path(q0, [q0], 2.0, 4.0).duration < 1e-3  # nothing to do


def test_a_survey_view_below_the_clearance_height_moves_back_along_its_axis():
    """A small object's survey view stands the tool below clear_z: PickRun._reach_survey backs the camera off along
    its optical axis (same direction, up to SURVEY_BACK_M) until the arm keeps clear_z; a view already clear is
    left as it is."""
    from robot.motion.controller import Controller
    from robot.motion.kinematics import URKinematics
    from robot.tasks.pbvs import PBVSConfig, PBVSPicker
    from robot.tasks.pick import SURVEY_BACK_M, PickRun

    T_tcp, T_cam = np.eye(4), np.eye(4)
    T_tcp[2, 3] = 0.12
    T_cam[:3, 3] = [0.0, -0.08, 0.03]
    kin = URKinematics(T_tool0_tcp=T_tcp, T_tool0_camera=T_cam)
    ctrl = Controller(kin)
    run = object.__new__(PickRun)
    run.s = SimpleNamespace(backend=_jumping_arm(kin, ctrl, [np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]),
                            card=SimpleNamespace(size=np.array([0.16, 0.11, 0.08])))
    run.ctrl, run.log = ctrl, (lambda s: None)
    run.cfg = PBVSConfig(clear_z=0.30)
    picker = PBVSPicker(run.s.backend, ctrl, run.s.card, run.cfg, log=run.log)
    T = look_at(np.array([0.40, 0.0, 0.38]), np.array([0.55, 0.0, 0.0]))
    q = run._reach(T)
    assert q is not None and picker.lowest(q) < 0.30
    q2 = run._reach_survey(T)
    assert picker.lowest(q2) >= 0.30
    T2 = kin.fk(q2, "camera")
    assert np.allclose(T2[:3, :3], T[:3, :3], atol=2e-3)  # the same view direction
    d = T[:3, 3] - T2[:3, 3]
    assert 0.0 < d @ T[:3, 2] <= SURVEY_BACK_M and np.linalg.norm(np.cross(d, T[:3, 2])) < 2e-3  # back on the axis
    high = look_at(np.array([0.40, 0.0, 0.55]), np.array([0.55, 0.0, 0.0]))
    assert np.allclose(run._reach_survey(high), run._reach(high))


def test_a_spot_out_of_reach_is_passed_over_and_left_free(monkeypatch):
    """PickRun._place_held puts each object at the first free spot the arm reaches with it as held: a place 1.4 m
    out is passed over for the bin's spots; with every reachable spot taken the object goes back where it stood,
    with a one-line reason."""
    from robot.motion.controller import Controller
    from robot.motion.kinematics import URKinematics
    from robot.tasks.pbvs import PBVSConfig, PBVSPicker
    from robot.tasks.pick import PickRun

    T_tcp = np.eye(4)
    T_tcp[2, 3] = 0.12
    kin = URKinematics(T_tool0_tcp=T_tcp)
    ctrl = Controller(kin)
    card = SimpleNamespace(size=np.array([0.226, 0.076, 0.2]))
    picker = PBVSPicker(_jumping_arm(kin, ctrl, [np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]), ctrl, card,
                        PBVSConfig(clear_z=0.28), log=lambda s: None)
    G = np.diag([1.0, -1.0, -1.0, 1.0])
    G[:3, 3] = [-0.035, 0.0, 0.217]  # the drill card's grasp: the TCP in the object frame
    T_est = np.eye(4)
    T_est[:3, 3] = [0.5, 0.0, 0.0]
    picker.T_base_tcp_grasp = T_est @ G
    run = object.__new__(PickRun)
    run.s = SimpleNamespace(card=card)
    run.log, run.phase, run._spots_used = (lambda s: None), (lambda *a: None), set()
    run.place = Place("far", np.array([1.4, 0.0, 0.0]), 0.0,
                      more=(Place("bin", np.array([0.0, -0.5, 0.0]), 0.0, (0.26, 0.22)),))
    put = []
    monkeypatch.setattr(Placer, "place", lambda self, T, T_tcp_object, then_view=None: put.append(T[:3, 3].copy())
                        or SimpleNamespace(placed=True, reason="", chained_s=0.0))
    first, second, third = (run._place_held(picker, T_est) for _ in range(3))
    assert (first["place"], first["spot"], second["spot"]) == ("bin", 1, 2)
    assert np.allclose(put[0], [0.0, -0.553, 0.0]) and np.allclose(put[1], [0.0, -0.447, 0.0])
    assert not third["placed"] and "no free spot" in third["reason"] and np.allclose(put[2], [0.5, 0.0, 0.0])


def test_the_sim_bin_and_shelf_hold_three_hammers():
    """The sim's bin (30 x 44 cm inside) takes two hammers (24.8 x 17.6 cm) side by side and the shelf one, so a
    clear run of three hammers has a spot for each."""
    from robot.tasks.sim_setup import SimWorld

    places = SimWorld.places(SimpleNamespace(layout=SimpleNamespace(scale=1.0, table_z=0.0)))
    hammers = parse_place("bin+shelf", places).spots(np.array([0.248, 0.176, 0.043]))
    assert [pl.name for pl, _ in hammers] == ["bin", "bin", "shelf"]
    assert len(places["bin"].spots(np.array([0.226, 0.076, 0.217]))) == 4  # four drills side by side


def _drill_picker():
    """A PBVSPicker on a kinematic arm with a drill-like card (its grasp: the TCP in the object frame)."""
    from robot.motion.controller import Controller
    from robot.motion.kinematics import URKinematics
    from robot.tasks.pbvs import PBVSConfig, PBVSPicker

    T_tcp = np.eye(4)
    T_tcp[2, 3] = 0.12
    kin = URKinematics(T_tool0_tcp=T_tcp)
    ctrl = Controller(kin)
    G = np.diag([1.0, -1.0, -1.0, 1.0])
    G[:3, 3] = [-0.035, 0.0, 0.217]
    card = SimpleNamespace(size=np.array([0.226, 0.076, 0.2]), grasp_pose=G)
    return PBVSPicker(_jumping_arm(kin, ctrl, [np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]), ctrl, card,
                      PBVSConfig(clear_z=0.28), log=lambda s: None), card


def test_a_place_is_refused_only_when_none_of_its_spots_is_in_reach(monkeypatch):
    """check_place, with an arm that reaches 0.8 m out: a row whose first spot lies beyond and whose second lies
    within is accepted (the place passes the first over); a place 1.4 m out, alone or after one in reach, is
    refused with one line naming it."""
    from robot.tasks.place import check_place

    picker, card = _drill_picker()
    monkeypatch.setattr(Placer, "can_place", lambda self, T, T_tcp_object: T[0, 3] < 0.8)
    row = Place("row", np.array([0.75, 0.0, 0.0]), 180.0, (0.6, 0.1))
    spots = [row.position + s for s in row.slots(card.size)]
    assert len(spots) == 2 and spots[0][0] > 0.8 > spots[1][0]
    check_place(picker, row, card)
    far = Place("far", np.array([1.4, 0.0, 0.0]), 0.0)
    with pytest.raises(RobotError, match=r"^the place 'far' .* is out of the arm's reach for this object: choose"):
        check_place(picker, far, card)
    with pytest.raises(RobotError, match=r"^the place 'far' .* is out of the arm's reach"):
        check_place(picker, Place("row", row.position, 180.0, row.area, (far,)), card)
    with pytest.raises(RobotError, match=r"has 1 spot\(s\) in the arm's reach for this object, not 2"):
        check_place(picker, row, card, slots=2)


def test_the_sim_releases_as_soon_as_the_pad_is_clear_and_nothing_moves():
    """SimBackend.gripper_open ends its wait (at most 0.3 s) once the pad touches nothing and what it held is at
    rest: with nothing held, after 0.04 s; with the suction already off, at once. gripper_close with nothing at
    the pad waits its whole timeout (0.5 s) for a seal that never comes."""
    from robot.backends.sim import SimBackend
    from sim_scenes.scene import SceneConfig, build_scene

    b = SimBackend(build_scene(SceneConfig(object="paper_box", n_instances=1, seed=3)))
    try:
        b.reset_arm(np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]))
        t0 = b.time()
        b.gripper_close()
        assert b.time() - t0 == pytest.approx(0.5, abs=0.01) and not b.gripper_grasped()
        t0 = b.time()
        b.gripper_open()
        assert 0.03 < b.time() - t0 < 0.06
        t0 = b.time()
        b.gripper_open()
        assert b.time() == t0
    finally:
        b.close()


def _scripted_placer(monkeypatch, held: list[bool]):
    """A Placer on a recording picker: each vacuum read pops the next of `held`; motions are only recorded."""
    calls: list[str] = []
    T_tool = np.eye(4)
    backend = SimpleNamespace(gripper_grasped=lambda: held.pop(0), joint_positions=lambda: np.zeros(6),
                              gripper_open=lambda: calls.append("open"))
    kin = SimpleNamespace(fk=lambda q, frame: T_tool.copy(), frame_offset=lambda frame: np.eye(4))
    cfg = SimpleNamespace(clear_z=0.28, linear_speed=0.25, carry_joint_speed=1.05, carry_joint_accel=1.4,
                          place_slow_zone_m=0.015, place_descent_speed=0.4, place_stop_lag_m=0.02,
                          approach_speed=0.05, blocked_m=0.02, pregrasp_m=0.12,
                          rise_speed=0.5, rise_accel=2.5)
    def move(what: str, T: np.ndarray) -> bool:
        T_tool[2, 3] = T[2, 3]
        calls.append(f"{what} to z={T[2, 3]:.3f}")
        return True

    picker = SimpleNamespace(backend=backend, cfg=cfg, kin=kin, move_tcp_linear=lambda T, v, a=None: move("linear", T),
                             _cross=lambda q, T, z, v, a: calls.append("carry"),
                             move_tcp_guarded=lambda T, v, lag=None: move("guarded", T))
    placer = Placer(picker)
    T_goal, T_over = np.eye(4), np.eye(4)
    T_goal[2, 3], T_over[2, 3] = 0.2, 0.5
    monkeypatch.setattr(Placer, "_reach", lambda self, T, T_to: (T_goal, T_over, np.zeros(6)))
    monkeypatch.setattr(Placer, "reachable", lambda self, T, q_seed=None: None)
    T_tool[:3, 3] = [0.3, 0.0, 0.5]  # at the carry height, not yet over the place: the carry crosses
    return placer, calls


def test_a_place_reads_the_vacuum_after_the_carry_and_lowers_nothing_it_lost(monkeypatch):
    """The lift before a place has no hold: the vacuum is read before the carry and again over the place. Lost on
    the way: no way down, no release, `dropped`; held: down fast to place_slow_zone_m above the release, then the
    slow guarded rest, release, rise."""
    placer, calls = _scripted_placer(monkeypatch, [True, False])
    res = placer.place(np.eye(4), np.eye(4))
    assert not res.placed and res.dropped and "not held after the carry" in res.reason
    assert calls == ["carry"]
    placer, calls = _scripted_placer(monkeypatch, [False])
    res = placer.place(np.eye(4), np.eye(4))
    assert res.dropped and calls == []  # nothing held from the start (a put-back after a drop): nothing moves
    placer, calls = _scripted_placer(monkeypatch, [True, True])
    assert placer.place(np.eye(4), np.eye(4)).placed
    assert calls == ["carry", "guarded to z=0.215", "guarded to z=0.200", "open", "linear to z=0.320"]
