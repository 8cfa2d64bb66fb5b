"""End to end: `python -m robot.pick --backend rtde` through the real ur_rtde library and the virtual controller (its
own process), with nothing of the sim backend in the pick's process; judged by the controller's ground truth. A
fault first: one line naming the fix, exit 1, nothing written. The pick's pose error is the sim backend's on the same
scene, within 1 mm."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from robot.virtual_ur.control import send
from tests.virtual_ur_proc import virtual_ur

pytest.importorskip("rtde_control")
pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
HOST = "127.0.0.4"


@pytest.fixture(scope="module")
def vur(tmp_path_factory):
    with virtual_ur(HOST, tmp_path_factory.mktemp("vur_pick"), "--card", "--object", "paper_box", "--instances",
                    "2", "--seed", "0") as info:
        yield info


def _pick(info, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "robot.pick", "--backend", "rtde", "--object", "paper_box",
                           "--robot-ip", HOST, "--camera", info["camera_url"], "--camera-file", info["camera_file"],
                           "--handeye-file", info["handeye_file"], "--card", info["card"],
                           "--robot-config", info["robot_config"], f"--workspace={info['workspace']}",
                           "--instance", "1", "--json", str(out), *extra], capture_output=True, text=True,
                          timeout=900, cwd=ROOT)


def test_a_fault_is_one_line_exit_1_nothing_written(vur, tmp_path):
    send(HOST, vur["ports"]["control"], "fieldbus on")
    try:
        p = _pick(vur, tmp_path / "pick.json")
    finally:
        send(HOST, vur["ports"]["control"], "fieldbus off")
    errors = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 1 and errors == [
        f"error: cannot connect to the UR at {HOST}: input registers 0-23 are in use by a fieldbus adapter or URCap "
        "(EtherNet/IP, PROFINET, MODBUS): rerun with --rtde-upper-registers (or upper_registers: true in the robot "
        "config)"], p.stderr[-2000:]
    assert not (tmp_path / "pick.json").exists()


def test_check_stops_before_anything_moves(vur, tmp_path):
    ctl = vur["ports"]["control"]
    before = send(HOST, ctl, "state")["motions"]
    send(HOST, ctl, "remote-control off")
    try:
        p = _pick(vur, tmp_path / "pick.json", "--check")
    finally:
        send(HOST, ctl, "remote-control on")
    errors = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 1 and errors == [
        "error: preflight: 1 of 9 checks failed, nothing moved: remote control: off: switch the robot to Remote "
        "Control on the pendant (enable it under Settings > System > Remote Control first)"], p.stderr[-2000:]
    assert "FAIL remote control" in p.stderr and "ok   camera" in p.stderr
    assert send(HOST, ctl, "state")["motions"] == before and not (tmp_path / "pick.json").exists()
    p = subprocess.run([sys.executable, "-m", "robot.pick", "--object", "drill", "--check"], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 2 and p.stderr.strip().splitlines()[-1] == (
        "error: --check runs the preflight of a real robot: use it with --backend rtde")


def test_pick_through_ur_rtde(vur, tmp_path):
    from bench.rtde_picks import judge

    port = vur["ports"]["control"]
    truth0 = send(HOST, port, "truth")
    out = tmp_path / "pick.json"
    p = _pick(vur, out, "--check")  # every preflight check passes, then the pick goes on
    truth1 = send(HOST, port, "truth")
    summary = json.loads(out.read_text())
    assert p.returncode == 0 and summary["success"], p.stderr[-3000:]
    assert "robot_time_s" in summary and "ground_truth" not in summary  # the pick saw a robot, not a sim
    res = judge(truth0, truth1, summary, 1)
    assert res["success"] and res["chosen_left_to_right"] == 1 and res["chosen_lift_m"] > 0.1
    # the sim backend's pick of the same scene: the camera stream's lossless frames are its pixels, so the hardware
    # path must reach the same pose (bench.rtde_picks: 12 scenes)
    sim_out = tmp_path / "sim.json"
    s = subprocess.run([sys.executable, "-m", "robot.pick", "--object", "paper_box", "--instances", "2", "--seed", "0",
                        "--instance", "1", "--json", str(sim_out)], capture_output=True, text=True, timeout=900,
                       cwd=ROOT)
    sim = json.loads(sim_out.read_text())
    assert s.returncode == 0 and sim["success"], s.stderr[-3000:]
    assert abs(res["pose_error_mm"] - sim["ground_truth"]["pose_error_mm"]) <= 1.0, (res, sim["ground_truth"])
