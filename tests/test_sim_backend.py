"""Sim backend: MuJoCo and Pinocchio agree, moves reach their targets within limits, straight lines stay straight,
and the suction pad really lifts an object (adhesion contact) while the others stay put."""
import numpy as np
import pytest

from robot.backends.sim import SimBackend
from robot.motion.controller import pose_error
from robot.errors import RobotError
from sim_scenes.scene import SceneConfig, build_scene

Q_OVER = np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0])


@pytest.fixture(scope="module")
def sim():
    scene = build_scene(SceneConfig(object="paper_box", n_instances=2, seed=3))
    scene.settle()
    b = SimBackend(scene)
    b.reset_arm(Q_OVER)
    yield b
    b.close()


def _recording(b):
    """Record tool0 positions at every physics step of the next motion."""
    trace = []
    step = b.scene.step

    def rec(n=1):
        step(n)
        trace.append(b.tcp_pose()[:3, 3].copy())
    b.scene.step = rec
    return trace, lambda: setattr(b.scene, "step", step)


def test_mujoco_matches_pinocchio_and_gt_in_base(sim):
    q = Q_OVER + np.array([0.2, -0.1, 0.15, 0.1, -0.2, 0.3])
    sim.reset_arm(q)
    assert np.abs(sim.tcp_pose() - sim.kin.fk(sim.joint_positions())).max() < 1e-9
    T_wc = sim.scene.camera_pose("wrist")
    assert np.allclose(np.linalg.inv(sim.scene.T_world_base) @ T_wc, sim.kin.fk(sim.joint_positions(), "camera"),
                       atol=1e-9)
    gt = sim.gt_instance_poses()
    assert len(gt) == 2 and all(0.25 < T[0, 3] < 0.7 and abs(T[2, 3]) < 0.01 for T in gt)
    sim.reset_arm(Q_OVER)


def test_move_joints_reaches_target_in_time(sim):
    q1 = Q_OVER + np.array([0.3, 0.1, -0.2, 0.0, 0.2, -0.4])
    t0 = sim.time()
    sim.move_joints(q1, speed=0.5, accel=1.0)
    assert np.abs(sim.joint_positions() - q1).max() < 3e-3
    assert sim.time() - t0 >= 0.4 / 0.5  # the largest joint step is 0.4 rad at 0.5 rad/s
    with pytest.raises(RobotError, match="joint limits"):
        sim.move_joints(np.array([0, 0, 4.0, 0, 0, 0]))
    sim.move_joints(Q_OVER, 1.0, 2.0)


def test_move_linear_is_straight(sim):
    T0 = sim.tcp_pose()
    T1 = T0.copy()
    T1[:3, 3] += (0.08, -0.06, -0.10)
    trace, undo = _recording(sim)
    try:
        sim.move_linear(T1, speed=0.1, accel=0.5)
    finally:
        undo()
    d = T1[:3, 3] - T0[:3, 3]
    p = np.array(trace) - T0[:3, 3]
    off = np.linalg.norm(p - np.outer(p @ d / (d @ d), d), axis=1)
    assert off.max() < 0.003
    dp, dr = pose_error(sim.tcp_pose(), T1)
    assert dp < 0.002 and dr < np.radians(0.5)
    sim.move_joints(Q_OVER, 1.0, 2.0)


def test_suction_grasp_lifts_one_object(sim):
    """Ground truth drives the arm here (a backend test, not a pick): approach, grasp, lift 15 cm, release."""
    from sim_scenes.objects import get_object

    obj = get_object("paper_box")
    gt0 = sim.gt_instance_poses()
    T_grasp = gt0[0] @ obj.grasp_pose
    T_tcp = sim.kin.frame_offset("tcp")
    T_pre = T_grasp.copy()
    T_pre[:3, 3] -= 0.08 * T_grasp[:3, 2]
    res = sim.ctrl.solve_ik(sim.joint_positions(), T_pre, "tcp", max_steps=600)
    assert res.converged
    sim.move_joints(res.q, 1.0, 2.0)
    T_press = T_grasp.copy()
    T_press[:3, 3] += 0.004 * T_grasp[:3, 2]
    sim.move_linear(T_press @ np.linalg.inv(T_tcp), 0.05, 0.5)
    assert not sim.gripper_grasped()
    t0 = sim.time()
    sim.gripper_close()
    assert sim.gripper_grasped() and sim.held_instances() == {0}
    assert sim.time() - t0 == pytest.approx(0.1, abs=0.01)  # held: the dwell ends once the seal has held 0.1 s
    T_up = sim.tcp_pose()
    T_up[2, 3] += 0.15
    sim.move_linear(T_up, 0.15, 0.5)
    sim.servo_joints(sim.joint_positions(), 1.0)
    gt1 = sim.gt_instance_poses()
    assert gt1[0][2, 3] - gt0[0][2, 3] > 0.10 and sim.gripper_grasped()
    assert np.linalg.norm(gt1[1][:3, 3] - gt0[1][:3, 3]) < 0.02
    sim.gripper_open()
    sim.servo_joints(sim.joint_positions(), 1.0)
    assert not sim.gripper_grasped() and sim.gt_instance_poses()[0][2, 3] < 0.05


def test_guarded_linear_move_stops_on_what_it_meets_and_arrives_in_free_space(sim):
    """Driven into the table, the guarded line stops and holds at the surface instead of pressing on; the same
    move in free space arrives and says so."""
    sim.move_joints(Q_OVER, 1.0, 2.0)
    T_over = sim.kin.fk(sim.joint_positions(), "tool0")
    T_free = T_over.copy()
    T_free[2, 3] -= 0.05
    assert sim.move_linear_guarded(T_free, 0.05, 0.5, 0.006)
    assert np.linalg.norm(sim.tcp_pose()[:3, 3] - T_free[:3, 3]) < 0.006
    tcp_len = float(np.linalg.norm(sim.kin.frame_offset("tcp")[:3, 3]))
    T_down = T_free.copy()
    T_down[2, 3] = tcp_len - 0.03  # the TCP 3 cm under the table top (base z = 0)
    assert not sim.move_linear_guarded(T_down, 0.05, 0.5, 0.006)
    z_tcp = sim.kin.fk(sim.joint_positions(), "tcp")[2, 3]
    assert -0.01 < z_tcp < 0.02  # held at the table, not 3 cm into it
    sim.move_joints(Q_OVER, 1.0, 2.0)


def test_a_joint_move_going_on_into_a_guarded_line_is_quicker_and_still_stops_on_what_it_meets(sim):
    """move_joints_into_guarded: a 0.6 rad swing into a 10 cm line down arrives at the line's end sooner than the
    same two moves one after the other (no stop, no settle between); driven into the table, the line stops and
    holds at the surface instead of pressing on."""
    from robot.backends.base import GuardedLine

    q_b = Q_OVER + np.array([0.6, 0, 0, 0, 0, 0.3])
    T_end = sim.kin.fk(q_b, "tool0")
    T_end[2, 3] -= 0.10
    line = GuardedLine(T_end, 0.15, 1.2, 0.0088)
    times = []
    for chained in (False, True):
        sim.move_joints(Q_OVER, 1.0, 2.0)
        t0 = sim.time()
        if chained:
            assert sim.move_joints_into_guarded([q_b], 2.0, 4.0, line)
        else:
            sim.move_joints(q_b, 2.0, 4.0)
            assert sim.move_linear_guarded(T_end, 0.15, 1.2, 0.0088)
        times.append(sim.time() - t0)
        assert np.linalg.norm(sim.tcp_pose()[:3, 3] - T_end[:3, 3]) < 2e-3
    assert times[1] < times[0] - 0.15
    tcp_len = float(np.linalg.norm(sim.kin.frame_offset("tcp")[:3, 3]))
    T_down = T_end.copy()
    T_down[2, 3] = tcp_len - 0.03  # the TCP 3 cm under the table top
    sim.move_joints(Q_OVER, 1.0, 2.0)
    assert not sim.move_joints_into_guarded([q_b], 2.0, 4.0, GuardedLine(T_down, 0.15, 1.2, 0.0088))
    z_tcp = sim.kin.fk(sim.joint_positions(), "tcp")[2, 3]
    assert -0.01 < z_tcp < 0.02  # held at the table, not 3 cm into it
    sim.move_joints(Q_OVER, 1.0, 2.0)
