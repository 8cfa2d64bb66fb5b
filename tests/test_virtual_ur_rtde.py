"""The virtual UR controller driven by the real ur_rtde library (controller in its own process), and every fault
through the project's RTDE backend: one line naming the cause and the fix, the arm stopped, reconnect after an
unlock."""
from __future__ import annotations

import struct
import threading
import time

import numpy as np
import pytest

from robot.errors import RobotError
from robot.virtual_ur.control import send
from tests.rtde_guide_client import GuideClient
from tests.virtual_ur_proc import virtual_ur

rtde_control = pytest.importorskip("rtde_control")
import dashboard_client  # noqa: E402
import rtde_io  # noqa: E402
import rtde_receive  # noqa: E402

pytestmark = pytest.mark.slow

HOST = "127.0.0.2"  # not 127.0.0.1: ur_rtde checks remote control only for other addresses


@pytest.fixture(scope="module")
def vur(tmp_path_factory):
    with virtual_ur(HOST, tmp_path_factory.mktemp("vur"), "--robot-model", "ur10e", "--unlock-delay", "0.5") as info:
        yield info
        p = info["process"]
        p.terminate()
        assert p.wait(timeout=30) == 0  # a clean exit on SIGTERM


def _ctl(info, cmd):
    return send(HOST, info["ports"]["control"], cmd)


def _backend(robot_model="ur10e", **cfg):
    from robot.backends.rtde import RTDEBackend, RTDEConfig
    from robot.motion.kinematics import build_kinematics

    config = RTDEConfig(HOST, robot_model=robot_model, poll_s=0.005, **cfg)
    return RTDEBackend(config, fk=build_kinematics(config.robot_model).fk)


def test_ur_rtde_and_the_guide_client_see_the_same_controller(vur):
    assert vur["rate_hz"] == 500 and vur["ports"]["rtde"] == 30004
    r = rtde_receive.RTDEReceiveInterface(HOST)
    g = GuideClient(HOST)
    try:
        assert g.request("V", struct.pack(">H", 2)) == b"\x01"
        rid, types = g.setup_outputs(["actual_q", "robot_mode", "safety_mode"], 500)
        assert g.request("S") == b"\x01"
        _, vals = g.data(types)
        assert np.allclose(vals[:6], r.getActualQ(), atol=1e-6)
        assert vals[6] == r.getRobotMode() == 7 and vals[7] == r.getSafetyMode() == 1
    finally:
        g.close()
        r.disconnect()
    d = dashboard_client.DashboardClient(HOST)
    d.connect()
    try:
        assert d.polyscopeVersion().startswith("5.12")  # ur_rtde parses the version out of the reply
        assert d.isInRemoteControl()
        assert "RUNNING" in d.robotmode()
        assert d.getSerialNumber().isdigit()
    finally:
        d.disconnect()


def test_moves_and_suction_through_ur_rtde(vur):
    b = _backend()
    try:
        q0 = b.joint_positions()
        q1 = q0 + np.array([0.15, 0.0, 0.0, 0.0, 0.0, 0.0])
        b.move_joints(q1, 0.5, 1.0)
        assert np.abs(b.joint_positions() - q1).max() < 0.005
        T = b.tcp_pose()
        T_down = T.copy()
        T_down[2, 3] -= 0.03
        b.move_linear(T_down, 0.1, 0.5)
        assert np.linalg.norm(b.tcp_pose()[:3, 3] - T_down[:3, 3]) < 0.002
        b._set_output(0, True)
        deadline = time.monotonic() + 2
        while not _ctl(vur, "state")["digital_out"] & 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert _ctl(vur, "state")["digital_out"] & 1
        b._set_output(0, False)
        b.move_joints(q0, 0.5, 1.0)
    finally:
        b.close()


def test_a_joint_path_runs_as_one_motion_and_keeps_the_tcp(vur):
    """RobotBackend.move_joints_path through SafeBackend and ur_rtde's moveJ(path) (a re-uploaded script with the
    path injected): it passes the middle waypoint without stopping, ends on the last, and the TCP set before is set
    again for the new script (tcp_pose stays the flange's)."""
    from robot.backends.safety import SafeBackend, SafetyLimits

    b = _backend()
    r = rtde_receive.RTDEReceiveInterface(HOST)
    try:
        q0 = b.joint_positions()
        qs = [q0 + np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0]), q0 + np.array([0.4, 0.1, 0.0, 0.0, 0.0, 0.0])]
        safe = SafeBackend(b, SafetyLimits.for_model("ur10e", table_z=-1.0), fk=b.fk)
        speeds = []
        done = threading.Event()

        def watch():
            while not done.is_set():
                speeds.append((np.asarray(r.getActualQ())[0], float(np.abs(r.getActualQd()).max())))
                time.sleep(0.01)

        t = threading.Thread(target=watch)
        t.start()
        try:
            safe.move_joints_path(qs, 0.8, 2.0, 0.02)
        finally:
            done.set()
            t.join()
        assert np.abs(b.joint_positions() - qs[-1]).max() < 0.005
        near_mid = [v for q, v in speeds if abs(q - qs[0][0]) < 0.02]
        assert near_mid and min(near_mid) > 0.1, near_mid  # no stop at the middle waypoint
        assert np.linalg.norm(b.fk(b.joint_positions())[:3, 3] - b.tcp_pose()[:3, 3]) < 0.002
        b.move_joints(q0, 0.8, 2.0)  # the next command runs on the path's script
        assert np.abs(b.joint_positions() - q0).max() < 0.005
    finally:
        r.disconnect()
        b.close()


def test_model_mismatch_is_named(vur):
    with pytest.raises(RobotError, match="this robot matches ur10e, not ur5.*--robot-model ur10e"):
        _backend("ur5")


def test_protective_stop_mid_move_stops_and_unlock_reconnects(vur):
    b = _backend()
    try:
        q0 = b.joint_positions()
        q1 = q0 + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
        import threading

        threading.Timer(0.6, lambda: _ctl(vur, "protective-stop")).start()
        with pytest.raises(RobotError, match="protective-stopped: find the cause, unlock it"):
            b.move_joints(q1, 0.5, 1.0)
        st = _ctl(vur, "state")
        assert not st["moving"] and np.abs(np.array(st["q"]) - q1).max() > 0.05  # stopped short of the target
        time.sleep(0.6)
        d = dashboard_client.DashboardClient(HOST)
        d.connect()
        d.unlockProtectiveStop()
        d.disconnect()
        deadline = time.monotonic() + 3
        while b.rtde_r.isProtectiveStopped() and time.monotonic() < deadline:  # the state arrives a period later
            time.sleep(0.02)
        b.move_joints(q0, 0.5, 1.0)  # the same backend goes on: it uploads the control script again
        assert np.abs(b.joint_positions() - q0).max() < 0.005
    finally:
        b.close()


_DROP_CLIENT = """
import sys, threading, numpy as np
from robot.backends.rtde import RTDEBackend, RTDEConfig
from robot.errors import RobotError
from robot.motion.kinematics import build_kinematics
from robot.virtual_ur.control import send
b = RTDEBackend(RTDEConfig(sys.argv[1], robot_model="ur10e"), fk=build_kinematics("ur10e").fk)
threading.Timer(0.5, lambda: send(sys.argv[1], int(sys.argv[2]), "drop-sockets")).start()
try:
    b.move_joints(b.joint_positions() + np.array([0.5, 0, 0, 0, 0, 0]), 0.5, 1.0)
except RobotError as e:
    print("error:", e, file=sys.stderr, flush=True)
    b.close()
    sys.exit(1)
"""


def test_dropped_socket_mid_move_is_one_line(vur):
    """In its own process: ur_rtde 1.6.5 may abort the process while closing interfaces whose RTDE link dropped
    (an uncaught broken pipe), after the backend has printed its line (docs/virtual_ur.md)."""
    import subprocess
    import sys
    from pathlib import Path

    p = subprocess.run([sys.executable, "-c", _DROP_CLIENT, HOST, str(vur["ports"]["control"])], capture_output=True,
                       text=True, timeout=120, cwd=Path(__file__).resolve().parents[1])
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("error: ")]
    assert lines == ["error: moveJ: lost the connection to the robot at 127.0.0.2: check the network and the robot, "
                     "then rerun"], p.stderr[-2000:]
    assert p.returncode != 0
    deadline = time.monotonic() + 10
    while _ctl(vur, "state")["moving"] and time.monotonic() < deadline:
        time.sleep(0.1)
    b = _backend()  # a new connection works
    try:
        b.move_joints(b.joint_positions() - np.array([0.1, 0, 0, 0, 0, 0]), 0.5, 1.0)
    finally:
        b.close()


@pytest.mark.parametrize("switch, message", [
    ("fieldbus", "input registers 0-23 are in use by a fieldbus adapter or URCap.*--rtde-upper-registers"),
    ("remote-control", "not in Remote Control mode"),
    ("script-never-starts", "the control script did not start within 5 s"),
])
def test_connect_faults_name_the_fix(vur, switch, message):
    _ctl(vur, f"{switch} {'off' if switch == 'remote-control' else 'on'}")
    try:
        with pytest.raises(RobotError, match=message):
            _backend()
        if switch == "fieldbus":  # the named fix works
            b = _backend(upper_registers=True)
            try:
                b.move_joints(b.joint_positions() + np.array([0.05, 0, 0, 0, 0, 0]), 0.5, 1.0)
            finally:
                b.close()
    finally:
        _ctl(vur, f"{switch} {'on' if switch == 'remote-control' else 'off'}")


def test_emergency_stop_mid_move_is_named_and_recovers(vur):
    b = _backend()
    try:
        import threading

        threading.Timer(0.5, lambda: _ctl(vur, "estop")).start()
        with pytest.raises(RobotError, match="emergency-stopped: release the E-stop"):
            b.move_joints(b.joint_positions() + np.array([0.4, 0, 0, 0, 0, 0]), 0.5, 1.0)
        assert not _ctl(vur, "state")["moving"]
    finally:
        b.close()
    _ctl(vur, "release-estop")
    d = dashboard_client.DashboardClient(HOST)
    d.connect()
    try:
        assert "POWER_OFF" in d.robotmode()
        d.powerOn()
        d.brakeRelease()
        assert "RUNNING" in d.robotmode()
    finally:
        d.disconnect()
    b = _backend()
    try:
        b.move_joints(b.joint_positions() - np.array([0.1, 0, 0, 0, 0, 0]), 0.5, 1.0)
    finally:
        b.close()


def test_preflight_names_each_problem(vur):
    import subprocess
    import sys
    from pathlib import Path

    cmd = [sys.executable, "-m", "robot.preflight", "--robot-ip", HOST, "--robot-model", "ur10e", "--camera",
           vur["camera_url"], "--camera-file", vur["camera_file"]]
    root = Path(__file__).resolve().parents[1]
    _ctl(vur, "fieldbus on")
    _ctl(vur, "remote-control off")
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=root)
    finally:
        _ctl(vur, "fieldbus off")
        _ctl(vur, "remote-control on")
    assert p.returncode == 1, p.stdout + p.stderr
    fails = [ln for ln in p.stdout.splitlines() if ln.startswith("FAIL")]
    assert fails == ["FAIL remote control: off: switch the robot to Remote Control on the pendant (enable it under "
                     "Settings > System > Remote Control first)",
                     "FAIL registers: input registers 0-23 are in use by a fieldbus adapter or URCap (48 of them): "
                     "rerun with --rtde-upper-registers"], p.stdout
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=root)
    assert p.returncode == 0 and "ok   camera" in p.stdout and "ok   model: ur10e" in p.stdout, p.stdout


def test_cb3_firmware_streams_at_125_hz(tmp_path):
    with virtual_ur("127.0.0.3", tmp_path, "--firmware", "3.15") as info:
        assert info["rate_hz"] == 125
        g = GuideClient("127.0.0.3")
        try:
            assert struct.unpack(">IIII", g.request("v"))[0] == 3
            rid, types = g.setup_outputs(["timestamp"], 500)  # asked for more than a CB3 gives
            g.request("S")
            stamps = [g.data(types)[1][0] for _ in range(30)]
            assert 100 < 29 / (stamps[-1] - stamps[0]) < 150
        finally:
            g.close()
        d = dashboard_client.DashboardClient("127.0.0.3")
        d.connect()
        try:
            assert d.polyscopeVersion().startswith("3.15")
        finally:
            d.disconnect()
        from robot.backends.rtde import RTDEBackend, RTDEConfig
        from robot.motion.kinematics import build_kinematics

        b = RTDEBackend(RTDEConfig("127.0.0.3"), fk=build_kinematics("ur5").fk)
        try:
            q = b.joint_positions()
            b.move_joints(q + np.array([0.1, 0, 0, 0, 0, 0]), 0.5, 1.0)
        finally:
            b.close()
