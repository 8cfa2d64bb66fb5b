"""Recordings (anyokp.recording): ROS 2 schemas and messages with known values, the MCAP writer read back with the
mcap reader and mcap-ros2-support's decoder, a killed or full-disk recording still readable, bad paths refused in one
line, `anyokp stream --record`, and the live Foxglove server answering a WebSocket client's subscribe."""
import errno
import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from anyokp.errors import AnyOKPError
from anyokp.recording import messages as m
from anyokp.recording.codec import decoder, encode
from anyokp.recording.read import attachments, read_messages
from anyokp.recording.recorder import TOPICS
from anyokp.recording.schemas import MSGS, dependencies, schema_text
from anyokp.recording.writer import MCAPRecorder, part_path
from anyokp.types import Detection, Instance

ROOT = Path(__file__).resolve().parents[1]


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def two_instances() -> Detection:
    insts = [Instance({0: (10.0, 20.0), 1: (30.0, 25.0), 2: (20.0, 40.0)}, 0.9, edges=[(0, 1), (1, 2)], id=0),
             Instance({0: (110.0, 20.0), 2: (120.0, 45.0)}, 0.6, id=1)]
    return Detection(insts, np.zeros((0, 4)), 320, 240, ["a", "b", "c"], "test")


# --- schemas and messages ---------------------------------------------------------------------------------------------
def test_every_schema_names_only_known_types_and_round_trips():
    for name in MSGS:
        for dep in dependencies(name):
            assert dep in MSGS, f"{name} uses {dep}, which has no definition"
    for topic, type_name in TOPICS.items():
        assert type_name in MSGS, topic
    assert schema_text("geometry_msgs/PoseStamped") == (
        "std_msgs/Header header\nPose pose\n" + "=" * 80 + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\n"
        "string frame_id\n" + "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n" + "=" * 80
        + "\nMSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n" + "=" * 80
        + "\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n" + "=" * 80
        + "\nMSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n")


def test_messages_have_the_known_values():
    assert m.stamp(1.5) == {"sec": 1, "nanosec": 500_000_000} and m.to_ns(-1.0) == 0
    T = rot_z(90.0)
    T[:3, 3] = [0.4, -0.1, 0.02]
    msg = m.pose_stamped(2.25, "base", T)
    q = msg["pose"]["orientation"]
    assert np.allclose([q["x"], q["y"], q["z"], q["w"]], [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    assert msg["pose"]["position"] == {"x": 0.4, "y": -0.1, "z": 0.02}
    back = decoder("geometry_msgs/PoseStamped")(encode("geometry_msgs/PoseStamped", msg))
    assert (back.header.stamp.sec, back.header.stamp.nanosec, back.header.frame_id) == (2, 250_000_000, "base")
    assert np.isclose(back.pose.orientation.z, np.sqrt(0.5)) and back.pose.position.y == -0.1
    q180 = m.quaternion(np.diag([-1.0, -1.0, 1.0]))  # the trace <= 0 branches
    assert np.allclose([q180["x"], q180["y"], q180["z"], q180["w"]], [0, 0, 1, 0])
    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    ci = decoder("sensor_msgs/CameraInfo")(encode("sensor_msgs/CameraInfo",
                                                 m.camera_info(0.0, "camera", 640, 480, K, [0.1, 0, 0, 0, 0])))
    assert list(ci.k) == list(K.ravel()) and list(ci.p)[:4] == [500.0, 0, 320, 0] and ci.d[0] == 0.1
    assert (ci.width, ci.height, ci.distortion_model) == (640, 480, "plumb_bob")
    with pytest.raises(AnyOKPError):
        m.pose(np.full((4, 4), np.nan))
    with pytest.raises(AnyOKPError):
        m.joint_state(0.0, ["a"], [1.0, 2.0])


def test_annotations_draw_each_keypoint_and_sub_graph():
    ann = m.image_annotations(3.0, two_instances())
    assert len(ann["circles"]) == 5 and len(ann["texts"]) == 2
    assert [(c["position"]["x"], c["position"]["y"]) for c in ann["circles"][:3]] == [(10, 20), (30, 25), (20, 40)]
    assert len(ann["points"][0]["points"]) == 4  # two edges of instance 0, a line list
    assert ann["texts"][1]["text"] == "#1 0.60"
    back = decoder("foxglove_msgs/ImageAnnotations")(encode("foxglove_msgs/ImageAnnotations", ann))
    assert len(back.circles) == 5 and back.circles[4].position.x == 120.0 and back.points[0].type == 4


def test_jpeg_image_decodes_to_the_frame():
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, :32] = (200, 30, 10)
    msg = m.compressed_image(0.0, "camera", rgb, quality=95)
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(msg["data"], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert msg["format"] == "jpeg" and np.abs(back.astype(int) - rgb).mean() < 3  # JPEG: close, not exact
    with pytest.raises(AnyOKPError):
        m.compressed_image(0.0, "camera", np.zeros((4, 4), np.float32))


# --- the MCAP writer ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("threaded", [False, True])
def test_mcap_round_trip(tmp_path, threaded):
    path = tmp_path / "run.mcap"
    rec = MCAPRecorder(path, metadata={"command": "test"}, threaded=threaded)
    assert part_path(path).exists() and not path.exists()  # written as .part until closed
    rgb = np.full((48, 64, 3), 90, np.uint8)
    T = rot_z(30.0)
    T[:3, 3] = [0.5, 0.1, 0.0]
    for i in range(5):
        rec.detection(0.1 * i, rgb, two_instances())
        rec.joints(0.1 * i, list("abcdef"), np.arange(6) * 0.1 * i)
        rec.tf(0.1 * i, [("base", "tool0", T), ("tool0", "camera", np.eye(4))])
    rec.poses(1.0, [T, np.eye(4)], "/survey/poses")
    rec.pose(1.1, T)
    rec.markers(1.2, [m.marker(1.2, "base", "kp", 0, m.SPHERE_LIST, points=[(0, 0, 1)], colors=[(255, 0, 0)])])
    rec.robot_description("<robot name='x'/>", 0.0)
    rec.summary(2.0, {"success": True})
    assert rec.close() == path and path.exists() and not part_path(path).exists()
    assert rec.errors == []
    got = list(read_messages(path))
    assert {r.topic for r in got} == {"/camera/image/compressed", "/camera/annotations", "/joint_states", "/tf",
                                      "/survey/poses", "/chosen/pose", "/markers", "/robot_description", "/summary"}
    assert all(r.type_name == TOPICS[r.topic] for r in got)
    joints = [r for r in got if r.topic == "/joint_states"]
    assert [r.log_time_ns for r in joints] == [int(round(1e8 * i)) for i in range(5)]
    assert np.allclose(joints[3].msg.position, np.arange(6) * 0.3)
    chosen = next(r.msg for r in got if r.topic == "/chosen/pose")
    assert np.isclose(chosen.pose.orientation.z, np.sin(np.radians(15))) and chosen.pose.position.x == 0.5
    assert json.loads(next(r.msg.data for r in got if r.topic == "/summary")) == {"success": True}
    assert attachments(path) == {"robot_description.urdf": b"<robot name='x'/>"}
    # what was written first is read first on every topic
    assert [r.log_time_ns for r in got if r.topic == "/camera/annotations"] == sorted(
        r.log_time_ns for r in got if r.topic == "/camera/image/compressed")


def test_bad_paths_are_one_line_errors(tmp_path):
    with pytest.raises(AnyOKPError, match="does not exist"):
        MCAPRecorder(tmp_path / "nope" / "x.mcap")
    with pytest.raises(AnyOKPError, match="must end in .mcap"):
        MCAPRecorder(tmp_path / "x.bag")
    (tmp_path / "old.mcap").write_bytes(b"x")
    with pytest.raises(AnyOKPError, match="already exists"):
        MCAPRecorder(tmp_path / "old.mcap", overwrite=False)
    with pytest.raises(AnyOKPError, match="cannot write the recording"):
        MCAPRecorder("/proc/x.mcap")


KILLED_WRITER = """
import sys, numpy as np
from anyokp.recording.writer import MCAPRecorder
rec = MCAPRecorder(sys.argv[1], chunk_size=64 * 1024, threaded=True)
rng = np.random.default_rng(0)
rgb = rng.integers(0, 255, (120, 160, 3)).astype(np.uint8)
i = 0
while True:  # until killed
    rec.image(0.01 * i, rgb)
    rec.joints(0.01 * i, list("abcdef"), np.full(6, float(i)))
    i += 1
    if i % 20 == 0:
        print(i, flush=True)
"""


def test_a_killed_recording_is_readable_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(path)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (part_path(path).exists() and part_path(path).stat().st_size > 600_000):
            time.sleep(0.05)
        assert part_path(path).exists(), "the writer never started"
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=30)
    assert p.returncode == -signal.SIGKILL and not path.exists()
    got = list(read_messages(part_path(path)))  # no exception at the cut tail
    joints = [r.msg.position[0] for r in got if r.topic == "/joint_states"]
    assert len(joints) >= 20 and joints == [float(i) for i in range(len(joints))]
    assert sum(r.topic == "/camera/image/compressed" for r in got) >= len(joints) - 1
    # `python -m anyokp.recording repair` rewrites it as a complete, indexed file with the same messages
    from mcap.reader import make_reader

    from anyokp.recording.__main__ import main as recording_main

    assert recording_main(["repair", str(part_path(path))]) == 0 and path.exists()
    with open(path, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == len(got)
    assert recording_main(["repair", str(part_path(path))]) == 2  # never overwrites


def test_a_full_disk_stops_the_recording_not_the_command(tmp_path, monkeypatch):
    import anyokp.recording.writer as writer

    real_open = open

    class FullDisk:
        """A file that takes 300 KB, then says the disk is full."""

        def __init__(self, path):
            self.f = real_open(path, "wb")

        def write(self, data):
            if self.f.tell() + len(data) > 300_000:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.f.write(data)

        def __getattr__(self, name):
            return getattr(self.f, name)

    monkeypatch.setattr(writer, "open", lambda p, mode: FullDisk(p), raising=False)
    path = tmp_path / "full.mcap"
    rec = MCAPRecorder(path, chunk_size=32 * 1024)
    rgb = np.random.default_rng(1).integers(0, 255, (120, 160, 3)).astype(np.uint8)
    for i in range(200):
        rec.image(0.1 * i, rgb)  # never raises
    assert rec.error is not None and "No space left" in rec.error
    assert rec.close() is None and not path.exists()
    got = list(read_messages(part_path(path)))
    assert 3 <= len(got) < 200 and all(r.topic == "/camera/image/compressed" for r in got)


# --- anyokp stream --record ------------------------------------------------------------------------------------------
def test_stream_records_every_frame_with_its_keypoints(tmp_path, capsys):
    from anyokp import stream
    from test_stream import MarkerDetector, cli_args, read_lines, write_video

    video = tmp_path / "scene.avi"
    write_video(video, 12)
    out, rec = tmp_path / "det.jsonl", tmp_path / "stream.mcap"
    rc = stream.run(cli_args("--source", str(video), "--json-out", str(out), "--record", str(rec)),
                    MarkerDetector(), None)
    assert rc == 0 and rec.exists() and not part_path(rec).exists()
    assert f"recording {rec}" in capsys.readouterr().err
    lines = read_lines(out)
    got = list(read_messages(rec))
    images = [r for r in got if r.topic == "/camera/image/compressed"]
    anns = [r for r in got if r.topic == "/camera/annotations"]
    assert len(images) == len(anns) == len(lines) == 12
    assert [r.log_time_ns for r in images] == [r.log_time_ns for r in anns]
    for line, ann in zip(lines, anns):
        kps = [(k["u"], k["v"]) for inst in line["instances"] for k in inst["keypoints"]]
        assert np.allclose([(c.position.x, c.position.y) for c in ann.msg.circles], kps, atol=1e-6)
    assert "12 frames processed" in next(r.msg.data for r in got if r.topic == "/summary")
    # an existing recording is refused without --overwrite (the stream's rule for its outputs)
    rc = stream.run(cli_args("--source", str(video), "--json-out", str(tmp_path / "b.jsonl"), "--record", str(rec)),
                    MarkerDetector(), None)
    assert rc == 2 and "already exists" in capsys.readouterr().err


def test_stream_cli_bad_record_path_is_one_line_exit_2(tmp_path):
    from test_stream import write_video

    video = tmp_path / "v.avi"
    write_video(video, 2)
    p = subprocess.run([sys.executable, "-m", "anyokp", "stream", "--prototypes", "x.okp", "--source", str(video),
                        "--record", str(tmp_path / "no" / "x.mcap")], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "does not exist" in p.stderr and "Traceback" not in p.stderr


# --- live: the Foxglove WebSocket server ---------------------------------------------------------------------------
def _recv_json(ws, op: str, timeout: float = 5.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = ws.recv(timeout=max(0.05, deadline - time.monotonic()))
        if isinstance(msg, str) and json.loads(msg).get("op") == op:
            return json.loads(msg)
    raise AssertionError(f"no {op} within {timeout} s")


def _recv_binary(ws, timeout: float = 5.0) -> bytes:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = ws.recv(timeout=max(0.05, deadline - time.monotonic()))
        if isinstance(msg, bytes):
            return msg
    raise AssertionError(f"no binary message within {timeout} s")


def test_live_server_answers_the_subscribe_flow():
    from websockets.sync.client import connect

    from anyokp.recording.live import FoxgloveRecorder

    rec = FoxgloveRecorder(0)
    try:
        assert rec.url.startswith("ws://127.0.0.1:") and rec.port > 0
        T = rot_z(45.0)
        rec.robot_description("<robot name='ur5'/>", 0.5)  # before anyone connects: sent again on subscribe
        # the SDK speaks the Foxglove WebSocket protocol as foxglove.sdk.v1, the successor of foxglove.websocket.v1
        with connect(rec.url, subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"], open_timeout=10) as ws:
            assert ws.subprotocol in ("foxglove.websocket.v1", "foxglove.sdk.v1")
            info = _recv_json(ws, "serverInfo")
            assert "cdr" in info["supportedEncodings"]
            adv = _recv_json(ws, "advertise")["channels"]
            assert [(c["topic"], c["schemaName"], c["schemaEncoding"], c["encoding"]) for c in adv] == [
                ("/robot_description", "std_msgs/String", "ros2msg", "cdr")]
            rec.pose(1.0, T)
            ch = _recv_json(ws, "advertise")["channels"][0]
            assert ch["topic"] == "/chosen/pose" and ch["schema"] == schema_text("geometry_msgs/PoseStamped")
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": ch["id"]},
                                                                       {"id": 8, "channelId": adv[0]["id"]}]}))
            time.sleep(0.3)  # the server takes the subscription
            rec.pose(2.0, T)
            frames = [_recv_binary(ws), _recv_binary(ws)]
            by_sub = {struct.unpack_from("<I", f, 1)[0]: f for f in frames}
            assert all(f[0] == 0x01 for f in frames)  # opcode: message data
            sub, t_ns = struct.unpack_from("<IQ", by_sub[7], 1)
            assert t_ns == 2_000_000_000
            msg = decoder("geometry_msgs/PoseStamped")(by_sub[7][13:])
            assert msg.header.frame_id == "base" and np.isclose(msg.pose.orientation.z, np.sin(np.radians(22.5)))
            assert decoder("std_msgs/String")(by_sub[8][13:]).data == "<robot name='ur5'/>"
    finally:
        rec.close()


def test_live_server_refuses_other_hosts_and_bad_ports():
    from anyokp.recording.live import FoxgloveRecorder

    with pytest.raises(AnyOKPError, match="loopback"):
        FoxgloveRecorder(0, host="0.0.0.0")
    with pytest.raises(AnyOKPError, match="not a TCP port"):
        FoxgloveRecorder(70000)


@pytest.mark.slow
def test_stream_foxglove_serves_the_frames_live(tmp_path, capsys):
    """`anyokp stream --foxglove 0` on a video played in real time: a client subscribes to the camera and gets a
    JPEG frame of the video while it plays, then SIGTERM ends the stream cleanly."""
    import re
    import threading

    from websockets.sync.client import connect

    from anyokp import stream
    from test_stream import MarkerDetector, cli_args, write_video

    video = tmp_path / "long.avi"
    write_video(video, 600)  # 20 s in real time; the client ends it as soon as it has a frame
    got: dict = {}

    def client() -> None:
        try:
            url, err, deadline = None, "", time.monotonic() + 30
            while url is None and time.monotonic() < deadline:
                err += capsys.readouterr().err
                found = re.search(r"open (ws://127\.0\.0\.1:\d+)", err)
                url = found.group(1) if found else None
                time.sleep(0.02)
            got["url"] = url
            with connect(url, subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"], open_timeout=10) as ws:
                _recv_json(ws, "serverInfo")
                deadline, cam = time.monotonic() + 10, None
                while cam is None and time.monotonic() < deadline:
                    cam = next((c for c in _recv_json(ws, "advertise")["channels"]
                                if c["topic"] == "/camera/image/compressed"), None)
                got["channel"] = cam
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": cam["id"]}]}))
                got["frame"] = _recv_binary(ws)
        except Exception as e:  # reported by the asserts below
            got["error"] = repr(e)
        finally:
            os.kill(os.getpid(), signal.SIGTERM)  # the stream's handler stops it (bounded either way)

    th = threading.Thread(target=client, daemon=True)
    th.start()
    rc = stream.run(cli_args("--source", str(video), "--realtime", "--json-out", str(tmp_path / "d.jsonl"),
                             "--foxglove", "0"), MarkerDetector(0.02), None)
    th.join(timeout=30)
    assert "error" not in got, got.get("error")
    assert rc == 0 and got["channel"]["schemaName"] == "sensor_msgs/CompressedImage"
    img = decoder("sensor_msgs/CompressedImage")(got["frame"][13:])
    bgr = cv2.imdecode(np.frombuffer(bytes(img.data), np.uint8), cv2.IMREAD_COLOR)
    assert img.format == "jpeg" and bgr.shape == (240, 320, 3) and img.header.frame_id == "camera"


def test_an_attachment_is_written_on_the_writer_thread_in_order_with_the_messages():
    """A threaded sink's bytes come from one thread only: an attachment given from the task's thread is queued
    behind the messages given before it (robot.io.recording attached the URDF from the task's thread, and a pick's
    recording once came out with a damaged attachment index)."""
    import threading

    from anyokp.recording.recorder import Recorder

    class Sink(Recorder):
        def __init__(self):
            super().__init__(threaded=True)
            self.seen = []

        def write(self, topic, type_name, msg, t):
            self.seen.append(("msg", topic, threading.current_thread().name))

        def attach(self, name, media_type, data, t=0.0):
            self.seen.append(("file", name, threading.current_thread().name))

        def close(self, keep=True):
            self._stop_thread()

    rec = Sink()
    rec.text(0.0, "a", "/phase")
    rec.attachment("ur5.urdf", "application/xml", b"<robot/>", 0.0)
    rec.text(0.1, "b", "/phase")
    rec.close()
    assert rec.seen == [("msg", "/phase", "recorder"), ("file", "ur5.urdf", "recorder"), ("msg", "/phase", "recorder")]
