"""RTDEBackend against a recording fake of ur-rtde: call order, limits, servo pacing, faults and stopping."""
import inspect
import re

import numpy as np
import pytest
from fakes.ur_rtde import IO_WRITES, FakeControl, FakeIO, FakeReceive, FakeUR

from robot.backends.rtde import RTDEBackend, RTDEConfig, SuctionIO, open_rtde_backend, pose_to_ur, ur_to_pose
from robot.errors import RobotError, SafetyError
from robot.motion.kinematics import UR5Kinematics
from robot.backends.safety import SafetyLimits

KIN = UR5Kinematics()
Q0 = np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0])


class FakeClock:
    """Time that only moves when the backend sleeps."""

    def __init__(self):
        self.t = 100.0
        self.sleeps = []

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.sleeps.append(s)
        self.t += s


def make(robot=None, clock=None, **cfg):
    robot = robot or FakeUR(q0=Q0, fk=KIN.fk)
    clock = clock or FakeClock()
    config = RTDEConfig(robot_ip="192.168.1.10", **cfg)
    be = RTDEBackend(config, interfaces=robot.interfaces(), fk=KIN.fk, sleep=clock.sleep, clock=clock)
    return be, robot, clock


def test_fake_matches_the_real_ur_rtde_method_names_and_arity():
    import rtde_control
    import rtde_io
    import rtde_receive

    for fake, real in ((FakeControl, rtde_control.RTDEControlInterface),
                       (FakeReceive, rtde_receive.RTDEReceiveInterface), (FakeIO, rtde_io.RTDEIOInterface)):
        for name, fn in inspect.getmembers(fake, inspect.isfunction):
            if name.startswith("_"):
                continue
            assert hasattr(real, name), f"{real.__name__} has no {name}"
            sigs = re.findall(rf"{name}\(self: [^,)]+(.*?)\) ->", getattr(real, name).__doc__)
            counts = [len([p for p in s.split(", ") if p]) for s in sigs]
            n = len(inspect.signature(fn).parameters) - 1
            assert n in counts, f"{name}: fake takes {n} arguments, ur-rtde {counts}"


def test_pose_conversion_round_trips_including_half_turns():
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = KIN.fk(rng.uniform(-3, 3, 6))
        assert np.allclose(ur_to_pose(pose_to_ur(T)), T, atol=1e-9)
    T = np.diag([1.0, -1.0, -1.0, 1.0])  # pi about x
    assert np.allclose(ur_to_pose(pose_to_ur(T)), T, atol=1e-9)
    assert np.allclose(pose_to_ur(T)[3:], [np.pi, 0, 0], atol=1e-9)


def test_connect_sets_the_tcp_and_tcp_pose_is_tool0():
    T_tcp = np.eye(4)
    T_tcp[2, 3] = 0.12
    be, robot, _ = make(T_tool0_tcp=T_tcp)
    assert robot.names()[:4] == ["__init__", "__init__", "__init__", "setTcp"]
    assert [i for i, n, _ in robot.calls[:3]] == ["receive", "control", "io"]
    assert np.allclose(robot.args_of("setTcp")[0][0], [0, 0, 0.12, 0, 0, 0])
    assert np.allclose(be.tcp_pose(), KIN.fk(Q0), atol=1e-9)
    assert np.allclose(be.joint_positions(), Q0)


def test_move_joints_is_async_watched_and_reaches_the_target():
    be, robot, _ = make()
    q = Q0 + 0.1
    be.move_joints(q, speed=0.4, accel=0.8)
    (args,) = robot.args_of("moveJ")
    assert np.allclose(args[0], q) and args[1:] == (0.4, 0.8, True)
    assert np.allclose(be.joint_positions(), q)
    assert "stopScript" not in robot.names()


def test_move_linear_sends_the_tcp_pose_for_a_tool0_target():
    T_tcp = np.eye(4)
    T_tcp[2, 3] = 0.1
    be, robot, _ = make(T_tool0_tcp=T_tcp)
    T = KIN.fk(Q0)
    T[2, 3] -= 0.05
    be.move_linear(T, speed=0.05, accel=0.3)
    (args,) = robot.args_of("moveL")
    assert np.allclose(ur_to_pose(args[0]), T @ T_tcp, atol=1e-9) and args[1:] == (0.05, 0.3, True)
    assert np.allclose(be.tcp_pose(), T, atol=1e-9)


@pytest.mark.parametrize("fault,word", [("protective_stop", "protective"), ("estop", "emergency"),
                                        ("disconnect", "lost the connection")])
def test_fault_mid_move_raises_and_stops(fault, word):
    be, robot, _ = make()
    robot.fault_at_poll = (2, fault)
    with pytest.raises(RobotError, match=word):
        be.move_joints(Q0 + 0.2)
    names = robot.names()
    i = names.index("moveJ")
    if fault != "disconnect":
        assert names[i + 1:] == ["stopJ", "stopScript"]
    else:
        assert names[i + 1:][:1] == ["stopJ"]  # best effort on a dead link, and no reconnect mid-move
        assert "reconnect" not in names
    be.close()
    assert robot.names()[-3:] == ["disconnect"] * 3
    assert robot.names().count("stopScript") == 1


def test_guarded_move_linear_stops_on_a_tool_contact_and_holds_there():
    robot = FakeUR(q0=Q0, fk=KIN.fk, move_polls=40)
    robot.contact_after_polls = 20  # after the 0.1 s grace (10 polls of 10 ms)
    be, robot, _ = make(robot)
    T = KIN.fk(Q0)
    T[2, 3] -= 0.05
    assert not be.move_linear_guarded(T, 0.05, 0.3)
    names = robot.names()
    assert names[names.index("moveL"):].count("toolContact") >= 10 and "stopL" in names
    assert "stopScript" not in names  # a contact is a stop, not a fault: the script keeps running
    assert np.allclose(be.tcp_pose(), KIN.fk(Q0))  # held where it touched (the fake had not moved yet)
    robot.contact_after_polls = None
    assert be.move_linear_guarded(T, 0.05, 0.3)  # no contact: it arrives, like move_linear
    assert np.allclose(be.tcp_pose(), T, atol=1e-9)
    robot.contact_after_polls = 0
    robot.move_polls = 3
    assert be.move_linear_guarded(KIN.fk(Q0), 0.05, 0.3)  # a contact within the grace time is the start's jolt


def test_guarded_move_that_ends_short_rests_on_something_and_is_no_error():
    be, robot, _ = make()
    robot.stall_moves = True  # the move ends where it is: 5 cm short, no toolContact
    T = KIN.fk(Q0)
    T[2, 3] -= 0.05
    assert not be.move_linear_guarded(T, 0.05, 0.3, stop_lag_m=0.01)
    assert "stopScript" not in robot.names()  # a guarded move may end short: the caller measures how far
    assert be.move_linear_guarded(KIN.fk(Q0), 0.05, 0.3)  # within stop_lag_m of its target: arrived, as in the sim
    T[2, 3] = KIN.fk(Q0)[2, 3] - 0.006
    assert be.move_linear_guarded(T, 0.05, 0.3, stop_lag_m=0.01)  # 6 mm short with a 10 mm lag: the sim's arrival
    with pytest.raises(RobotError, match="away from its target"):
        be.move_linear(T, 0.05, 0.3)  # an unguarded move must arrive within position_tolerance


def test_move_short_of_target_raises():
    be, robot, _ = make()
    robot.stall_moves = True
    with pytest.raises(RobotError, match="away from its target"):
        be.move_joints(Q0 + 0.2)
    assert robot.names()[-1] == "stopScript"


def test_commands_refused_while_protective_stopped_send_nothing():
    be, robot, _ = make()
    robot.inject("protective_stop")
    with pytest.raises(RobotError, match="protective-stopped"):
        be.move_joints(Q0 + 0.1)
    with pytest.raises(RobotError, match="protective-stopped"):
        be.servo_joints(Q0, 0.002)
    assert robot.motion_calls() == []


def test_reconnects_before_a_command_when_the_link_comes_back():
    be, robot, clock = make(reconnect_attempts=2, reconnect_delay_s=0.25)
    robot.connected = False

    original = FakeReceive.reconnect

    def comes_back(self):
        self.robot.connected = True
        return original(self)

    FakeReceive.reconnect = comes_back
    try:
        be.move_joints(Q0 + 0.05)
    finally:
        FakeReceive.reconnect = original
    assert "reconnect" in robot.names() and robot.names().count("moveJ") == 1
    assert clock.sleeps[0] == 0.25


def test_lost_link_that_stays_lost_raises_after_the_attempts():
    be, robot, clock = make(reconnect_attempts=3, reconnect_delay_s=0.1)
    robot.connected = False
    with pytest.raises(RobotError, match="lost the connection"):
        be.move_linear(KIN.fk(Q0))
    assert robot.names().count("reconnect") == 3 * 3 and robot.motion_calls() == []


@pytest.mark.parametrize("frequency,step_time,dt", [(None, 0.002, 0.002), (None, 0.008, 0.008), (125, 0.002, 0.008)])
def test_servo_uses_the_configured_lookahead_gain_and_rtde_period(frequency, step_time, dt):
    robot = FakeUR(q0=Q0, fk=KIN.fk)
    robot.step_time = step_time
    be, robot, clock = make(robot, servo_lookahead_time=0.05, servo_gain=600, frequency=frequency)
    assert robot.calls[1][2][1] == (-1.0 if frequency is None else frequency)  # control interface's frequency
    for k in range(5):
        be.servo_joints(Q0 + 0.001 * k, dt)
    servo = robot.args_of("servoJ")
    assert len(servo) == 5 and all(a[1:] == (0.0, 0.0, dt, 0.05, 600) for a in servo)
    names = [n for n in robot.names() if n in ("initPeriod", "servoJ", "waitPeriod")]
    assert names == ["initPeriod", "servoJ", "waitPeriod"] * 5
    be.servo_stop()
    assert robot.names()[-1] == "servoStop"
    be.servo_stop()  # idempotent
    assert robot.names().count("servoStop") == 1


def test_servo_with_a_longer_dt_is_paced_to_a_drift_free_deadline():
    be, robot, clock = make()
    t0 = clock.t
    for _ in range(10):
        be.servo_joints(Q0, 0.01)
        clock.t += 0.004  # the caller's own work between steps
    assert clock.t - 0.004 == pytest.approx(t0 + 0.1, abs=1e-9)
    assert "waitPeriod" not in robot.names()


def test_protective_stop_during_servo_raises_and_stops_the_script():
    be, robot, _ = make()
    be.servo_joints(Q0, 0.002)
    robot.inject("protective_stop")
    with pytest.raises(RobotError, match="protective-stopped"):
        be.servo_joints(Q0 + 0.001, 0.002)
    assert robot.names().count("servoJ") == 1 and robot.names()[-2:] == ["servoStop", "stopScript"]


def test_move_after_servo_leaves_servo_mode_first():
    be, robot, _ = make()
    be.servo_joints(Q0, 0.002)
    be.move_joints(Q0 + 0.1)
    names = robot.names()
    assert names.index("servoStop") < names.index("moveJ")


def test_stop_and_close_are_idempotent_and_stop_the_script():
    be, robot, _ = make()
    be.servo_joints(Q0, 0.002)
    be.stop()
    be.stop()
    assert robot.names()[-2:] == ["servoStop", "stopScript"]
    be.close()
    be.close()
    assert robot.names().count("stopScript") == 1 and robot.names().count("disconnect") == 3
    with pytest.raises(RobotError, match="closed"):
        be.move_joints(Q0)


def test_next_command_after_stop_reuploads_the_script():
    be, robot, _ = make()
    be.stop()
    be.move_joints(Q0 + 0.1)
    names = robot.names()
    assert names.index("stopScript") < names.index("reuploadScript") < names.index("moveJ")


def test_suction_on_configured_pins_and_vacuum_sensing():
    g = SuctionIO(output=1, output_kind="tool", vacuum_input=16, blowoff_output=0)
    be, robot, clock = make(gripper=g)
    robot.vacuum_follows = (("tool", 1), 16)
    be.gripper_close()
    assert robot.args_of("setToolDigitalOut") == [(1, True)] and be.gripper_grasped()
    be.gripper_open()
    assert robot.args_of("setToolDigitalOut")[1:] == [(1, False), (0, True), (0, False)]
    assert not be.gripper_grasped()


def test_grasp_waits_for_vacuum_up_to_the_timeout():
    g = SuctionIO(output=0, vacuum_input=2, grasp_timeout_s=0.5)
    be, robot, clock = make(gripper=g, poll_s=0.01)
    t0 = clock.t
    be.gripper_close()  # no vacuum ever comes
    assert clock.t - t0 == pytest.approx(0.5, abs=0.02) and not be.gripper_grasped()


def test_active_low_output_and_missing_sensor():
    be, robot, _ = make(gripper=SuctionIO(output=5, active_high=False))
    be.gripper_close()
    assert robot.args_of("setStandardDigitalOut") == [(5, False)]
    with pytest.raises(RobotError, match="vacuum_input"):
        be.gripper_grasped()


def test_connect_failures_are_one_line_errors():
    robot = FakeUR(q0=Q0, fk=KIN.fk)
    robot.refuse_connect = True
    with pytest.raises(RobotError, match="cannot connect to the UR at 192.168.1.10"):
        make(robot)
    robot = FakeUR(q0=Q0, fk=KIN.fk)
    robot.inject("protective_stop")
    with pytest.raises(RobotError, match="protective-stopped"):
        make(robot)
    assert robot.instances["control"] == 0  # never took control of a stopped robot


def test_fk_mismatch_at_connect_is_refused():
    robot = FakeUR(q0=Q0, fk=KIN.fk)
    shifted = KIN.fk(Q0)
    shifted[2, 3] += 0.05  # the robot reports a flange 5 cm from where the UR5 model puts it, and no model's
    robot.T_tool0_override = shifted
    with pytest.raises(RobotError, match="differs from the ur5 model's by 50 mm and matches no other UR model"):
        make(robot)
    # the script is stopped before the control interface disconnects (ur_rtde 1.6.5 aborts otherwise)
    assert robot.names()[-4:] == ["disconnect", "stopScript", "disconnect", "disconnect"]


@pytest.mark.parametrize("actual, chosen", [("ur5e", "ur5"), ("ur5", "ur5e"), ("ur10e", "ur5"), ("ur3", "ur3e")])
def test_connect_names_the_model_the_robot_matches(actual, chosen):
    """A UR5e (recording fake driven by the ur5e model) connected as a UR5: refused, naming the model to use."""
    from robot.motion.kinematics import build_kinematics

    robot = FakeUR(q0=Q0, fk=build_kinematics(actual).fk)
    config = RTDEConfig(robot_ip="192.168.1.10", robot_model=chosen)
    with pytest.raises(RobotError, match=rf"this robot matches {actual}, not {chosen} .*use --robot-model {actual}"):
        RTDEBackend(config, interfaces=robot.interfaces(), fk=build_kinematics(chosen).fk)
    assert robot.names()[-4:] == ["disconnect", "stopScript", "disconnect", "disconnect"]
    assert not robot.motion_calls()
    be = open_rtde_backend(RTDEConfig(robot_ip="192.168.1.10", robot_model=actual), interfaces=robot.interfaces())
    assert np.allclose(be.tcp_pose(), build_kinematics(actual).fk(Q0), atol=1e-9)  # the right model connects
    be.close()


def test_connect_tells_a_ur3e_from_a_ur3_where_they_are_close():
    """At this pose the UR3 and UR3e flanges are 8.5 mm apart (inside the 1 cm tolerance): the better fit wins, and a
    right model with a few mm of calibration offset still connects."""
    from robot.motion.kinematics import build_kinematics

    q = np.array([2.354, 2.625, -2.573, -0.035, -3.139, -0.638])
    ur3, ur3e = build_kinematics("ur3"), build_kinematics("ur3e")
    assert 0.008 < np.linalg.norm(ur3.fk(q)[:3, 3] - ur3e.fk(q)[:3, 3]) < 0.009
    with pytest.raises(RobotError, match="this robot matches ur3e, not ur3"):
        RTDEBackend(RTDEConfig(robot_ip="1.2.3.4", robot_model="ur3"), fk=ur3.fk,
                    interfaces=FakeUR(q0=q, fk=ur3e.fk).interfaces())
    robot = FakeUR(q0=q, fk=ur3e.fk)
    calibrated = ur3e.fk(q)
    calibrated[:3, 3] += [0.002, -0.002, 0.002]  # the robot's own calibration moves its reported flange a little
    robot.T_tool0_override = calibrated
    RTDEBackend(RTDEConfig(robot_ip="1.2.3.4", robot_model="ur3e"), fk=ur3e.fk, interfaces=robot.interfaces()).close()


def test_dry_run_checks_the_model_too(caplog):
    """Read-only, the pendant's TCP stays: with it equal to tcp_offset a UR5e connected as ur5 is named; with another
    pendant TCP the check cannot tell and only warns (the real run checks after setTcp)."""
    from robot.motion.kinematics import build_kinematics

    ur5e = build_kinematics("ur5e")
    with pytest.raises(RobotError, match="this robot matches ur5e, not ur5"):
        open_rtde_backend(RTDEConfig(robot_ip="1.2.3.4"), dry_run=True, interfaces=FakeUR(q0=Q0, fk=ur5e.fk).interfaces())
    robot = FakeUR(q0=Q0, fk=ur5e.fk)
    robot.tcp_offset = [0.0, 0.0, 0.15, 0.0, 0.0, 0.0]  # the pendant's TCP, not the config's
    be = open_rtde_backend(RTDEConfig(robot_ip="1.2.3.4", robot_model="ur5e"), dry_run=True,
                           interfaces=robot.interfaces())
    assert "the robot model cannot be checked" in caplog.text and robot.motion_calls() == []
    be.close()


def test_robot_model_from_the_config_file(tmp_path):
    (tmp_path / "robot.yaml").write_text("robot_model: ur5e\n")
    assert RTDEConfig.from_yaml(tmp_path / "robot.yaml", robot_ip="1.2.3.4").robot_model == "ur5e"
    assert RTDEConfig(robot_ip="1.2.3.4").robot_model == "ur5"
    with pytest.raises(RobotError, match="unknown robot model 'ur6'"):
        RTDEConfig.from_dict({"robot_model": "ur6"}, robot_ip="1.2.3.4")
    # --robot-model: fills in a file without robot_model, agrees with one that has it, or is refused
    assert RTDEConfig(robot_ip="1.2.3.4").apply_robot_model("ur10e") == "ur10e"
    assert RTDEConfig(robot_ip="1.2.3.4").apply_robot_model(None) == "ur5"
    cfg = RTDEConfig.from_yaml(tmp_path / "robot.yaml", robot_ip="1.2.3.4")
    assert cfg.apply_robot_model(None) == "ur5e" and cfg.apply_robot_model("ur5e") == "ur5e"
    with pytest.raises(RobotError, match="--robot-model ur5 but the robot config says robot_model: ur5e"):
        cfg.apply_robot_model("ur5")


def test_ctrl_c_mid_move_stops_the_arm():
    be, robot, clock = make()
    robot.move_polls = 10

    def interrupt(s):
        if len(clock.sleeps) == 2:
            raise KeyboardInterrupt
        clock.sleep(s)

    be._sleep = interrupt
    with pytest.raises(KeyboardInterrupt):
        be.move_linear(KIN.fk(Q0 + 0.05))
    assert robot.names()[-2:] == ["stopL", "stopScript"]


def test_close_after_an_error_in_the_callers_code_still_stops_the_script():
    be, robot, _ = make()
    with pytest.raises(ValueError):
        with be:
            be.move_joints(Q0 + 0.1)
            raise ValueError("perception failed")
    assert robot.names()[-4:] == ["stopScript", "disconnect", "disconnect", "disconnect"]


def test_config_validation_and_from_dict():
    with pytest.raises(RobotError, match="lookahead"):
        RTDEConfig(robot_ip="x", servo_lookahead_time=0.5)
    with pytest.raises(RobotError, match="gain"):
        RTDEConfig(robot_ip="x", servo_gain=50)
    with pytest.raises(RobotError, match="unknown key"):
        RTDEConfig.from_dict({"robot_ip": "x", "servo_gian": 300})
    c = RTDEConfig.from_dict({"gripper": {"output": 2, "vacuum_input": 4},
                              "tcp_offset": {"position": [0, 0, 0.1], "quaternion": [0, 0, 0, 1]}}, robot_ip="10.0.0.2")
    assert c.gripper.output == 2 and c.T_tool0_tcp[2, 3] == 0.1 and c.robot_ip == "10.0.0.2"
    with pytest.raises(RobotError, match="tcp_offset must be"):
        RTDEConfig.from_dict({"robot_ip": "x", "tcp_offset": {"position": [0, 0]}})


def test_config_yaml_file(tmp_path):
    (tmp_path / "robot.yaml").write_text("robot_ip: 10.0.0.5\nfrequency: 125\n"
                                         "gripper: {output: 1, vacuum_input: 3, vacuum_active_high: false}\n")
    c = RTDEConfig.from_yaml(tmp_path / "robot.yaml")
    assert c.robot_ip == "10.0.0.5" and c.frequency == 125 and c.gripper.vacuum_input == 3
    assert RTDEConfig.from_yaml(tmp_path / "robot.yaml", robot_ip="10.0.0.9").robot_ip == "10.0.0.9"
    with pytest.raises(RobotError, match="not found"):
        RTDEConfig.from_yaml(tmp_path / "none.yaml")


def test_safe_rtde_refuses_outside_the_box_and_sends_nothing():
    robot = FakeUR(q0=Q0, fk=KIN.fk)
    limits = SafetyLimits(workspace_min=[-0.8, -0.8, 0.05], workspace_max=[0.8, 0.8, 0.8],
                          joint_min=[-6.3] * 6, joint_max=[6.3] * 6)
    be = open_rtde_backend(RTDEConfig(robot_ip="1.2.3.4"), limits=limits, fk=KIN.fk, interfaces=robot.interfaces())
    T = be.tcp_pose()
    T[2, 3] = 0.01
    with pytest.raises(SafetyError, match="outside the workspace box on z"):
        be.move_linear(T)
    assert robot.motion_calls() == []
    T[2, 3] = 0.3
    be.inner._sleep = lambda s: None
    be.move_linear(T, speed=2.0)  # clamped to the limit
    assert robot.args_of("moveL")[0][1] == limits.max_tcp_speed
    be.close()


def test_dry_run_opens_no_control_interface_and_sends_no_motion():
    robot = FakeUR(q0=Q0, fk=KIN.fk)
    lines = []
    be = open_rtde_backend(RTDEConfig(robot_ip="1.2.3.4"), dry_run=True, fk=KIN.fk, interfaces=robot.interfaces())
    be.inner.printer = lines.append
    assert np.allclose(be.joint_positions(), Q0) and np.allclose(be.tcp_pose(), KIN.fk(Q0))
    be.move_joints(Q0 + 0.1)
    T = KIN.fk(Q0)
    T[2, 3] -= 0.05
    be.move_linear(T)
    be.servo_joints(Q0, 0.01)
    be.gripper_close()
    be.servo_stop()
    be.stop()
    be.close()
    assert robot.instances == {"control": 0, "receive": 1, "io": 0}
    assert robot.motion_calls() == [] and not set(robot.names()) & IO_WRITES
    assert [c.kind for c in be.inner.commands] == ["move_joints", "move_linear", "servo_joints", "gripper_close",
                                                   "servo_stop"]
    assert lines[0].startswith("DRY RUN move_joints q=") and "speed=0.500 rad/s" in lines[0]
