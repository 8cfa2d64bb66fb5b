"""pink IK: reaches FK-generated targets within 2 mm / 1 deg, respects joint limits, straight-line paths stay straight."""
import numpy as np
import pytest

from robot.motion.controller import Controller, interpolate_pose, pose_error
from robot.errors import RobotError
from robot.motion.kinematics import UR5Kinematics

Q_HOME = np.array([np.pi, -1.9, 1.9, -1.57, -1.57, 0.0])


def _kin():
    T = np.eye(4)
    T[2, 3] = 0.06
    return UR5Kinematics(T_tool0_tcp=T)


def test_reaches_random_targets():
    k = _kin()
    c = Controller(k)
    rng = np.random.default_rng(3)
    for _ in range(15):
        T = k.fk(Q_HOME + rng.uniform(-0.5, 0.5, 6), "tcp")
        r = c.solve_ik(Q_HOME, T, "tcp")
        assert r.converged
        dp, dr = pose_error(k.fk(r.q, "tcp"), T)
        assert dp < 0.002 and np.degrees(dr) < 1.0
        assert k.within_limits(r.q)


def test_never_leaves_joint_limits():
    k = _kin()
    c = Controller(k)
    q0 = Q_HOME.copy()
    q0[2] = 3.0  # elbow near its +pi limit; target asks for more bend
    q_far = q0.copy()
    q_far[2] = 3.6
    T = k.fk(q_far, "tcp")
    r = c.solve_ik(q0, T, "tcp", max_steps=200)
    assert k.within_limits(r.q)
    assert r.q[2] <= k.upper[2]


def test_unreachable_target_not_converged():
    k = _kin()
    c = Controller(k)
    T = k.fk(Q_HOME, "tcp")
    T[:3, 3] = (2.0, 0.0, 0.3)  # 2 m away: beyond the UR5's 0.85 m reach
    r = c.solve_ik(Q_HOME, T, "tcp", max_steps=150)
    assert not r.converged and r.pos_err > 0.5
    with pytest.raises(RobotError, match="unreachable"):
        c.linear_path(Q_HOME, T, "tcp")


def test_linear_path_is_straight():
    k = _kin()
    c = Controller(k)
    T0 = k.fk(Q_HOME)
    T1 = T0.copy()
    T1[:3, 3] += (0.10, -0.08, -0.12)
    path = c.linear_path(Q_HOME, T1, "tool0", step_m=0.01)
    assert len(path) >= 17
    d = T1[:3, 3] - T0[:3, 3]
    for q in path:
        p = k.fk(q)[:3, 3] - T0[:3, 3]
        off_line = np.linalg.norm(p - d * (p @ d) / (d @ d))
        assert off_line < 0.001
    assert pose_error(k.fk(path[-1]), T1)[0] < 0.001
    steps = np.abs(np.diff(np.vstack([Q_HOME] + path), axis=0)).max()
    assert steps < 0.1


def test_interpolate_pose_endpoints():
    k = _kin()
    T0, T1 = k.fk(Q_HOME), k.fk(Q_HOME + 0.3)
    assert np.allclose(interpolate_pose(T0, T1, 0.0), T0) and np.allclose(interpolate_pose(T0, T1, 1.0), T1)


def test_trajectories_respect_speed_and_acceleration():
    from robot.motion.trajectory import JointTrajectory, joint_move

    tr = joint_move(np.zeros(6), np.array([1.0, 0.5, 0, 0, 0, -0.2]), speed=0.5, accel=1.0)
    assert tr.duration == pytest.approx(2.5)
    t = np.arange(0, tr.duration + 0.004, 0.002)
    q = tr.sample(t)
    v = np.diff(q, axis=0) / 0.002
    assert np.abs(v).max() <= 0.5 + 1e-9 and np.abs(np.diff(v, axis=0) / 0.002).max() <= 1.0 + 1e-6
    assert np.allclose(q[-1], [1.0, 0.5, 0, 0, 0, -0.2])
    # A 0.1 m path whose joints would need 2 rad/s at 0.5 m/s is slowed to the 1 rad/s joint limit.
    wp = np.linspace(0, 0.4, 11)[:, None] * np.ones((1, 6))
    slow = JointTrajectory(wp, 0.1, vmax=0.5, amax=5.0, joint_vmax=np.ones(6))
    v = np.diff(slow.sample(np.arange(0, slow.duration, 0.001)), axis=0) / 0.001
    assert np.abs(v).max() <= 1.0 + 1e-6


def test_the_joint_speed_cap_lowers_the_cruise_speed_not_the_acceleration():
    from robot.motion.trajectory import JointTrajectory

    # 0.4 rad over a 0.1 m line (4 rad/m), joints limited to 1 rad/s: the line cruises at 0.25 m/s and still
    # accelerates at 5 m/s^2 (20 rad/s^2): 0.1 / 0.25 + 0.25 / 5 = 0.45 s, however much faster it is asked to go.
    wp = np.linspace(0, 0.4, 11)[:, None] * np.ones((1, 6))
    for vmax in (0.5, 1.0, 3.0):
        tr = JointTrajectory(wp, 0.1, vmax=vmax, amax=5.0, joint_vmax=np.ones(6))
        assert tr.duration == pytest.approx(0.45)
        assert tr.vmax == pytest.approx(0.25) and tr.amax == pytest.approx(5.0)
    q = tr.sample(np.arange(0, tr.duration + 1e-4, 1e-4))[:, 0]
    v = np.diff(q) / 1e-4
    assert v.max() == pytest.approx(1.0, abs=1e-3)
    assert (np.diff(v) / 1e-4).max() == pytest.approx(20.0, rel=0.02)
    # Where the cap does not bind, nothing changes: 0.1 m at 0.1 m/s, 5 m/s^2 (0.4 rad/s at 4 rad/m).
    assert JointTrajectory(wp, 0.1, vmax=0.1, amax=5.0, joint_vmax=np.ones(6)).duration == pytest.approx(1.02)


def test_an_overlapped_trajectory_blends_a_line_into_a_joint_move_without_a_speed_step():
    from robot.motion.trajectory import JointTrajectory, OverlappedTrajectory, blend_start, joint_move

    # A 0.3 m line moving joint 0 by 0.3 rad (0.5 m/s, 1.2 m/s^2: 1.0167 s, braking from 0.6 s), then joint 1 by
    # 1 rad (1.05 rad/s, 1.4 rad/s^2: 1.7024 s). With 4 cm left the line is braking: the move starts at
    # 1.0167 - sqrt(2 * 0.04 / 1.2) = 0.7585 s and the whole ends at 2.4609 s, not 2.7191.
    line = JointTrajectory(np.vstack([np.zeros(6), [0.3, 0, 0, 0, 0, 0]]), 0.3, 0.5, 1.2)
    move = joint_move(line.q[-1], np.array([0.3, 1.0, 0, 0, 0, 0]), 1.05, 1.4)
    start = blend_start(line, move, 0.04)
    assert start == pytest.approx(0.7585, abs=1e-4)
    tr = OverlappedTrajectory(line, move, start)
    assert tr.duration == pytest.approx(2.4609, abs=1e-4)
    dt = 1e-3
    q = tr.sample(np.arange(0, tr.duration + dt, dt))
    np.testing.assert_allclose(q[0], 0.0)
    np.testing.assert_allclose(q[-1], [0.3, 1.0, 0, 0, 0, 0], atol=1e-9)
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    assert np.abs(v[:, 0]).max() <= 0.5 + 1e-6 and np.abs(v[:, 1]).max() <= 1.05 + 1e-6
    assert np.abs(a[:, 0]).max() <= 1.2 * 1.01 and np.abs(a[:, 1]).max() <= 1.4 * 1.01  # no step in speed
    q_start = tr.sample(start)
    assert q_start[0] == pytest.approx(0.26) and q_start[1] == pytest.approx(0.0)  # it starts 4 cm before the end
    # A blend longer than the line's braking starts the move only where the line brakes (0.6 s).
    assert blend_start(line, move, 0.2) == pytest.approx(0.6)
    with pytest.raises(RobotError):
        OverlappedTrajectory(line, joint_move(np.zeros(6), np.ones(6), 1.0, 1.0), 0.5)


def test_a_guarded_line_after_a_joint_move_starts_as_it_brakes_with_at_most_its_lead_unwatched():
    from robot.motion.trajectory import JointTrajectory, joint_move, lead_start, trapezoid_progress

    # A joint move of 1 rad (2 rad/s, 4 rad/s^2: 1.0 s, braking from 0.5 s), then a 10 cm line (0.15 m/s,
    # 1.2 m/s^2: its speed-up 0.125 s covers 9.4 mm). A 3 cm lead with the guard on 0.1 s after the joint move's end
    # allows the line to start 0.262 - 0.1 = 0.162 s before that end, but blend_start's rule (not longer before the
    # end than the line takes to reach its speed) starts it 0.125 s before: at 0.875 s.
    move = joint_move(np.zeros(6), np.array([1.0, 0, 0, 0, 0, 0]), 2.0, 4.0)
    line = JointTrajectory(np.vstack([move.q[-1], move.q[-1] + [0, 0.1, 0, 0, 0, 0]]), 0.1, 0.15, 1.2)
    assert lead_start(move, line, 0.03, 0.1) == pytest.approx(0.875)
    # A 1 cm lead binds: the line has covered 1 cm when the guard comes on (t_lead = 0.125 + 0.625 mm / 0.15 m/s).
    start = lead_start(move, line, 0.01, 0.1)
    assert start == pytest.approx(1.0 + 0.1 - (0.125 + 0.000625 / 0.15), abs=1e-9)
    covered = 0.1 * trapezoid_progress(np.array([1.1 - start]), 0.1, 0.15, 1.2)[0]
    assert covered == pytest.approx(0.01, abs=1e-6)
    # No lead at all with the guard on at the end: the line starts there (one stop-free motion, no blend).
    assert lead_start(move, line, 0.0) == pytest.approx(1.0)


def test_a_joint_move_led_by_wrist_3_runs_it_faster_and_keeps_the_others_at_their_limit():
    from robot.motion.trajectory import joint_path, leading_speeds

    q0 = np.zeros(6)
    # the pan 1.84 rad, wrist 3 3.12 rad (a carry turning a held object to the place's yaw): wrist 3 leads; the pan
    # at its 1.05 rad/s, 1.4 rad/s^2 allows the profile 1.05 * 3.12 / 1.84 = 1.780 rad/s (under wrist 3's 2.1) and
    # 1.4 * 3.12 / 1.84 = 2.374 rad/s^2 (under its 2.8)
    q1 = np.array([1.84, 0.3, 0, 0, 0, 3.12])
    v, a = leading_speeds(q0, [q1], 1.05, 1.4, 2.1, 2.8)
    assert (v, a) == (pytest.approx(1.05 * 3.12 / 1.84), pytest.approx(1.4 * 3.12 / 1.84))
    tr = joint_path(q0, [q1], v, a)
    dt = 1e-3
    vel = np.abs(np.diff(tr.sample(np.arange(0, tr.duration + dt, dt)), axis=0)) / dt
    assert vel[:, 0].max() == pytest.approx(1.05, rel=1e-2) and vel[:, 5].max() <= 2.1
    assert tr.duration < joint_path(q0, [q1], 1.05, 1.4).duration - 1.0  # 2.50 s, not 3.72 s
    # wrist 3 within 2.1 / 2.8 caps it where the pan's share is small; where an arm joint leads, nothing changes
    assert leading_speeds(q0, [np.array([0.2, 0, 0, 0, 0, 3.0])], 1.05, 1.4, 2.1, 2.8) == (2.1, 2.8)
    assert leading_speeds(q0, [np.array([1.8, 0, 0, 0, 0, 1.0])], 1.05, 1.4, 2.1, 2.8) == (1.05, 1.4)
