"""The grasp's descent stops where the arm meets something: on the target (the suction holds) it grasps and lifts;
on anything else, once a bounded push gets no further, it backs off to the pre-grasp pose with nothing lifted and says the way was blocked (a fake arm
whose guarded line stops at a given height, Pinocchio FK)."""
from types import SimpleNamespace

import numpy as np
import pytest

from fakes.kinematic_arm import KinematicArm
from robot.motion.controller import Controller
from robot.motion.kinematics import URKinematics
from robot.tasks.pbvs import PBVSConfig, PBVSPicker


class StopArm(KinematicArm):
    """Joint moves jump; linear moves solve IK; a guarded line stops where the TCP would pass below `stop_z`."""

    def __init__(self, kin, ctrl, q, stop_z=None, holds=False, blocked_near=None):
        self.kin, self.ctrl, self.q = kin, ctrl, np.array(q, float)
        self.stop_z, self.holds, self.suction = stop_z, holds, False
        self.blocked_near = blocked_near  # (x, y): only descents ending within 2 cm of it are stopped
        self.stopped = False
        self.log = []  # (kind, TCP z after the move)

    def _go(self, T_tool0):
        res = self.ctrl.solve_ik(self.q, T_tool0, "tool0", max_steps=600)
        assert res.converged
        self.q = res.q

    def move_joints(self, q, speed=0.5, accel=1.0):
        self.q = np.array(q, float)
        self.log.append(("joint", self.kin.fk(self.q, "tcp")[2, 3]))

    def move_linear(self, T, speed=0.1, accel=0.5):
        self._go(T)
        self.log.append(("linear", self.kin.fk(self.q, "tcp")[2, 3]))

    def move_linear_guarded(self, T, speed=0.05, accel=0.5, stop_lag_m=0.01):
        T = np.asarray(T, float)
        tcp_offset = self.kin.frame_offset("tcp")
        z_goal = (T @ tcp_offset)[2, 3]
        xy_goal = (T @ tcp_offset)[:2, 3]
        stopped = self.stop_z is not None and z_goal < self.stop_z and (
            self.blocked_near is None or np.linalg.norm(xy_goal - np.asarray(self.blocked_near)) < 0.02)
        if stopped:
            T = T.copy()
            T[2, 3] += self.stop_z - z_goal
        self._go(T)
        self.log.append(("guarded", self.kin.fk(self.q, "tcp")[2, 3]))
        self.stopped = stopped
        return not stopped

    def gripper_open(self): self.suction = False
    def gripper_close(self): self.suction = True
    def gripper_grasped(self):  # with blocked_near, the pad holds only where it got down to the object
        return self.suction and self.holds and not (self.blocked_near is not None and self.stopped)
    def camera_frame(self): return np.zeros((480, 640, 3), np.uint8)
    def camera_info(self): ...


@pytest.fixture(scope="module")
def kin_ctrl():
    T_tcp = np.eye(4)
    T_tcp[2, 3] = 0.12
    kin = URKinematics(T_tool0_tcp=T_tcp)
    return kin, Controller(kin)


def card(alternatives_x=()):
    grasp = np.diag([1.0, -1.0, -1.0, 1.0])  # TCP z into the object: down
    grasp[2, 3] = 0.04
    alts = []
    for x in alternatives_x:
        a = grasp.copy()
        a[0, 3] = x
        alts.append(a)
    return SimpleNamespace(size=np.array([0.2, 0.07, 0.05]), grasp_pose=grasp, grasp_alternatives=alts)


def object_at(x, y):
    T = np.eye(4)
    T[:3, 3] = [x, y, 0.0]
    return T


@pytest.mark.parametrize("stop_z, holds, ok", [(None, True, True),  # free way down: grasp and lift
                                                (0.055, True, True),  # the target's top 1.5 cm higher than thought
                                                (0.065, True, True),  # 2.9 cm short, but the suction holds there
                                                (0.085, False, False)])  # the arm rests on something 4.5 cm up
def test_the_descent_grasps_on_the_target_and_backs_off_elsewhere(kin_ctrl, stop_z, holds, ok):
    kin, ctrl = kin_ctrl
    arm = StopArm(kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]), stop_z=stop_z, holds=holds)
    cfg = PBVSConfig(free_yaw=False)
    picker = PBVSPicker(arm, ctrl, card(), cfg, log=lambda s: None)
    held, lifted, reason = picker.grasp_and_lift(object_at(0.45, 0.1))
    kinds = [k for k, _ in arm.log]
    assert held is ok
    if ok:
        assert kinds[-1] == "linear" and lifted > 0.1 and reason == ""
        return
    assert "blocked 4.9 cm short of the grasp" in reason and lifted == 0.0  # press pose 0.036 m, stopped at 0.085
    assert kinds[-3:] == ["guarded", "guarded", "linear"]  # stopped, a bounded push stopped too, straight back up
    assert arm.log[-1][1] == pytest.approx(0.04 + cfg.pregrasp_m, abs=2e-3)  # at the pre-grasp pose again
    assert not arm.suction  # the suction let go before backing off


def test_a_blocked_descent_tries_the_cards_alternatives_farthest_from_the_base_first(kin_ctrl):
    """Blocked over the grasp (x 0.45), the pick backs off and goes down at the card's alternative farthest from the
    base (x 0.51, before 0.41), without the bounded push, and grasps there."""
    kin, ctrl = kin_ctrl
    arm = StopArm(kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]), stop_z=0.085, holds=True,
                  blocked_near=(0.45, 0.1))
    logs = []
    picker = PBVSPicker(arm, ctrl, card(alternatives_x=(-0.04, 0.06)), PBVSConfig(free_yaw=False), log=logs.append)
    held, lifted, reason = picker.grasp_and_lift(object_at(0.45, 0.1))
    assert held and lifted > 0.1 and reason == ""
    kinds = [k for k, _ in arm.log]
    assert kinds.count("guarded") == 4  # stopped, pushed once, then the alternative's descent (fast, then slow)
    assert any("alternative 1 of 2, 6.0 cm" in m for m in logs)
    np.testing.assert_allclose(kin.fk(arm.q, "tcp")[:2, 3], [0.51, 0.1], atol=2e-3)


def test_when_every_grasp_is_blocked_the_pick_backs_off_with_the_reason(kin_ctrl):
    kin, ctrl = kin_ctrl
    arm = StopArm(kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]), stop_z=0.085, holds=False)
    picker = PBVSPicker(arm, ctrl, card(alternatives_x=(0.06,)), PBVSConfig(free_yaw=False), log=lambda s: None)
    held, lifted, reason = picker.grasp_and_lift(object_at(0.45, 0.1))
    assert not held and lifted == 0.0 and "blocked 4.9 cm short" in reason
    kinds = [k for k, _ in arm.log]
    assert kinds.count("guarded") == 3 and kinds[-1] == "linear"  # one push in all; back at the pre-grasp height
    assert not arm.suction


class LagStopArm(StopArm):
    """The first guarded descent that goes below stop_z stops 1 cm above the press pose with nothing touched (the
    sim's servos lagging past the stop threshold on a tilted approach); later ones get down."""

    def move_linear_guarded(self, T, speed=0.05, accel=0.5, stop_lag_m=0.01):
        reached = super().move_linear_guarded(T, speed, accel, stop_lag_m)
        if not reached:
            self.stop_z = None
        return reached


def test_a_descent_stopped_a_little_short_with_nothing_held_goes_on_once(kin_ctrl):
    kin, ctrl = kin_ctrl
    arm = LagStopArm(kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]), stop_z=0.046, holds=True,
                     blocked_near=(0.45, 0.1))
    logs = []
    picker = PBVSPicker(arm, ctrl, card(), PBVSConfig(free_yaw=False), log=logs.append)
    held, lifted, reason = picker.grasp_and_lift(object_at(0.45, 0.1))
    assert held and lifted > 0.1 and reason == ""
    assert [k for k, _ in arm.log].count("guarded") == 3  # fast to the slow zone, slow (stopped short), once more
    assert any("stopped 1.0 cm short of the grasp with nothing held: going on with a bounded push" in m for m in logs)


@pytest.mark.parametrize("stop_z", [None, 0.20, 0.085])
def test_the_pre_grasp_move_goes_on_into_the_guarded_approach_and_a_stop_above_the_pre_grasp_is_a_blocked_way(
        kin_ctrl, stop_z):
    """With a clearance height (25 cm) over a pre-grasp under it (16 cm), the joint move goes to straight above the
    pre-grasp at the clearance height and on into one guarded line down to the slow zone (no stop at the
    pre-grasp); stopped above the pre-grasp (20 cm: something tall stands there) the arm goes back up and the grasp
    is blocked there; stopped under it (8.5 cm) it is the approach meeting something: the bounded push, then back
    off, as before."""
    kin, ctrl = kin_ctrl
    arm = StopArm(kin, ctrl, np.array([np.pi, -1.6, 1.6, -1.57, -1.57, 0.0]), stop_z=stop_z, holds=stop_z is None)
    cfg = PBVSConfig(free_yaw=False, clear_z=0.25)
    picker = PBVSPicker(arm, ctrl, card(), cfg, log=lambda s: None)
    assert picker.lowest(arm.q) >= cfg.clear_z
    held, lifted, reason = picker.grasp_and_lift(object_at(0.45, 0.1))
    kinds = [k for k, _ in arm.log]
    assert kinds[0] == "joint" and arm.log[0][1] >= cfg.clear_z - 1e-3  # over the pre-grasp, up at the clearance
    if stop_z is None:
        assert held and lifted > 0.1 and reason == ""
        assert kinds[:3] == ["joint", "guarded", "guarded"]  # one line down to the slow zone, then the slow part
        assert arm.log[1][1] == pytest.approx(0.04 + cfg.slow_zone_m, abs=2e-3)
        return
    assert not held and lifted == 0.0
    if stop_z == 0.20:
        assert "the pre-grasp pose: the way down to it is blocked" in reason
        assert kinds == ["joint", "guarded", "linear"] and arm.log[-1][1] >= cfg.clear_z - 1e-3  # back up
    else:
        assert "blocked 4.9 cm short of the grasp" in reason
        assert kinds == ["joint", "guarded", "guarded", "linear"]  # the bounded push, then back to the pre-grasp
        assert arm.log[-1][1] == pytest.approx(0.04 + cfg.pregrasp_m, abs=2e-3)
