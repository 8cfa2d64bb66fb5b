"""Safety limits, SafeBackend (clamp speeds, refuse targets), DryRunBackend and the Ctrl-C stop."""
import json
import os
import signal

import numpy as np
import pytest

from robot.backends.base import CameraInfo, RobotBackend
from robot.errors import RobotError, SafetyError
from robot.motion.kinematics import UR5Kinematics
from robot.backends.safety import (DryRunBackend, SafeBackend, SafetyLimits, check_joint_path, check_joints, check_pose,
                          install_signal_handlers)

KIN = UR5Kinematics()
Q0 = np.array([np.pi, -1.2, 1.6, -1.97, -1.57, 0.0])  # tool0 at (0.61, 0.11, 0.25) m, in front


class Recorder(RobotBackend):
    """A backend that records every call and teleports to each target."""

    def __init__(self):
        self.q = Q0.copy()
        self.calls = []

    def joint_positions(self):
        return self.q.copy()

    def tcp_pose(self):
        return KIN.fk(self.q)

    def move_joints(self, q, speed=0.5, accel=1.0):
        self.calls.append(("move_joints", np.array(q), speed, accel))
        self.q = np.array(q, float)

    def move_linear(self, T, speed=0.1, accel=0.5):
        self.calls.append(("move_linear", np.array(T), speed, accel))

    def move_joints_path(self, qs, speed=0.5, accel=1.0, blend_m=0.02):
        self.calls.append(("move_joints_path", [np.array(q) for q in qs], speed, accel, blend_m))
        self.q = np.array(qs[-1], float)

    def servo_joints(self, q, dt):
        self.calls.append(("servo_joints", np.array(q), dt))
        self.q = np.array(q, float)

    def servo_stop(self):
        self.calls.append(("servo_stop",))

    def gripper_open(self):
        self.calls.append(("gripper_open",))

    def gripper_close(self):
        self.calls.append(("gripper_close",))

    def gripper_grasped(self):
        return True

    def camera_frame(self):
        return np.zeros((48, 64, 3), np.uint8)

    def camera_info(self):
        return CameraInfo(64, 48, np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), np.zeros(5))

    def time(self):
        return 0.0

    def stop(self):
        self.calls.append(("stop",))


def limits(**kw):
    d = dict(workspace_min=[-0.8, -0.8, 0.0], workspace_max=[0.8, 0.8, 1.0], joint_min=[-6.3] * 6,
             joint_max=[6.3] * 6, margin=0.01)
    d.update(kw)
    return SafetyLimits(**d)


def pose_at(x, y, z):
    T = np.diag([1.0, -1.0, -1.0, 1.0])  # tool z pointing down
    T[:3, 3] = [x, y, z]
    return T


def test_check_pose_box_margin_and_tool_tip():
    lim = limits()
    check_pose(pose_at(0.5, 0.0, 0.02), lim)
    with pytest.raises(SafetyError, match="tool0 .* outside the workspace box on z"):
        check_pose(pose_at(0.5, 0.0, 0.005), lim)  # inside the raw box, not inside the margin
    with pytest.raises(SafetyError, match="on y"):
        check_pose(pose_at(0.5, 0.795, 0.3), lim)
    T_tcp = np.eye(4)
    T_tcp[2, 3] = 0.15  # a 15 cm suction tool pointing down
    lim = limits(T_tool0_tcp=T_tcp)
    check_pose(pose_at(0.5, 0.0, 0.2), lim)
    with pytest.raises(SafetyError, match="tcp at \\(0.500, 0.000, 0.000\\)"):
        check_pose(pose_at(0.5, 0.0, 0.15), lim)


def test_check_pose_rejects_non_rigid_matrices():
    with pytest.raises(SafetyError, match="4x4"):
        check_pose(np.eye(3), limits())
    T = pose_at(0.5, 0, 0.3)
    T[:3, :3] *= 1.1
    with pytest.raises(SafetyError, match="not a rigid transform"):
        check_pose(T, limits())


def test_check_joints():
    lim = limits(joint_min=[-1] * 6, joint_max=[1] * 6)
    assert check_joints([0.5] * 6, lim).shape == (6,)
    with pytest.raises(SafetyError, match="joint 2 target 1.500"):
        check_joints([0, 0, 1.5, 0, 0, 0], lim)
    with pytest.raises(SafetyError, match="6 finite"):
        check_joints([0, 0, np.nan, 0, 0, 0], lim)


def test_joint_path_through_the_table_is_refused_although_both_ends_are_above_it():
    lim = limits(workspace_min=[-1.2, -1.2, 0.0], workspace_max=[1.2, 1.2, 1.0])
    q_a = np.array([-0.5, -1.1, -1.5, 0.3, 1.7, -1.9])   # tool0 at z 0.79 m
    q_b = np.array([-0.5, 1.8, 2.3, 0.3, 1.7, -1.9])     # tool0 at z 0.10 m, midway it is at z -0.44 m
    check_pose(KIN.fk(q_a), lim)
    check_pose(KIN.fk(q_b), lim)
    with pytest.raises(SafetyError, match="on z .* of the joint move"):
        check_joint_path(q_a, q_b, lim, KIN.fk)
    check_joint_path(q_a, q_a + 0.05, lim, KIN.fk)
    be = SafeBackend(Recorder(), lim, fk=KIN.fk)
    be.inner.q = q_a
    with pytest.raises(SafetyError):
        be.move_joints(q_b)
    assert be.inner.calls == []


def test_a_joint_path_is_checked_leg_by_leg_then_sent_as_one_motion():
    """SafeBackend.move_joints_path: a leg through the table or a waypoint out of the joint limits refuses the whole
    path before anything moves; a good one goes to the backend as one chained move, speeds clamped."""
    lim = limits(workspace_min=[-1.2, -1.2, 0.0], workspace_max=[1.2, 1.2, 1.0])
    q_a = np.array([-0.5, -1.1, -1.5, 0.3, 1.7, -1.9])
    q_b = np.array([-0.5, 1.8, 2.3, 0.3, 1.7, -1.9])  # reached from q_a only through the table
    be = SafeBackend(Recorder(), lim, fk=KIN.fk)
    be.inner.q = q_a
    with pytest.raises(SafetyError, match="on z .* of the joint move"):
        be.move_joints_path([q_a + 0.05, q_b])
    with pytest.raises(SafetyError):
        be.move_joints_path([q_a + 0.05, [0, 0, 7.0, 0, 0, 0]])
    assert be.inner.calls == []
    be.move_joints_path([q_a + 0.05, q_a + 0.1], speed=3.0, accel=0.5, blend_m=0.03)
    (name, qs, speed, accel, blend), = be.inner.calls
    assert name == "move_joints_path" and len(qs) == 2 and np.allclose(qs[-1], q_a + 0.1)
    assert (speed, accel, blend) == (lim.max_joint_speed, 0.5, 0.03)


def test_limits_yaml_round_trip_and_errors(tmp_path):
    from anyokp.fileio import atomic_write_yaml

    lim = limits(max_tcp_speed=0.1, T_tool0_tcp=pose_at(0, 0, 0.1))
    p = atomic_write_yaml(tmp_path / "limits.yaml", lim.to_dict())
    back = SafetyLimits.from_yaml(p)
    assert back.max_tcp_speed == 0.1 and np.allclose(back.T_tool0_tcp, lim.T_tool0_tcp)
    assert np.allclose(back.workspace_min, lim.workspace_min)
    atomic_write_yaml(tmp_path / "typo.yaml", {"workspace_min": [0, 0, 0], "workspace_max": [1, 1, 1],
                                               "max_tcp_sped": 1.0})
    with pytest.raises(SafetyError, match="unknown key.*max_tcp_sped"):
        SafetyLimits.from_yaml(tmp_path / "typo.yaml")
    atomic_write_yaml(tmp_path / "nobox.yaml", {"max_tcp_speed": 0.1})
    with pytest.raises(SafetyError, match="workspace_min"):
        SafetyLimits.from_yaml(tmp_path / "nobox.yaml")
    with pytest.raises(SafetyError, match="not found"):
        SafetyLimits.from_yaml(tmp_path / "missing.yaml")
    with pytest.raises(SafetyError, match="positive"):
        limits(max_joint_speed=-1.0)
    with pytest.raises(SafetyError, match="twice the margin"):
        limits(workspace_min=[0, 0, 0], workspace_max=[0.01, 1, 1])


def test_safe_backend_refuses_and_sends_nothing():
    inner = Recorder()
    be = SafeBackend(inner, limits(), fk=KIN.fk)
    with pytest.raises(SafetyError):
        be.move_linear(pose_at(0.5, 0, -0.1))
    with pytest.raises(SafetyError):
        be.move_joints([0, 0, 7.0, 0, 0, 0])
    with pytest.raises(SafetyError, match="dt"):
        be.servo_joints(Q0, 0.5)
    assert inner.calls == []


def test_safe_backend_clamps_speeds():
    inner = Recorder()
    lim = limits()
    be = SafeBackend(inner, lim)
    be.move_joints(Q0 + 0.1, speed=3.0, accel=5.0)
    be.move_linear(pose_at(0.5, 0, 0.3), speed=1.0, accel=0.2)
    assert inner.calls[0][2:] == (lim.max_joint_speed, lim.max_joint_accel)
    assert inner.calls[1][2:] == (lim.max_tcp_speed, 0.2)
    with pytest.raises(SafetyError, match="positive"):
        be.move_joints(Q0, speed=0.0)


def test_safe_servo_shortens_steps_to_the_joint_and_tcp_speed_limits():
    inner = Recorder()
    lim = limits(max_joint_speed=0.5, max_tcp_speed=0.05)
    be = SafeBackend(inner, lim)
    be.servo_joints(Q0 + np.array([0.1, 0, 0, 0, 0, 0]), 0.01)  # asks for 10 rad/s
    q1 = inner.calls[-1][1]
    assert np.allclose(q1 - Q0, [0.005, 0, 0, 0, 0, 0])
    be = SafeBackend(inner, lim, fk=KIN.fk)
    q_prev = inner.q.copy()
    be.servo_joints(q_prev + np.array([0, 0.004, 0, 0, 0, 0]), 0.01)  # 0.4 rad/s on the shoulder: >5 cm/s at the TCP
    q2 = inner.calls[-1][1]
    step = np.linalg.norm(KIN.fk(q2)[:3, 3] - KIN.fk(q_prev)[:3, 3])
    assert step == pytest.approx(0.05 * 0.01, rel=0.05)
    be.servo_stop()
    assert inner.calls[-1] == ("servo_stop",)


def test_dry_run_simulates_state_records_and_prints():
    lines = []
    be = DryRunBackend(fk=KIN.fk, q0=Q0, printer=lines.append)
    q = Q0 + 0.2
    be.move_joints(q, 0.3, 0.6)
    assert np.allclose(be.joint_positions(), q) and np.allclose(be.tcp_pose(), KIN.fk(q))
    T = pose_at(0.4, 0.1, 0.3)
    be.move_linear(T, 0.05, 0.2)
    assert np.allclose(be.tcp_pose(), T)
    for k in range(3):
        be.servo_joints(q + 0.01 * k, 0.01)
    be.servo_stop()
    be.gripper_close()
    assert be.gripper_grasped()
    assert [c.kind for c in be.commands] == ["move_joints", "move_linear"] + ["servo_joints"] * 3 + [
        "servo_stop", "gripper_close"]
    assert lines[0].startswith("DRY RUN move_joints") and "speed=0.300 rad/s accel=0.600 rad/s^2" in lines[0]
    assert "xyz=[0.4, 0.1, 0.3]" in lines[1]
    assert sum("servo_joints" in ln for ln in lines) == 1 and "3 steps" in lines[3]
    assert be.time() > 0
    with pytest.raises(RobotError, match="--camera"):
        be.camera_frame()


def test_dry_run_over_a_real_backend_reads_its_state_and_never_moves_it():
    inner = Recorder()
    be = SafeBackend(DryRunBackend(inner, printer=None), limits(), fk=KIN.fk)
    be.move_joints(Q0 + 0.05)
    be.gripper_close()
    assert np.allclose(be.joint_positions(), Q0) and inner.calls == []
    assert be.camera_frame().shape == (48, 64, 3)
    be.stop()
    assert inner.calls == [("stop",)]


def test_dry_run_can_follow_its_commands_from_the_real_start_state():
    inner = Recorder()
    be = DryRunBackend(inner, fk=KIN.fk, printer=None, simulate_motion=True)
    assert np.allclose(be.joint_positions(), Q0)
    be.move_joints(Q0 + 0.1, speed=0.5)
    assert np.allclose(be.joint_positions(), Q0 + 0.1) and np.allclose(be.tcp_pose(), KIN.fk(Q0 + 0.1))
    assert be.time() == pytest.approx(0.2) and inner.calls == [] and np.allclose(inner.q, Q0)
    assert be.camera_frame().shape == (48, 64, 3)


def test_sigint_stops_the_robot_then_interrupts_and_restores_the_handler():
    inner = Recorder()
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        with install_signal_handlers(inner):
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # the handler runs between bytecodes
                pass
    assert inner.calls[0] == ("stop",)
    assert signal.getsignal(signal.SIGINT) is before


def test_sigterm_exits_and_exceptions_stop_too():
    inner = Recorder()
    with pytest.raises(SystemExit) as e:
        with install_signal_handlers(inner):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):
                pass
    assert e.value.code == 128 + signal.SIGTERM and inner.calls[0] == ("stop",)
    inner.calls.clear()
    with pytest.raises(ValueError):
        with install_signal_handlers(inner):
            raise ValueError("boom")
    assert inner.calls == [("stop",)]


def test_cli_template_then_check(tmp_path, capsys):
    from robot.backends.safety import main

    p = tmp_path / "limits.yaml"
    assert main(["template", str(p)]) == 0
    assert json.loads(capsys.readouterr().out) == {"wrote": str(p)}
    assert main(["check", str(p)]) == 0
    cap = capsys.readouterr()
    assert "usable TCP box [-0.84, -0.84, 0.01]" in cap.err  # people read stderr, programs stdout
    assert json.loads(cap.out)["usable_box_min"] == [-0.84, -0.84, 0.01]
    assert main(["template", str(p)]) == 2  # never overwrites
    assert "already exists" in capsys.readouterr().err
    assert SafetyLimits.from_yaml(p).max_tcp_speed == SafetyLimits.default_ur5().max_tcp_speed


def test_the_guarded_line_passes_the_same_checks_and_a_dry_run_records_it():
    inner = Recorder()
    be = SafeBackend(inner, limits(), fk=KIN.fk)
    with pytest.raises(SafetyError):
        be.move_linear_guarded(pose_at(0.5, 0, -0.1))  # under the workspace box: refused, nothing sent
    assert inner.calls == []
    T = pose_at(0.5, 0, 0.3)
    assert not be.move_linear_guarded(T, speed=1.0, accel=0.2)  # the recorder moves nowhere: it did not arrive
    assert inner.calls[-1][0] == "move_linear" and inner.calls[-1][2] == limits().max_tcp_speed
    dry = DryRunBackend(fk=KIN.fk, q0=Q0, printer=lambda s: None)
    assert dry.move_linear_guarded(T, 0.05, 0.2)
    assert [c.kind for c in dry.commands] == ["move_linear"] and np.allclose(dry.tcp_pose(), T)
