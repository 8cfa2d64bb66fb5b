"""`calib.handeye --backend rtde` through the real ur_rtde and the virtual controller's board scene: the preflight
first, every view move over RTDE, the frames from the MJPEG camera; the solved mount against the simulated one."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.virtual_ur_proc import virtual_ur

pytest.importorskip("rtde_control")
pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
HOST = "127.0.0.6"
BOARD = "charuco:9x7:0.025:0.018:DICT_5X5_100"


def test_hand_eye_through_ur_rtde(tmp_path):
    from robot.io.cards import load_handeye_file
    from robot.motion.controller import pose_error
    from robot.virtual_ur.control import send

    with virtual_ur(HOST, tmp_path / "vur", "--board", BOARD) as info:
        assert info["board"] == BOARD and info["card"] is None and info["instances"] == 0
        truth = send(HOST, info["ports"]["control"], "truth")
        assert truth["board"]["spec"] == BOARD and truth["instances"] == []
        out = tmp_path / "handeye.yaml"
        p = subprocess.run([sys.executable, "-m", "calib.handeye", "--backend", "rtde", "--robot-ip", HOST,
                            "--camera", info["camera_url"], "--camera-file", info["camera_file"],
                            "--robot-config", info["robot_config"], "--board", BOARD, "--views", "8", "--check",
                            "--out", str(out), "--json", str(tmp_path / "he.json")],
                           capture_output=True, text=True, timeout=600, cwd=ROOT)
        assert p.returncode == 0, p.stderr[-3000:]
        assert "preflight: 9/9 checks passed" in p.stderr
        motions = send(HOST, info["ports"]["control"], "state")["motions"]
    result = json.loads((tmp_path / "he.json").read_text())
    assert result["n_views"] == 8 and motions >= 8
    dm, dr = pose_error(load_handeye_file(info["handeye_file"]), load_handeye_file(out))
    # measured 0.08 mm / 0.012 deg with 8 views (16 views: 0.02 mm / 0.004 deg, as the sim backend's 0.03 / 0.004;
    # 0.84 / 0.12 while the controller rendered an arrived arm's frame with the arm still creeping on)
    assert 1000 * dm < 0.5 and np.degrees(dr) < 0.06, (1000 * dm, np.degrees(dr))
