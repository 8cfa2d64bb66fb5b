"""OpenCV camera sources (video file, live source with reconnects via a fake capture) and camera files."""
import json
import threading

import cv2
import numpy as np
import pytest

from robot.backends.base import CameraInfo
from robot.io.camera import load_camera_file, open_camera, save_camera_file
from robot.errors import RobotError

K = np.array([[500.0, 0, 320], [0, 505, 240], [0, 0, 1]])


def write_video(path, colours_rgb, size=(64, 48)):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, size)
    assert w.isOpened()
    for c in colours_rgb:
        w.write(np.full((size[1], size[0], 3), c[::-1], np.uint8))
    w.release()
    return path


def test_video_file_frames_are_rgb_in_order_and_end_cleanly(tmp_path):
    p = write_video(tmp_path / "v.avi", [(255, 0, 0), (0, 255, 0), (0, 0, 255)])
    with open_camera(str(p)) as cam:
        frames = [cam.read() for _ in range(3)]
        assert all(f.shape == (48, 64, 3) and f.dtype == np.uint8 for f in frames)
        assert [int(np.argmax(f.reshape(-1, 3).mean(0))) for f in frames] == [0, 1, 2]
        with pytest.raises(RobotError, match="no more frames"):
            cam.read()
    with open_camera(str(p), loop=True) as cam:
        for _ in range(4):
            last = cam.read()
        assert int(np.argmax(last.reshape(-1, 3).mean(0))) == 0


def test_bad_sources_are_one_line_errors(tmp_path):
    with pytest.raises(RobotError, match="neither a camera index"):
        open_camera(str(tmp_path / "nope.mp4"))
    (tmp_path / "junk.avi").write_bytes(b"not a video")
    with pytest.raises(RobotError, match="cannot open camera"):
        open_camera(str(tmp_path / "junk.avi"))


class FakeCapture:
    """A live camera: frames numbered 1, 2, ...; every read after `fail_after` frames fails."""

    opened = []

    def __init__(self, target, fail_after=None):
        self.target = target
        self.n = 0
        self.props = {}
        self.released = False
        self.fail_after = fail_after
        FakeCapture.opened.append(self)

    def isOpened(self):
        return True

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def read(self):
        if self.released or (self.fail_after is not None and self.n >= self.fail_after):
            return False, None
        self.n += 1
        threading.Event().wait(0.002)
        return True, np.full((8, 8, 3), self.n % 256, np.uint8)

    def release(self):
        self.released = True


def test_live_source_gives_the_newest_frame_and_sets_the_size():
    FakeCapture.opened = []
    cam = open_camera(0, width=640, height=480, capture_factory=lambda t: FakeCapture(t))
    a = cam.read()
    threading.Event().wait(0.05)
    b = cam.read()
    assert b[0, 0, 0] > a[0, 0, 0] + 1  # frames in between were skipped, not queued
    cap = FakeCapture.opened[0]
    assert cap.target == 0 and cap.props[cv2.CAP_PROP_FRAME_WIDTH] == 640 and cap.props[cv2.CAP_PROP_BUFFERSIZE] == 1
    cam.close()
    assert cap.released
    with pytest.raises(RobotError, match="closed"):
        cam.read()


def test_read_after_gives_only_a_frame_that_arrived_later():
    import time

    FakeCapture.opened = []
    cam = open_camera(0, capture_factory=lambda t: FakeCapture(t))
    first = cam.read()
    t = time.monotonic()  # e.g. when the arm stopped: a frame already in hand may show it moving
    later = cam.read_after(t)
    assert cam._frame_t > t and later[0, 0, 0] > first[0, 0, 0]
    cam.close()
    with pytest.raises(RobotError, match="closed"):
        cam.read_after(time.monotonic())


def test_live_source_reconnects_a_bounded_number_of_times():
    FakeCapture.opened = []
    made = []

    def factory(t):
        cap = FakeCapture(t, fail_after=3 if not made else None)
        made.append(cap)
        return cap

    cam = open_camera("1", capture_factory=factory, reconnect_delay_s=0.01)
    for _ in range(6):
        cam.read()
    assert len(made) == 2 and made[0].released  # reopened once after the first capture died
    cam.close()

    dead = []
    cam = open_camera("rtsp://cam.local/stream", capture_factory=lambda t: dead.append(1) or FakeCapture(t, 0),
                      reconnect_attempts=2, reconnect_delay_s=0.01)
    with pytest.raises(RobotError, match="2 reconnect attempts failed"):
        cam.read()
    assert len(dead) == 3
    cam.close()


def test_camera_file_round_trip_yaml_and_json(tmp_path):
    info = CameraInfo(640, 480, K, np.array([0.1, -0.05, 0.001, 0.0, 0.01]))
    for name in ("cam.yaml", "cam.json"):
        p = save_camera_file(tmp_path / name, info)
        back = load_camera_file(p)
        assert (back.width, back.height) == (640, 480)
        assert np.allclose(back.K, K) and np.allclose(back.dist, info.dist)
    assert json.loads((tmp_path / "cam.json").read_text())["K"][1][1] == 505


def test_ros_camera_info_yaml_is_accepted(tmp_path):
    (tmp_path / "ros.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [500, 0, 320, 0, 505, 240, 0, 0, 1]}\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n")
    info = load_camera_file(tmp_path / "ros.yaml")
    assert np.allclose(info.K, K) and info.dist.shape == (5,)


@pytest.mark.parametrize("bad,msg", [
    ({"width": 640, "height": 480, "K": [[500, 0, 320], [0, 500, 240]]}, "3x3"),
    ({"width": 640, "height": 480, "K": K.tolist(), "dist": [0.1, 0.2, 0.3]}, "0, 4, 5, 8"),
    ({"width": 320, "height": 240, "K": K.tolist()}, "outside the 320x240 image"),
    ({"width": 640.5, "height": 480, "K": K.tolist()}, "positive integers"),
    ({"width": 640, "height": 480, "K": [[-5, 0, 320], [0, 505, 240], [0, 0, 1]]}, "positive"),
    ({"height": 480, "K": K.tolist()}, "missing"),
])
def test_camera_file_validation(tmp_path, bad, msg):
    (tmp_path / "c.json").write_text(json.dumps(bad))
    with pytest.raises(RobotError, match=msg):
        load_camera_file(tmp_path / "c.json")


def test_camera_file_errors(tmp_path):
    with pytest.raises(RobotError, match="not found"):
        load_camera_file(tmp_path / "none.yaml")
    (tmp_path / "c.txt").write_text("{}")
    with pytest.raises(RobotError, match=".yaml, .yml or .json"):
        load_camera_file(tmp_path / "c.txt")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(RobotError, match="cannot be parsed"):
        load_camera_file(tmp_path / "broken.json")
    with pytest.raises(RobotError):
        save_camera_file(tmp_path / "x.yaml", CameraInfo(10, 10, K, np.zeros(5)))
    assert not (tmp_path / "x.yaml").exists()
