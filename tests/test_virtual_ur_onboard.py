"""`robot.onboard --backend rtde` through the real ur_rtde and the virtual controller: the object alone on the table,
the user's clicks (support.json) given by the controller's stand-in user, every view move over RTDE, the frames from
the MJPEG camera, every second click asked on the annotator page and answered there by a scripted user with the
keypoint's true pixel in the asked view; the card's keypoints against the object's true ones."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.onboard_clicker import PageClicker
from tests.virtual_ur_proc import virtual_ur

pytest.importorskip("rtde_control")
pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
HOST = "127.0.0.7"


def test_onboard_through_ur_rtde(tmp_path):
    import cv2

    from robot.io.camera import load_camera_file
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
        T_base_obj = np.asarray(send(HOST, info["ports"]["control"], "truth")["instances"][0]["T_base"], float)
        model, cam = object_model("drill"), load_camera_file(info["camera_file"])

        def true_pixel(req: dict) -> list[float]:
            """Where the asked keypoint truly is in the asked view (the user clicks it exactly)."""
            X = T_base_obj[:3, :3] @ np.asarray(model.keypoints_3d[list(model.keypoint_names).index(req["keypoint"])],
                                                 float) + T_base_obj[:3, 3]
            Ti = np.linalg.inv(np.asarray(req["T_base_camera"], float))
            uv, _ = cv2.projectPoints(X.reshape(1, 1, 3), cv2.Rodrigues(Ti[:3, :3])[0], Ti[:3, 3], np.asarray(cam.K),
                                      np.asarray(cam.dist, float))
            return uv.ravel().tolist()

        log = tmp_path / "onboard.err"  # the onboarding's log as it goes (read after a timeout too)
        with PageClicker(tmp_path, true_pixel) as clicker, open(log, "w") as err:
            p = subprocess.run([sys.executable, "-m", "robot.onboard", "--backend", "rtde", "--object", "drill",
                                "--robot-ip", HOST, "--camera", info["camera_url"], "--camera-file",
                                info["camera_file"], "--handeye-file", info["handeye_file"], "--robot-config",
                                info["robot_config"], "--table-z", "0", "--support", str(support), "--check",
                                "--annotate-port", "0", "--click-timeout", "120", "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=err, text=True, timeout=600, cwd=ROOT)
        stderr = log.read_text()
        assert p.returncode == 0, stderr[-3000:]
        assert not clicker.errors, clicker.errors
        assert "preflight: 9/9 checks passed" in stderr
        summary = json.loads(p.stdout)
    card = load_card(out / "card.yaml")
    names = list(object_model("drill").keypoint_names)
    true = np.asarray(object_model("drill").keypoints_3d, float)[[names.index(n) for n in card.keypoint_names]]
    err = rigid_alignment_error(np.asarray(card.keypoints_3d, float), true)
    assert summary["views"] >= 6 and len(card.keypoint_names) == len(clicks["names"])
    # this scene asks the drill's battery_front for a second click (a soft fit): the page's whole path is checked
    asked = {r["keypoint"] for r in clicker.answered}
    assert asked and set(summary["second_click"]) and set(summary["second_click"]) <= asked, (asked, summary)
    assert not list(tmp_path.glob("*.request.json"))
    # measured 0.33 mm mean / 0.55 mm max (the sim backend's onboarding of the same scene: 0.53 / 0.75 mm)
    assert 1000 * err.mean() <= 2.0 and 1000 * err.max() <= 5.0, err
