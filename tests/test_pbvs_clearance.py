"""PBVS joint moves keep the tool above the objects: a move whose straight joint path would sweep the tool low
rises first, crosses at the clearance height and comes straight down (a recording fake arm, Pinocchio FK)."""
from types import SimpleNamespace

import numpy as np
import pytest

from fakes.kinematic_arm import KinematicArm
from robot.motion.controller import Controller
from robot.motion.kinematics import URKinematics
from robot.geometry.frames import look_down_pose
from robot.tasks.pbvs import PBVSConfig, PBVSPicker

TABLE_Z = 0.0


class KinArm(KinematicArm):
    """Joints -> FK; joint moves jump to the target, linear moves solve IK for the target (recorded with the path's
    tool heights so the test can see how low each move went)."""

    def __init__(self, kin, ctrl, q):
        self.kin, self.ctrl, self.q = kin, ctrl, np.array(q, float)
        self.moves = []  # (kind, lowest tool z along the move)

    def _low(self, q):
        return min(self.kin.fk(q, "tcp")[2, 3], self.kin.fk(q, "tool0")[2, 3])

    def move_joints(self, q, speed=0.5, accel=1.0):
        qs = self.q[None] + np.linspace(0, 1, 40)[:, None] * (np.asarray(q) - self.q)[None]
        self.moves.append(("joint", min(self._low(x) for x in qs)))
        self.q = np.array(q, float)

    def move_linear(self, T, speed=0.1, accel=0.5):
        z0 = self._low(self.q)
        res = self.ctrl.solve_ik(self.q, T, "tool0", max_steps=600)
        assert res.converged
        self.moves.append(("linear", min(z0, self._low(res.q))))  # straight line: lowest at one of its ends
        self.q = res.q

    def camera_frame(self): return np.zeros((480, 640, 3), np.uint8)
    def camera_info(self): ...


@pytest.fixture(scope="module")
def setup():
    T_tcp = np.eye(4)
    T_tcp[2, 3] = 0.12
    kin = URKinematics(T_tool0_tcp=T_tcp)
    return kin, Controller(kin), SimpleNamespace(size=np.array([0.2, 0.07, 0.19]))  # a drill-sized box


def low_q(picker, x, y):
    """Joints with the TCP 4 cm above the table at (x, y), pointing down."""
    T = look_down_pose(np.array([x, y, TABLE_Z + 0.04]), 0.0, np.array([0.0, -1.0, 0.0]))
    res = picker.ik(T, "tcp")
    assert res.converged
    return res.q


@pytest.mark.parametrize("clear", [True, False])
def test_a_low_to_low_move_rises_crosses_high_and_comes_down(setup, clear):
    kin, ctrl, card = setup
    z = TABLE_Z + 1.5 * card.size[2] + 0.05
    arm = KinArm(kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]))
    picker = PBVSPicker(arm, ctrl, card, PBVSConfig(clear_z=z if clear else None), log=lambda s: None)
    qa, qb = low_q(picker, 0.45, 0.25), low_q(picker, 0.45, -0.25)
    arm.q, arm.moves = qa, []
    picker.move_joints_clear(qb)
    T_end = kin.fk(arm.q, "tcp")
    np.testing.assert_allclose(T_end[:3, 3], kin.fk(qb, "tcp")[:3, 3], atol=2e-3)  # it ends where asked
    if not clear:
        assert [k for k, _ in arm.moves] == ["joint"]
        return
    assert [k for k, _ in arm.moves] == ["linear", "joint", "linear"]  # up, across, down
    assert arm.moves[1][1] >= z - 1e-3  # the crossing stays at the clearance height


def test_a_move_that_stays_high_is_one_joint_move(setup):
    kin, ctrl, card = setup
    arm = KinArm(kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]))
    picker = PBVSPicker(arm, ctrl, card, PBVSConfig(clear_z=0.1), log=lambda s: None)
    T = look_down_pose(np.array([0.45, -0.1, 0.45]), 0.0, np.array([0.0, -1.0, 0.0]))
    q = picker.ik(T, "tcp").q
    picker.move_joints_clear(q)
    assert [k for k, _ in arm.moves] == ["joint"]


def test_workspace_takes_the_tallest_height_or_refuses_it():
    from robot.errors import RobotError
    from robot.tasks.pick import parse_workspace

    ws = parse_workspace("0.3,0.65,-0.3,0.3,0.0,0.25")
    assert ws.x == (0.3, 0.65) and ws.max_height == 0.25
    assert parse_workspace("0.3,0.65,-0.3,0.3,0.0").max_height is None
    for bad in ("0.3,0.65,-0.3,0.3,0.0,-0.1", "0.3,0.65,-0.3,0.3,0.0,2", "0.3,0.65,-0.3,0.3"):
        with pytest.raises(RobotError, match="X0,X1,Y0,Y1,Z\\[,H\\]"):
            parse_workspace(bad)


@pytest.mark.slow
def test_sim_objects_stay_out_of_the_shoulder_sweep():
    """No object is placed where the shoulder's motor housing passes when the arm pans (it knocked a hammer)."""
    import mujoco

    from sim_scenes import scene as S

    lay = S.sim_layout("ur5")
    assert lay.sweep_radius == pytest.approx(0.13585 + 0.054 + 0.03)
    for seed in range(12):
        sc = S.build_scene(S.SceneConfig(object="hammer", n_instances=4, distractors=2, seed=seed))
        mujoco.mj_forward(sc.model, sc.data)
        T_base_world = np.linalg.inv(sc.T_world_base)
        for inst in sc.instances:
            for g in range(sc.model.ngeom):
                if sc.model.geom_bodyid[g] == inst.body_id:
                    p = T_base_world @ np.r_[sc.data.geom_xpos[g], 1.0]
                    assert np.abs(p[:2]).max() > lay.sweep_radius - 0.03, (seed, inst.name)


#: A servo-view pose the sim's extinguisher pick took (seed 1002): camera near the base looking out, elbow up at
#: 0.33 m, so the elbow rule passed it, but the upper arm came down on a 22 cm extinguisher standing at (0.34, 0.15).
Q_UPPER_ARM_LOW = [1.0155, -2.5378, 2.239, -0.2861, -1.0089, -2.7989]
Q_GRASP = [2.9224, -1.755, 1.997, -1.8143, -1.5708, -0.5672]  # the same pick's grasp of an extinguisher at x 0.41


def test_the_upper_arm_keeps_out_of_where_objects_stand(setup):
    from robot.tasks.pbvs import box_distance, upper_arm_axis

    kin, ctrl, card = setup
    arm = KinArm(kin, ctrl, np.array(Q_GRASP))
    box = (np.array([0.3 - 0.07, -0.3 - 0.07, TABLE_Z]), np.array([0.65 + 0.07, 0.3 + 0.07, TABLE_Z + 0.223]))
    loose = PBVSPicker(arm, ctrl, card, PBVSConfig(), log=lambda s: None)
    kept = PBVSPicker(arm, ctrl, card, PBVSConfig(keepout=box), log=lambda s: None)
    assert loose.arm_clear(np.array(Q_UPPER_ARM_LOW), keepout=True)  # no box: the elbow rule alone let it through
    assert kept.arm_clear(np.array(Q_UPPER_ARM_LOW)) and not kept.arm_clear(np.array(Q_UPPER_ARM_LOW), keepout=True)
    assert kept.arm_clear(np.array(Q_GRASP)) and not kept.arm_clear(np.array(Q_GRASP), keepout=True)  # tool down there
    q_view = kept.ik(look_down_pose(np.array([0.45, 0.0, 0.0]), 0.45, np.array([0.0, -1.0, 0.0])), "camera").q
    assert kept.arm_clear(q_view, keepout=True)  # looking down from 45 cm: all of the arm above the box
    # the axis: on upper_arm_link's z axis, ending at the elbow joint's height
    P = upper_arm_axis(kin, np.array(Q_UPPER_ARM_LOW))
    T = kin.fk(np.array(Q_UPPER_ARM_LOW), "upper_arm_link")
    off = P - T[:3, 3]
    np.testing.assert_allclose(np.cross(off, T[:3, 2]), 0.0, atol=1e-9)
    assert P[-1, 2] == pytest.approx(kin.fk(np.array(Q_UPPER_ARM_LOW), "forearm_link")[2, 3], abs=0.02)
    assert box_distance(np.array([[0.5, 0.0, 0.1], [0.5, 0.0, 0.323]]), *box) == pytest.approx([0.0, 0.1])


def test_servo_views_that_keep_the_upper_arm_out_come_first(setup):
    """A reachable view that puts the upper arm in the objects' box is tried only after the views that keep out."""
    from robot.tasks.pbvs import TargetLost

    kin, ctrl, card = setup
    box = (np.array([0.23, -0.37, TABLE_Z]), np.array([0.72, 0.37, TABLE_Z + 0.223]))
    arm = KinArm(kin, ctrl, np.array(Q_GRASP))
    picker = PBVSPicker(arm, ctrl, card, PBVSConfig(keepout=box, max_view_tries=2), log=lambda s: None)
    T_in = kin.fk(np.array(Q_UPPER_ARM_LOW), "camera")  # reachable only with the upper arm over the box's edge
    T_out = look_down_pose(np.array([0.45, 0.0, 0.0]), 0.4, np.array([0.0, -1.0, 0.0]))
    picker.view_poses = lambda T: [T_in, T_out]
    seen = []
    with pytest.raises(TargetLost):
        picker._look(np.eye(4), lambda: seen.append(kin.fk(arm.q, "camera")[:3, 3]) or [])
    assert len(seen) == 2
    np.testing.assert_allclose(seen[0], T_out[:3, 3], atol=2e-3)  # the view that keeps out first
    np.testing.assert_allclose(seen[1], T_in[:3, 3], atol=2e-3)


def _views_either_side_of_the_base():
    """A 10 cm tool's arm and the joints of two survey views either side of its base (the sim's paper-box plan,
    views 8 and 9), whose straight joint path swings the tool 13 cm under a 28 cm clearance height."""
    T_tcp = np.eye(4)
    T_tcp[2, 3] = 0.1
    kin = URKinematics(T_tool0_tcp=T_tcp)
    return (kin, Controller(kin), np.array([1.3694, -2.1556, 2.2738, -0.8708, -1.1213, -2.7552]),
            np.array([4.1299, -1.9103, 2.4237, -2.4173, -2.4322, 1.143]))


@pytest.mark.parametrize("via", [True, False])
def test_a_crossing_whose_joint_path_swings_low_goes_over_the_dip_or_round_the_base(via, monkeypatch):
    """Two survey views either side of the base (the sim's paper-box plan, views 8 and 9): the straight joint path
    between the poses above them swings the tool 13 cm under the clearance height. The crossing goes through one
    waypoint raised over the dip (two straight joint halves, about the direct move's length); where no such
    waypoint keeps it up, round the base through waypoints (with both, the quicker). Every move stays up there, and
    it ends at the goal."""
    from robot.motion.trajectory import joint_move, joint_path
    kin, ctrl, q8, q9 = _views_either_side_of_the_base()
    z = 0.28
    arm = KinArm(kin, ctrl, q8)
    picker = PBVSPicker(arm, ctrl, SimpleNamespace(size=np.array([0.16, 0.11, 0.08])), PBVSConfig(clear_z=z),
                        log=lambda s: None)
    assert picker.path_min_z(q8, q9) < z - 0.1  # the direct joint move dips far under the clearance height
    if not via:
        monkeypatch.setattr(picker, "raised_via", lambda *a, **k: None)
    else:
        monkeypatch.setattr(picker, "_arc_joints", lambda *a, **k: None)
        T_up = kin.fk(q8, "tool0")
        T_up[2, 3] += z - picker.lowest(q8)
        q_up = ctrl.solve_ik(q8, T_up, "tool0", max_steps=600).q
        T_over = kin.fk(q9, "tool0")
        T_over[2, 3] += z - picker.lowest(q9)
        q_over = ctrl.solve_ik(q9, T_over, "tool0", max_steps=600).q
        w = picker.raised_via(q_up, q_over, z)
        assert w is not None
        assert min(picker.path_min_z(q_up, w), picker.path_min_z(w, q_over)) >= z - 0.005
        direct, through = joint_move(q_up, q_over, 2.0, 4.0).duration, joint_path(q_up, [w, q_over], 2.0, 4.0).duration
        assert through < 1.15 * direct
    picker.move_joints_clear(q9)
    kinds = [k for k, _ in arm.moves]
    assert kinds[0] == "linear" and kinds[-1] == "linear"  # up, across, down
    assert kinds.count("joint") == 2 if via else kinds.count("joint") >= 3  # over the dip, or round the base
    assert min(low for k, low in arm.moves[1:-1]) >= z - 0.006
    np.testing.assert_allclose(kin.fk(arm.q, "tcp")[:3, 3], kin.fk(q9, "tcp")[:3, 3], atol=2e-3)


class BlockedDownArm(KinArm):
    """KinArm whose guarded straight lines stop where the TCP would pass below `stop_z` (something stands there)."""

    def __init__(self, kin, ctrl, q, stop_z):
        super().__init__(kin, ctrl, q)
        self.stop_z = stop_z

    def move_linear_guarded(self, T, speed=0.05, accel=0.5, stop_lag_m=0.01):
        T = np.asarray(T, float).copy()
        z_tcp = (T @ self.kin.frame_offset("tcp"))[2, 3]
        stopped = z_tcp < self.stop_z
        if stopped:
            T[2, 3] += self.stop_z - z_tcp
        self.move_linear(T, speed, accel)
        self.moves[-1] = ("guarded", self.moves[-1][1])
        return not stopped


def test_a_way_down_that_meets_something_goes_back_up_and_says_so(setup):
    """The straight way down to a low viewing pose is guarded: stopped by something on the way, the arm goes back up
    to the crossing height and reports the pose unreached (the survey then skips that view)."""
    kin, ctrl, card = setup
    z = TABLE_Z + 1.5 * card.size[2] + 0.05
    arm = BlockedDownArm(kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]), stop_z=0.2)
    logs = []
    picker = PBVSPicker(arm, ctrl, card, PBVSConfig(clear_z=z), log=logs.append)
    qa, qb = low_q(picker, 0.45, 0.25), low_q(picker, 0.45, -0.25)
    arm.q, arm.moves = qa, []
    assert picker.move_joints_clear(qb) is False
    assert [k for k, _ in arm.moves] == ["linear", "joint", "guarded", "linear"]  # up, across, down (stopped), up
    assert kin.fk(arm.q, "tcp")[2, 3] >= z - 2e-3  # back at the clearance height
    assert any("the way down met something" in m for m in logs)
    arm.stop_z, arm.q = -1.0, qa  # nothing in the way: it arrives
    assert picker.move_joints_clear(qb) is True
    np.testing.assert_allclose(kin.fk(arm.q, "tcp")[:3, 3], kin.fk(qb, "tcp")[:3, 3], atol=2e-3)


class PathArm(KinArm):
    """KinArm that records a chained joint path's waypoints and jumps to its last."""

    def camera_info(self):
        from robot.backends.base import CameraInfo
        return CameraInfo(640, 480, np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), np.zeros(5))

    def move_joints_path(self, qs, speed=0.5, accel=1.0, blend_m=0.02):
        self.moves.append(("path", [np.array(q, float) for q in qs]))
        self.q = np.array(qs[-1], float)


def _released_low(setup, clear_z):
    """A PathArm just released 4 cm over the table at (0.45, 0.25): (kin, arm, picker, the TCP there, 12 cm over it,
    the next target's estimate at (0.5, -0.2))."""
    kin, ctrl, card = setup
    arm = PathArm(kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]))
    picker = PBVSPicker(arm, ctrl, card, PBVSConfig(clear_z=clear_z), log=lambda s: None)
    arm.q, arm.moves = low_q(picker, 0.45, 0.25), []
    T_rel = kin.fk(arm.q, "tcp")
    T_up = T_rel.copy()
    T_up[2, 3] += 0.12
    T_next = np.eye(4)
    T_next[:3, 3] = [0.5, -0.2, TABLE_Z]
    return kin, arm, picker, T_rel, T_up, T_next


@pytest.mark.parametrize("clear_z", [0.15, 0.80])
def test_the_rise_after_a_release_goes_on_into_the_next_view_in_one_path(setup, clear_z):
    """Placer.rise_into: the rise straight up from the release and the move on to the next target's first view as
    one chained joint path, the rise's waypoints on the vertical line; where the move on would dip under the
    clearance height (0.8 m: above the view itself) nothing moves and the place rises on its own."""
    from robot.tasks.place import Placer

    kin, arm, picker, T_rel, T_up, T_next = _released_low(setup, clear_z)
    q_view = picker.first_view_joints(T_next)
    chained = Placer(picker).rise_into(T_up, T_next)
    if clear_z > 0.5:
        assert chained is None and arm.moves == []
        return
    assert chained is not None and [k for k, _ in arm.moves] == ["path"]
    qs = arm.moves[0][1]
    rise = [kin.fk(q, "tcp")[:3, 3] for q in qs[:-1]]
    assert len(rise) == 4  # 12 cm in 3 cm steps
    np.testing.assert_allclose([p[:2] for p in rise], [T_rel[:2, 3]] * 4, atol=1e-3)
    np.testing.assert_allclose([p[2] for p in rise], T_rel[2, 3] + np.array([0.03, 0.06, 0.09, 0.12]), atol=1e-3)
    np.testing.assert_allclose(kin.fk(qs[-1], "camera"), kin.fk(q_view, "camera"), atol=1e-6)
    assert picker.path_min_z(qs[-2], qs[-1]) >= clear_z


def test_a_crossing_takes_the_quicker_of_the_raised_waypoint_and_the_arc():
    """Where both ways over a dipping crossing stay up, the chained joint path taken is the one whose timing (the
    joints' speed and acceleration) is shorter."""
    from robot.motion.trajectory import joint_path
    kin, ctrl, q8, q9 = _views_either_side_of_the_base()
    cfg = PBVSConfig(clear_z=0.28)
    arm = PathArm(kin, ctrl, q8)
    picker = PBVSPicker(arm, ctrl, SimpleNamespace(size=np.array([0.16, 0.11, 0.08])), cfg, log=lambda s: None)
    seen = {}
    via_of, arc_of = picker.raised_via, picker._arc_joints

    picker.raised_via = lambda q0, q1, z: (seen.update(q0=np.array(q0), q1=np.array(q1), via=via_of(q0, q1, z))
                                            or seen["via"])
    picker._arc_joints = lambda q0, T, z: seen.update(arc=arc_of(q0, T, z)) or seen["arc"]
    picker.move_joints_clear(q9)
    assert seen["via"] is not None and seen["arc"] is not None  # both stay up here
    paths = [m[1] for m in arm.moves if m[0] == "path"]
    assert len(paths) == 1
    d = [joint_path(seen["q0"], w, cfg.joint_speed, cfg.joint_accel).duration
         for w in ([seen["via"], seen["q1"]], seen["arc"])]
    assert joint_path(seen["q0"], paths[0], cfg.joint_speed, cfg.joint_accel).duration == pytest.approx(min(d))
    assert abs(d[0] - d[1]) > 0.05  # the two differ: the choice is tested


class HeldArm(PathArm):
    """PathArm whose vacuum reads `held` and whose guarded lines arrive (recorded as 'guarded')."""

    def __init__(self, kin, ctrl, q, held=True):
        super().__init__(kin, ctrl, q)
        self.held = held

    def gripper_grasped(self): return self.held

    def move_linear_guarded(self, T, speed=0.05, accel=0.5, stop_lag_m=0.01):
        self.move_linear(T, speed, accel)
        self.moves[-1] = ("guarded", self.moves[-1][1])
        return True


def test_the_carry_goes_from_the_top_of_the_lift_to_over_the_place_and_the_place_does_not_cross_again(setup):
    """Placer.carry_waypoints: from the joints at the top of a lift (at the carry height) the waypoints end with the
    TCP over the place at the carry height, each leg staying up there; from below the carry height there are none.
    A place that starts over its goal (the lift went on into the carry) goes straight down: no crossing."""
    from robot.tasks.place import Placer

    kin, ctrl, card = setup
    arm = HeldArm(kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]))
    picker = PBVSPicker(arm, ctrl, card, PBVSConfig(clear_z=0.25), log=lambda s: None)
    placer = Placer(picker)
    T_tcp_object = np.diag([1.0, -1.0, -1.0, 1.0])  # upright under the tool, whose z points down
    T_tcp_object[2, 3] = 0.19  # a drill held by its top: its bottom 19 cm under the TCP
    z_carry = placer.carry_z(T_tcp_object)
    assert z_carry == pytest.approx(0.44)
    T_top = look_down_pose(np.array([0.45, 0.25, z_carry]), 0.0, np.array([0.0, -1.0, 0.0]))
    q_top = ctrl.solve_ik(picker.canonical_q(T_top[:3, 3]), T_top, "tcp", max_steps=600).q
    T_place = np.eye(4)
    T_place[:3, 3] = [0.45, -0.3, TABLE_Z]
    carry = placer.carry_waypoints(T_place, T_tcp_object, q_top)
    qs = carry.qs
    assert qs
    # the carry goes on into the guarded way down to the slow zone: 1.5 cm over the TCP's goal (the drill's bottom
    # 2 mm over the place, its top 19 cm up), at the place's descent speed and stop lag
    T_down = carry.down.T_base_tool @ kin.frame_offset("tcp")
    np.testing.assert_allclose(T_down[:3, 3], [0.45, -0.3, 0.19 + 0.002 + 0.015], atol=1e-6)
    cfg = picker.cfg
    assert (carry.down.speed, carry.down.stop_lag_m, carry.down.lead_m) == (
        cfg.place_descent_speed, cfg.place_stop_lag_m, cfg.guard_lead_m)
    T_end = kin.fk(qs[-1], "tcp")
    np.testing.assert_allclose(T_end[:3, 3], [0.45, -0.3, z_carry], atol=2e-3)
    assert min(picker.path_min_z(a, b) for a, b in zip([q_top] + qs[:-1], qs)) >= z_carry - 0.005
    T_low = T_top.copy()
    T_low[2, 3] -= 0.05
    q_low = ctrl.solve_ik(q_top, T_low, "tcp", max_steps=600).q
    assert placer.carry_waypoints(T_place, T_tcp_object, q_low) is None
    arm.q, arm.moves = qs[-1], []
    res = placer.place(T_place, T_tcp_object)
    assert res.placed
    assert [k for k, _ in arm.moves][:2] == ["guarded", "guarded"]  # straight down: no carry move first
    # at the slow zone already (the carry went on down there): only the slow last part and the rise
    arm.q = ctrl.solve_ik(qs[-1], carry.down.T_base_tool, "tool0", max_steps=600).q
    arm.moves = []
    assert placer.place(T_place, T_tcp_object).placed
    assert [k for k, _ in arm.moves] == ["guarded", "linear"]
    assert arm.moves[0][1] == pytest.approx(0.192, abs=1e-3)  # down to the goal: the TCP 19.2 cm up
    # stopped 6 cm above the slow zone on the way down (something stands in the place): back up, nothing let go
    T_stop = carry.down.T_base_tool.copy()
    T_stop[2, 3] += 0.06
    arm.q = ctrl.solve_ik(qs[-1], T_stop, "tool0", max_steps=600).q
    arm.moves = []
    res = placer.place(T_place, T_tcp_object)
    assert not res.placed and not res.released and "blocked" in res.reason
    assert [k for k, _ in arm.moves] == ["linear"] and kin.fk(arm.q, "tcp")[2, 3] >= z_carry - 1e-3


def test_a_rise_from_a_low_release_goes_on_up_to_the_clearance_height_before_the_move_on(setup):
    """Placer.rise_into after a release 4 cm over the table with the clearance height at 30 cm: 12 cm up would leave
    the tool under it, so the rise's vertical line goes on to where the lowest of the clear frames stands 5 mm over
    it, and the move on to the next view starts there, in the same chained path."""
    from robot.tasks.place import Placer

    kin, arm, picker, T_rel, T_up, T_next = _released_low(setup, 0.30)
    assert Placer(picker).rise_into(T_up, T_next) is not None
    qs = arm.moves[0][1]
    top = qs[-2]
    np.testing.assert_allclose(kin.fk(top, "tcp")[:2, 3], T_rel[:2, 3], atol=1e-3)  # on the vertical line
    assert picker.lowest(top) == pytest.approx(0.305, abs=2e-3)
    assert picker.path_min_z(top, qs[-1]) >= 0.30


@pytest.mark.parametrize("held", [True, False])
def test_a_backend_that_cannot_blend_makes_the_carrys_way_down_only_while_the_vacuum_holds(setup, held):
    """RobotBackend.move_linear_into_path's default (rtde's): the lift, the carry, a stop, and the guarded way down
    only where the vacuum reads held there, over the place (else nothing goes down: False)."""
    from robot.backends.base import GuardedLine

    kin, ctrl, card = setup
    q0 = np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0])
    arm = HeldArm(kin, ctrl, q0, held)
    T_top = kin.fk(q0, "tool0")
    T_top[2, 3] += 0.05
    q1 = ctrl.solve_ik(q0, T_top, "tool0", max_steps=600).q + np.array([0.5, 0, 0, 0, 0, 0])
    T_down = kin.fk(q1, "tool0")
    T_down[2, 3] -= 0.1
    down = GuardedLine(T_down, 0.4, 1.2, 0.02)
    assert arm.move_linear_into_path(T_top, 0.5, 1.2, [q1], 1.05, 1.4, 0.04, down) is held
    assert [k for k, _ in arm.moves] == ["linear", "path"] + (["guarded"] if held else [])


def _servo(shift_m: float, view_tol_m: float = 0.01):
    """A servo on a fake arm whose target is seen only from the second of two views looking down at the estimate
    (from 40 cm, then 45 cm) and each look puts it `shift_m` further along base x. Returns (camera heights of the
    looks, steps, log)."""
    kin, ctrl = URKinematics(T_tool0_tcp=np.eye(4)), None
    ctrl = Controller(kin)
    card = SimpleNamespace(size=np.array([0.2, 0.07, 0.19]), grasp_pose=np.eye(4))
    arm = KinArm(kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]))
    lines = []
    picker = PBVSPicker(arm, ctrl, card, PBVSConfig(max_iters=3, view_tol_m=view_tol_m), log=lines.append)
    picker.view_poses = lambda T: [look_down_pose(T[:3, 3], h, np.array([0.0, -1.0, 0.0])) for h in (0.40, 0.45)]
    heights, T_obj = [], np.eye(4)
    T_obj[:3, 3] = [0.45, 0.0, TABLE_Z]

    def perceive():
        z = kin.fk(arm.q, "camera")[2, 3]
        heights.append(round(float(z), 2))
        if z < 0.42:
            return []
        T_obj[0, 3] += shift_m
        return [T_obj.copy()]

    T_est, steps = picker.refine(T_obj.copy(), perceive)
    return heights, steps, lines


def test_the_servo_looks_first_from_the_view_that_saw_the_target():
    """Step 1 tries the support view (nothing there), then the next (seen); step 2 looks from that one at once."""
    heights, steps, _ = _servo(0.02)
    assert heights[:3] == [0.40, 0.45, 0.45] and len(steps) >= 2


def test_the_servo_stops_when_the_next_view_would_stand_where_this_one_stood():
    """An update that moves the next view by 6 mm (under view_tol_m) ends the servo after one step, though the pose
    moved 6 mm (over pose_tol_m); 2 cm, or with the view rule off, it steps again."""
    _, steps, lines = _servo(0.006)
    assert len(steps) == 1 and steps[0].delta_m == pytest.approx(0.006)
    assert any("the next view would stand where this one stood" in s for s in lines)
    assert any("next view 6 mm" in s for s in lines)
    _, steps, _ = _servo(0.02)
    assert len(steps) == 3
    _, steps, _ = _servo(0.006, view_tol_m=0.0)
    assert len(steps) == 3
