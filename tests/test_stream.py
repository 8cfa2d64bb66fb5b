"""The live stream: JSON lines per frame, dropping instead of lagging, MJPEG server, bad and lost sources, signals."""
import argparse
import json
import os
import signal
import threading
import time
import urllib.request

import cv2
import numpy as np
import pytest

from anyokp import stream
from anyokp.mjpeg import BOUNDARY, MJPEGServer
from anyokp.types import Detection, Instance

# Keypoint identity k is a dot of this colour (BGR-safe saturated RGB) on a white patch; patches are instances.
DOT_RGB = np.array([(255, 0, 0), (0, 200, 0), (0, 0, 255)], np.uint8)
DOT_OFFSETS = np.array([(8, 8), (30, 10), (18, 30)])
W, H, FPS = 320, 240, 30.0


def n_instances(i: int) -> int:
    return 2 if i < 15 else 3


def synthetic_frame(i: int) -> np.ndarray:
    """Frame i: textured dark background, `n_instances(i)` white 40x40 patches with 3 coloured dots, moving right."""
    rng = np.random.default_rng(7)
    img = rng.integers(0, 70, (H, W, 3)).astype(np.uint8)
    for j in range(n_instances(i)):
        x, y = 10 + 95 * j + 2 * i % 40, 40 + 60 * (j % 2)
        img[y : y + 40, x : x + 40] = 255
        for k, (dx, dy) in enumerate(DOT_OFFSETS):
            img[y + dy - 3 : y + dy + 4, x + dx - 3 : x + dx + 4] = DOT_RGB[k]
    return img


def write_video(path, n: int) -> None:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    assert vw.isOpened()
    for i in range(n):
        vw.write(cv2.cvtColor(synthetic_frame(i), cv2.COLOR_RGB2BGR))
    vw.release()


class MarkerDetector:
    """A stand-in for AnyOKP: dots of colour k are keypoint k, each white patch is one instance."""

    def __init__(self, delay_s: float = 0.0) -> None:
        self.delay_s = delay_s

    def detect(self, rgb, protos) -> Detection:
        if self.delay_s:
            time.sleep(self.delay_s)
        patch = (rgb.max(axis=2) > 150).astype(np.uint8)
        n, labels = cv2.connectedComponents(patch)
        insts = {}
        for k, col in enumerate(DOT_RGB):
            near = (np.abs(rgb.astype(int) - col).sum(axis=2) < 120).astype(np.uint8)
            m, lab, stats, cents = cv2.connectedComponentsWithStats(near)
            for c in range(1, m):
                if stats[c, cv2.CC_STAT_AREA] >= 9:
                    u, v = cents[c]
                    owner = labels[int(round(v)), int(round(u))]
                    insts.setdefault(owner, {})[k] = (float(u), float(v))
        out = [Instance(kps, 1.0, id=i) for i, (_, kps) in enumerate(sorted(insts.items())) if len(kps) >= 2]
        return Detection(out, np.zeros((0, 4)), rgb.shape[1], rgb.shape[0], ["a", "b", "c"], "markers")


def cli_args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    stream.add_arguments(p)
    return p.parse_args(["--prototypes", "unused.okp", "--status-every", "0.5", *argv])


def read_lines(path):
    return [json.loads(line) for line in open(path, encoding="utf-8")]


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "scene.avi"
    write_video(path, 30)
    return path


def test_marker_detector_finds_the_patches():
    det = MarkerDetector().detect(synthetic_frame(20), None)
    assert len(det.instances) == 3 and all(len(i.keypoints) == 3 for i in det.instances)


def test_file_every_frame_one_json_line_each(video, tmp_path, capsys):
    out, vid = tmp_path / "det.jsonl", tmp_path / "ann.mp4"
    rc = stream.run(cli_args("--source", str(video), "--json-out", str(out), "--video-out", str(vid)), MarkerDetector(), None)
    assert rc == 0
    lines = read_lines(out)
    assert [r["frame"] for r in lines] == list(range(30))
    assert [len(r["instances"]) for r in lines] == [n_instances(i) for i in range(30)]
    assert all(r["dropped"] == 0 and r["latency_ms"] >= r["detect_ms"] >= 0 for r in lines)
    assert lines[0]["instances"][0]["keypoints"][0]["name"] == "a" and lines[0]["width"] == W
    assert abs(lines[3]["pos_s"] - 3 / FPS) < 1e-6
    cap = cv2.VideoCapture(str(vid))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 30
    cap.release()
    assert not list(tmp_path.glob(".*partial*"))
    err = capsys.readouterr().err
    assert "end of file: 30 frames processed, 0 dropped" in err
    # an existing output is refused without --overwrite, and left as it was
    rc = stream.run(cli_args("--source", str(video), "--json-out", str(out)), MarkerDetector(), None)
    assert rc == 2 and "already exists" in capsys.readouterr().err
    assert len(read_lines(out)) == 30


def test_realtime_slow_detector_drops_frames_latency_bounded(video, tmp_path, capsys):
    out = tmp_path / "det.jsonl"
    delay = 0.1  # 10 fps detector on a 30 fps file
    rc = stream.run(cli_args("--source", str(video), "--realtime", "--json-out", str(out)), MarkerDetector(delay), None)
    assert rc == 0
    lines = read_lines(out)
    assert 4 <= len(lines) <= 15
    assert lines[-1]["dropped"] > 0 and lines[-1]["frame"] >= 25
    lat = [r["latency_ms"] for r in lines]
    # no build-up (processing all 30 frames would end 2 s late): a frame waits for at most one detection
    assert max(lat) < 1000 * (3 * delay + 0.1), lat
    assert np.mean(lat[-3:]) < np.mean(lat[:3]) + 150
    for r in lines:
        assert len(r["instances"]) == n_instances(r["frame"])
    assert "dropped" in capsys.readouterr().err


def test_max_fps_throttles_and_bad_options_are_refused(video, tmp_path, capsys):
    out = tmp_path / "det.jsonl"
    t0 = time.perf_counter()
    rc = stream.run(cli_args("--source", str(video), "--json-out", str(out), "--max-fps", "60"), MarkerDetector(), None)
    assert rc == 0 and time.perf_counter() - t0 >= 29 / 60  # every frame, at most 60 per second
    assert len(read_lines(out)) == 30
    for bad, msg in ((["--video-out", str(tmp_path / "a.gif")], "use a .mp4"), (["--max-fps", "0"], "positive"),
                     (["--video-out", str(tmp_path / "no" / "a.mp4")], "does not exist")):
        capsys.readouterr()
        rc = stream.run(cli_args("--source", str(video), "--json-out", str(tmp_path / "x.jsonl"), *bad), MarkerDetector(), None)
        assert rc == 2 and msg in capsys.readouterr().err
    assert not (tmp_path / "x.jsonl").exists()


class FakeCamera:
    """A capture that yields frames at `fps` and fails after `n` frames (a camera unplugged mid-stream)."""

    def __init__(self, n: int, fps: float = 100.0) -> None:
        self.n, self.dt, self.i = n, 1.0 / fps, 0

    def isOpened(self):
        return True

    def read(self):
        time.sleep(self.dt)
        if self.i >= self.n:
            return False, None
        self.i += 1
        return True, cv2.cvtColor(synthetic_frame(self.i % 30), cv2.COLOR_RGB2BGR)

    def get(self, prop):
        return 0.0

    def release(self):
        pass


class Unopened(FakeCamera):
    def isOpened(self):
        return False


def test_live_camera_lost_reconnects_then_gives_up(tmp_path):
    opened = []

    def opener(kind, target):
        opened.append(kind)
        return FakeCamera(200) if len(opened) == 1 else (FakeCamera(20) if len(opened) == 2 else Unopened(0))

    src = stream.open_source("0", reconnects=2, reconnect_delay=0.05, opener=opener, log=open(os.devnull, "w"))
    out = tmp_path / "det.jsonl"
    sink, vid = stream.JsonLines(str(out)), stream.VideoOut(str(tmp_path / "ann.avi"), 100.0)
    summ = stream.run_stream(src, MarkerDetector(0.04), None, json_out=sink, video_out=vid, status_every=0)
    src.close()
    sink.close()
    vid.close()
    assert opened == ["camera"] * 4  # first open, one successful reconnect, two failed attempts
    assert src.reconnected == 1
    assert summ.error and "camera 0 disconnected and 2 reconnect attempts failed" in summ.error
    lines = read_lines(out)
    assert len(lines) == summ.processed > 5
    assert summ.dropped > 0 and max(summ.latencies_ms) < 300  # no drops would mean ~1.8 s by the end
    # the annotated video is complete up to the loss: dropped frames hold the previous drawing
    cap = cv2.VideoCapture(str(tmp_path / "ann.avi"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == lines[-1]["frame"] - lines[0]["frame"] + 1
    cap.release()


def test_bad_sources_exit_1_with_message(tmp_path, capsys):
    rc = stream.run(cli_args("--source", str(tmp_path / "missing.mp4")), MarkerDetector(), None)
    assert rc == 1 and "not found" in capsys.readouterr().err
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all")
    rc = stream.run(cli_args("--source", str(junk)), MarkerDetector(), None)
    assert rc == 1 and "cannot be opened" in capsys.readouterr().err
    with MJPEGServer(0) as srv:
        port = srv.port  # a port that was free and is now closed again
    url = f"http://127.0.0.1:{port}/stream.mjpg"
    rc = stream.run(cli_args("--source", url, "--reconnects", "1", "--reconnect-delay", "0.05"), MarkerDetector(), None)
    err = capsys.readouterr().err
    assert rc == 1 and f"URL {url} cannot be opened after 2 attempts" in err


def _get(url: str, timeout: float = 5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.status, r.headers.get("Content-Type"), r.read()


def test_mjpeg_server_routes():
    img = synthetic_frame(3)
    with MJPEGServer(0) as srv:
        assert srv.host == "127.0.0.1"
        srv.publish(img, {"frame": 3, "instances": []})
        status, ctype, body = _get(srv.url)
        assert status == 200 and ctype.startswith("text/html") and b"/stream.mjpg" in body
        status, ctype, body = _get(srv.url + "latest.json")
        assert ctype == "application/json" and json.loads(body) == {"frame": 3, "instances": []}
        with urllib.request.urlopen(srv.url + "stream.mjpg", timeout=5) as r:
            assert r.headers.get("Content-Type") == f"multipart/x-mixed-replace; boundary={BOUNDARY}"
            assert r.readline().strip() == f"--{BOUNDARY}".encode()
            heads = {}
            while (line := r.readline().strip()):
                key, val = line.decode().split(":", 1)
                heads[key.lower()] = val.strip()
            assert heads["content-type"] == "image/jpeg"
            jpeg = r.read(int(heads["content-length"]))
        frame = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        assert frame.shape == img.shape
        small = [cv2.resize(a, (W // 8, H // 8), interpolation=cv2.INTER_AREA).astype(int) for a in (frame, img)]
        assert np.abs(small[0] - small[1]).mean() < 6  # the same picture, up to JPEG noise
        with pytest.raises(urllib.error.HTTPError):
            _get(srv.url + "nothing")


def test_serve_while_streaming_and_sigterm_stops_cleanly(tmp_path, capsys):
    video = tmp_path / "long.avi"
    write_video(video, 150)  # 5 s in real time: SIGTERM comes long before the end
    out = tmp_path / "det.jsonl"
    with MJPEGServer(0) as probe:
        port = probe.port
    got = {}

    def watch_then_terminate():
        deadline = time.time() + 4.0
        while time.time() < deadline and "frame" not in got.get("latest", {}):
            time.sleep(0.05)
            try:
                got["latest"] = json.loads(_get(f"http://127.0.0.1:{port}/latest.json")[2])
            except OSError:
                pass  # not serving yet
        os.kill(os.getpid(), signal.SIGTERM)

    def ignore(*_):  # harmless if the SIGTERM came after the stream was over
        pass

    mine = signal.signal(signal.SIGTERM, ignore)
    try:
        t = threading.Thread(target=watch_then_terminate)
        t.start()
        args = cli_args("--source", str(video), "--realtime", "--json-out", str(out), "--serve", str(port))
        rc = stream.run(args, MarkerDetector(0.05), None)
        t.join()
        restored = signal.getsignal(signal.SIGTERM)
    finally:
        signal.signal(signal.SIGTERM, mine)
    assert rc == 0
    lines = read_lines(out)
    assert 0 < len(lines) < 100
    assert got["latest"]["frame"] in [r["frame"] for r in lines]
    assert len(got["latest"]["instances"]) == n_instances(got["latest"]["frame"])
    assert "stopped by SIGTERM" in capsys.readouterr().err
    assert restored is ignore  # run() put the previous handler back


@pytest.mark.slow
def test_url_source_lost_mid_stream_exits_1_keeping_lines(tmp_path, capsys):
    srv = MJPEGServer(0)
    feeding = threading.Event()

    def feed():
        i = 0
        while not feeding.is_set():
            srv.publish(synthetic_frame(i % 30))
            i += 1
            time.sleep(1 / 30)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    threading.Timer(1.5, lambda: (feeding.set(), srv.close())).start()
    out = tmp_path / "det.jsonl"
    url = f"http://127.0.0.1:{srv.port}/stream.mjpg"
    args = cli_args("--source", url, "--json-out", str(out), "--reconnects", "2", "--reconnect-delay", "0.1")
    rc = stream.run(args, MarkerDetector(0.02), None)
    err = capsys.readouterr().err
    assert rc == 1 and "disconnected and 2 reconnect attempts failed" in err
    lines = read_lines(out)
    assert len(lines) > 10
    assert all(len(r["instances"]) in (2, 3) for r in lines)  # the feed's frames, through JPEG and FFmpeg


def test_cli_wiring_reports_a_missing_prototypes_file(video, tmp_path, capsys):
    from anyokp.__main__ import main as anyokp_main

    rc = anyokp_main(["stream", "--prototypes", str(tmp_path / "none.okp"), "--source", str(video)])
    assert rc == 2 and "none.okp" in capsys.readouterr().err


@pytest.mark.slow
def test_sim_video_through_anyokp(tmp_path, capsys):
    """A lossless video rendered from the sim (2 drills, camera moving) streamed through AnyOKP + effnet_lite0."""
    import timm  # noqa: F401  (timm pulls in triton; importing it after a MuJoCo EGL context exists segfaults)

    from anyokp import AnyOKP, Prototypes

    okp = AnyOKP(backbone="effnet_lite0")  # the model before any GL context, see above
    from sim_scenes.render import Renderer, project_keypoints
    from sim_scenes.scene import SceneConfig, build_scene, orbit_pose, support_camera_pose

    w, h = 640, 480
    sup = build_scene(SceneConfig(object="drill", n_instances=1, support=True, with_robot=False))
    sup.settle()
    sup.set_survey_camera(support_camera_pose(sup))
    with Renderer(sup, w, h) as r:
        srgb = r.rgb("survey")
        kp = project_keypoints(sup, "survey", w, h, renderer=r)[0]
    okp.learn(srgb, kp["uv"], names=list(sup.object_model.keypoint_names)).save(tmp_path / "drill.okp")
    # instances face the robot (world +x of the workspace) like the support view faces its camera
    scene = build_scene(SceneConfig(object="drill", n_instances=2, seed=3, yaw_range_deg=25, with_robot=False))
    scene.settle()
    centre = np.mean([scene.instance_pose(i)[:3, 3] for i in scene.target_indices()], axis=0)
    video, frames = tmp_path / "sim.mkv", []
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (w, h))  # lossless
    with Renderer(scene, w, h) as r:
        for az in (-20.0, -15.0, -10.0, -5.0):
            scene.set_survey_camera(orbit_pose(centre, az, 55.0, 0.6))
            frames.append(r.rgb("survey"))
            vw.write(cv2.cvtColor(frames[-1], cv2.COLOR_RGB2BGR))
    vw.release()
    protos = Prototypes.load(tmp_path / "drill.okp")
    out = tmp_path / "det.jsonl"
    args = cli_args("--source", str(video), "--json-out", str(out), "--video-out", str(tmp_path / "ann.mp4"))
    assert stream.run(args, okp, protos) == 0
    lines = read_lines(out)
    assert [r["frame"] for r in lines] == [0, 1, 2, 3]
    assert all(r["backbone"] == "effnet_lite0" and r["latency_ms"] > 0 for r in lines)
    # the stream reports exactly what the model finds on the frame
    direct = okp.detect(frames[0], protos).to_json()["instances"]
    assert lines[0]["instances"] == json.loads(json.dumps(direct))
    counts = [len(r["instances"]) for r in lines]
    assert counts == [len(okp.detect(f, protos).instances) for f in frames]
    assert counts.count(2) >= 3 and max(counts) <= 3, counts
    assert "end of file: 4 frames processed, 0 dropped" in capsys.readouterr().err
