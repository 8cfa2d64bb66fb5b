"""`robot.onboard --backend rtde` through the real ur_rtde and the virtual controller: the object alone on the table,
the user's clicks (support.json) given by the controller's stand-in user, every view move over RTDE, the frames from
the MJPEG camera; the card's keypoints against the object's true ones."""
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
HOST = "127.0.0.7"


def test_onboard_through_ur_rtde(tmp_path):
    from robot.io.cards import load_card
    from robot.tasks.onboard import rigid_alignment_error
    from robot.tasks.sim_setup import object_model
    from robot.virtual_ur.control import send

    with virtual_ur(HOST, tmp_path / "vur", "--onboard", "--object", "drill") as info:
        assert info["onboard"] and info["instances"] == 1
        clicks = send(HOST, info["ports"]["control"], "clicks")
        assert len(clicks["names"]) >= 4 and len(clicks["keypoints"]) == len(clicks["names"])
        support = tmp_path / "support.json"
        support.write_text(json.dumps(clicks))
        out = tmp_path / "drill_card"
        p = subprocess.run([sys.executable, "-m", "robot.onboard", "--backend", "rtde", "--object", "drill",
                            "--robot-ip", HOST, "--camera", info["camera_url"], "--camera-file", info["camera_file"],
                            "--handeye-file", info["handeye_file"], "--robot-config", info["robot_config"],
                            "--table-z", "0", "--support", str(support), "--check", "--out", str(out)],
                           capture_output=True, text=True, timeout=600, cwd=ROOT)
        assert p.returncode == 0, p.stderr[-3000:]
        assert "preflight: 9/9 checks passed" in p.stderr
        summary = json.loads(p.stdout)
    card = load_card(out / "card.yaml")
    names = list(object_model("drill").keypoint_names)
    true = np.asarray(object_model("drill").keypoints_3d, float)[[names.index(n) for n in card.keypoint_names]]
    err = rigid_alignment_error(np.asarray(card.keypoints_3d, float), true)
    assert summary["views"] >= 6 and len(card.keypoint_names) == len(clicks["names"])
    # measured 0.33 mm mean / 0.55 mm max (the sim backend's onboarding of the same scene: 0.53 / 0.75 mm)
    assert 1000 * err.mean() <= 2.0 and 1000 * err.max() <= 5.0, err
