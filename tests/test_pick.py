"""End to end in sim (offscreen MuJoCo, effnet_lite0): learn from the support view, survey, choose, servo, grasp,
lift. The chosen instance rises >= 10 cm and stays held, the others move < 2 cm; a scene without the target fails
cleanly with the arm back at the observation pose."""
import json
import os
import subprocess
import sys
from types import SimpleNamespace

import pytest

from robot.tasks.pick import PickRun, setup_sim


@pytest.fixture(scope="module")
def okp(sim_pick_okp):
    return sim_pick_okp


def _pick(okp, obj, instances, seed, policy, scene_object=None, record=None):
    """One sim pick in-process; with `record` (a .mcap path) recorded as `robot.pick --record` does."""
    from anyokp.recording.cli import close_recording
    from anyokp.recording.writer import MCAPRecorder
    from robot.io.recording import RobotRecording

    args = SimpleNamespace(object=obj, scene_object=scene_object, instances=instances, seed=seed, distractors=0,
                           camera_file=None, handeye_file=None, dry_run=False)
    lines = []
    recording = RobotRecording(MCAPRecorder(record, threaded=True)) if record else None
    setup = setup_sim(args, okp, lines.append, frame_hook=recording.frame if recording else None)
    try:
        s = PickRun(setup, policy, 3, lines.append, recording=recording).run()
        if recording is not None:
            s.update(close_recording(recording.rec, recording, s, lines.append))
        return s, lines
    finally:
        for close in setup.closers:
            close()


def check_pick_recording(path, s: dict) -> None:
    """A recorded pick read back: every topic there and decoded with its schema, the poses the JSON's, one image per
    detection, the arm's URDF, stamps on the sim clock."""
    import xml.etree.ElementTree as ET

    import numpy as np

    from anyokp.recording.read import attachments, read_messages
    from anyokp.recording.recorder import TOPICS
    from robot.arms.ur_models import robot_description

    got = list(read_messages(path))  # decodes every message with its channel's schema
    by = {}
    for r in got:
        assert r.type_name == TOPICS[r.topic]
        by.setdefault(r.topic, []).append(r)
    assert set(by) == set(TOPICS), set(TOPICS) ^ set(by)

    def xyzq(p):
        return [p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y, p.orientation.z,
                p.orientation.w]

    def js(d):
        q = np.array(d["quaternion"]) * (1 if d["quaternion"][3] >= 0 else -1)
        return d["position"] + q.tolist()

    survey = by["/survey/poses"][-1].msg.poses
    assert len(survey) == s["with_pose"]
    for p, inst in zip(survey, s["instances"]):
        assert np.allclose(xyzq(p), js(inst["pose_base"]), atol=2e-5)
    chosen = [r.msg.pose for r in by["/chosen/pose"]]
    assert np.allclose(xyzq(chosen[0]), js(s["chosen"]["pose_base"]), atol=2e-5)
    assert np.allclose(xyzq(chosen[-1]), js(s["estimate_base"]), atol=2e-5)
    anns = by["/camera/annotations"]
    assert len(anns) == s["detections"] == len(by["/instances/poses"])
    image_stamps = [r.log_time_ns for r in by["/camera/image/compressed"]]
    for a in anns:  # each detection's frame, stamped as its keypoints (a look that found nothing: none)
        assert image_stamps.count(a.log_time_ns) == 1
    assert sum(len(a.msg.texts) for a in anns) == sum(len(p.msg.poses) for p in by["/instances/poses"]) + sum(
        t.text.endswith("no pose") for a in anns for t in a.msg.texts)  # a label per instance
    stamps = [r.log_time_ns for r in got]
    assert 0 <= min(stamps) and max(stamps) / 1e9 <= s["sim_time_s"] + 30.0  # sim seconds, not the wall clock
    assert attachments(path) == {"ur5.urdf": robot_description("ur5").encode()}
    urdf = ET.fromstring(by["/robot_description"][0].msg.data)
    assert {j.get("name") for j in urdf.iter("joint")} >= {"shoulder_pan_joint", "wrist_3_joint"}
    static = {(t.header.frame_id, t.child_frame_id) for t in by["/tf_static"][0].msg.transforms}
    assert ("tool0", "camera") in static and ("base_link", "base") in static
    moving = {(t.header.frame_id, t.child_frame_id) for r in by["/tf"] for t in r.msg.transforms}
    assert ("wrist_3_link", "tool0") not in moving and ("base", "chosen") in moving
    assert ("base", "instance_0") in moving and ("shoulder_link", "upper_arm_link") in moving
    assert len(by["/joint_states"][0].msg.position) == 6
    markers = by["/markers"][0].msg.markers
    assert [mk.ns for mk in markers] == ["chosen/keypoints", "chosen/grasp", "chosen/label"]
    assert by["/phase"][-1].msg.data.startswith("done")
    import json

    assert json.loads(by["/summary"][0].msg.data)["success"] == s["success"]


@pytest.mark.slow
@pytest.mark.parametrize("obj, instances, seed, policy", [
    ("drill", 3, 1001, "nearest"),
    ("paper_box", 2, 1000, "nearest"),
    ("watering_can", 4, 1002, "1"),
])
def test_pick_lifts_the_chosen_instance(okp, obj, instances, seed, policy, tmp_path):
    record = tmp_path / "pick.mcap" if obj == "drill" else None  # the drill's pick is recorded (--record)
    s, lines = _pick(okp, obj, instances, seed, policy, record=record)
    assert s["success"], f"{s.get('reason')}\n" + "\n".join(lines)
    if record is not None:
        assert s["recording"] == str(record) and "recording_errors" not in s
        check_pick_recording(record, s)
    gt = s["ground_truth"]
    assert gt["chosen_lift_m"] >= 0.10
    assert gt["others_moved_max_m"] < 0.02
    assert gt["pose_error_mm"] < 25.0
    if policy.isdigit():
        assert s["chosen"]["left_to_right_index"] == int(policy)
    assert any(line.startswith("servo step 1") for line in lines)


@pytest.mark.slow
def test_scene_without_target_fails_cleanly():
    """CLI: only paper boxes in the scene, a drill wanted -> exit 1, JSON summary, nothing moved, arm at home."""
    env = dict(os.environ, MUJOCO_GL="egl")
    p = subprocess.run([sys.executable, "-m", "robot.pick", "--object", "drill", "--scene-object", "paper_box",
                        "--instances", "3", "--seed", "7"], capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 1, p.stderr[-2000:]
    s = json.loads(p.stdout)  # the summary alone on stdout (`| jq .` works), progress on stderr
    assert not s["success"] and "chosen" not in s
    assert s["ground_truth"]["others_moved_max_m"] < 0.002
    assert s["arm_at_observation"]
    assert "Traceback" not in p.stderr


def test_bad_policy_exits_2():
    p = subprocess.run([sys.executable, "-m", "robot.pick", "--object", "drill", "--instance", "biggest"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().startswith("error: unknown instance policy") and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("extra", [["--camera-jpeg", "0"], ["--camera-jpeg", "90", "--backend", "rtde"]])
def test_camera_jpeg_out_of_range_or_on_a_real_camera_exits_2(extra):
    p = subprocess.run([sys.executable, "-m", "robot.pick", "--object", "drill"] + extra,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().startswith("error: --camera-jpeg") and len(p.stderr.strip().splitlines()) == 1


def test_rtde_without_files_exits_2():
    p = subprocess.run([sys.executable, "-m", "robot.pick", "--object", "drill", "--backend", "rtde"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--backend rtde needs --card, --camera-file" in p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.slow
def test_calibration_files_override_the_sim(okp, tmp_path):
    """A camera file and a hand-eye file (here: the sim's own values, the hand-eye in position + quaternion form,
    with a 1 mm error) replace the exact ones and the pick still succeeds."""
    import numpy as np
    import yaml
    from scipy.spatial.transform import Rotation

    from sim_scenes.scene import SceneConfig, build_scene

    scene = build_scene(SceneConfig(object="paper_box", n_instances=1))
    K = scene.camera_K("wrist", 640, 480)
    T = scene.T_tool0_camera.copy()
    T[0, 3] += 0.001
    (tmp_path / "camera.yaml").write_text(yaml.safe_dump({"width": 640, "height": 480, "K": K.tolist(),
                                                          "dist": [0.0] * 5}))
    (tmp_path / "handeye.yaml").write_text(yaml.safe_dump({"T_flange_camera": {
        "position": T[:3, 3].tolist(), "quaternion": Rotation.from_matrix(T[:3, :3]).as_quat().tolist()}}))
    args = SimpleNamespace(object="paper_box", scene_object=None, instances=2, seed=1003, distractors=0,
                           camera_file=str(tmp_path / "camera.yaml"), handeye_file=str(tmp_path / "handeye.yaml"),
                           dry_run=False)
    setup = setup_sim(args, okp, lambda s: None)
    try:
        assert np.allclose(setup.perception.T_tool0_camera, T, atol=1e-9)
        s = PickRun(setup, "nearest", 3, lambda s: None).run()
    finally:
        for close in setup.closers:
            close()
    assert s["success"], s.get("reason")
    assert s["ground_truth"]["chosen_lift_m"] >= 0.10 and s["ground_truth"]["others_moved_max_m"] < 0.02


@pytest.mark.slow
def test_dry_run_plans_without_moving(tmp_path):
    """Also: the summary alone on stdout and in --json, DRY RUN lines on stderr, and --serve shows the pick's
    phases and detections at /latest.json while it runs."""
    import re
    import threading
    import time
    import urllib.request

    env = dict(os.environ, MUJOCO_GL="egl")
    p = subprocess.Popen([sys.executable, "-m", "robot.pick", "--object", "paper_box", "--seed", "3", "--instances",
                          "2", "--dry-run", "--json", str(tmp_path / "s.json"), "--serve", "0"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    err_lines, phases, detections = [], [], []

    def read_stderr():
        for line in p.stderr:
            err_lines.append(line)

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    url, t0 = None, time.time()
    while p.poll() is None and time.time() - t0 < 600:
        if url is None:
            m = next((re.search(r"live view: (http://127\.0\.0\.1:\d+/)", ln) for ln in err_lines if "live view" in ln),
                     None)
            url = m.group(1) if m else None
        if url is not None:
            try:
                state = json.loads(urllib.request.urlopen(url + "latest.json", timeout=2).read())
            except (OSError, ValueError):
                state = None
            if state and state.get("phases"):
                phases = state["phases"]
            if state and state.get("detection"):
                detections.append(state["detection"])
        time.sleep(0.05)
    out = p.stdout.read()
    p.wait(timeout=60)
    reader.join(timeout=10)
    err = "".join(err_lines)
    assert p.returncode == 0, err[-2000:]
    s = json.loads(out)
    assert s == json.loads((tmp_path / "s.json").read_text())
    assert s["planned"] and s["dry_run"] and not s["success"]
    assert s["sim_time_s"] == 0.0 and s["ground_truth"]["others_moved_max_m"] < 1e-4
    assert "DRY RUN move_linear" in err and "DRY RUN gripper_close" in err and "DRY RUN" not in out
    # the page shows the long phases live; a dry run's grasp and lift pass instantly (the process may exit before
    # the next poll), so they are checked on stderr above (DRY RUN gripper_close)
    assert url is not None and {"survey", "servo"} <= set(phases), phases
    assert detections and detections[-1]["instances"], "the page never showed a detection"
