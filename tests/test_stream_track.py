"""`stream --track`: stable track IDs in the JSON lines, one colour per track, `--follow`, bad options; and a rendered
moving sim sequence through AnyOKP + effnet_lite0."""
import itertools
import json

import cv2
import numpy as np
import pytest
from test_stream import DOT_OFFSETS, DOT_RGB, FPS, H, W, MarkerDetector, cli_args, read_lines

from anyokp import stream, viz

N = 30


def patch_positions(i: int) -> list[tuple[int, int]]:
    """Two patches: A (left) moves down, B (right) moves up; their vertical order, and so the detector's
    instance order (raster order of the patches), swaps half way."""
    return [(20, 30 + 4 * i), (200, 150 - 4 * i)]


def crossing_frame(i: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    img = rng.integers(0, 70, (H, W, 3)).astype(np.uint8)
    for x, y in patch_positions(i):
        img[y: y + 40, x: x + 40] = 255
        for k, (dx, dy) in enumerate(DOT_OFFSETS):
            img[y + dy - 3: y + dy + 4, x + dx - 3: x + dx + 4] = DOT_RGB[k]
    return img


@pytest.fixture(scope="module")
def crossing_video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "crossing.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    for i in range(N):
        vw.write(cv2.cvtColor(crossing_frame(i), cv2.COLOR_RGB2BGR))
    vw.release()
    return path


def ids_by_patch(rec):
    """(track id, detection id) of the left patch A and the right patch B in one JSON line."""
    out = {}
    for inst in rec["instances"]:
        u = np.mean([kp["u"] for kp in inst["keypoints"]])
        out["A" if u < 120 else "B"] = (inst["track_id"], inst["id"])
    return out["A"], out["B"]


def test_track_ids_stay_while_detection_order_swaps(crossing_video, tmp_path):
    out = tmp_path / "det.jsonl"
    assert stream.run(cli_args("--source", str(crossing_video), "--json-out", str(out), "--track"), MarkerDetector(), None) == 0
    lines = read_lines(out)
    assert len(lines) == N and all("lost" in r and r["track_ms"] >= 0 for r in lines)
    assert all({"track_id", "age", "missed"} <= set(i) for r in lines for i in r["instances"])
    assert [i["track_id"] for i in lines[0]["instances"]] == [None, None]  # confirmed on the 2nd sighting
    (a, da0), (b, db0) = ids_by_patch(lines[1])
    assert {a, b} == {0, 1}
    for r in lines[1:]:
        (ta, _), (tb, _) = ids_by_patch(r)
        assert (ta, tb) == (a, b)
        assert [i["age"] for i in r["instances"]] == [r["frame"] + 1] * 2 and all(i["missed"] == 0 for i in r["instances"])
    (_, da), (_, db) = ids_by_patch(lines[-1])
    assert (da, db) == (db0, da0)  # without tracking, the instance ids swapped


class Board:
    """Stands in for the MJPEG server: keeps what was published."""

    def __init__(self):
        self.items = []

    def publish(self, img, rec):
        self.items.append((img, rec))


def test_follow_draws_only_that_track_in_its_colour(crossing_video):
    board = Board()
    cfg = stream._track_config(cli_args("--source", "x", "--track"))
    src = stream.open_source(str(crossing_video))
    try:
        stream.run_stream(src, MarkerDetector(), None, server=board, status_every=0, track=cfg, follow=1)
    finally:
        src.close()
    img, rec = board.items[10]
    followed = [i for i in rec["instances"] if i["track_id"] == 1]
    other = [i for i in rec["instances"] if i["track_id"] != 1]
    assert len(followed) == 1 and len(other) == 1
    def box(inst, pad=12):
        us, vs = [k["u"] for k in inst["keypoints"]], [k["v"] for k in inst["keypoints"]]
        return slice(max(int(min(vs)) - pad, 0), int(max(vs)) + pad), slice(max(int(min(us)) - pad, 0), int(max(us)) + pad)
    cap = cv2.VideoCapture(str(crossing_video))  # the frame as the stream decoded it
    for _ in range(11):
        ok, bgr = cap.read()
    cap.release()
    raw = bgr[..., ::-1]
    ys, xs = box(other[0])
    assert np.array_equal(img[ys, xs], raw[ys, xs])  # the other track is not drawn
    ys, xs = box(followed[0], pad=30)
    drawn = img[ys, xs].reshape(-1, 3)
    assert (np.abs(drawn.astype(int) - viz.instance_color(1)).sum(axis=1) == 0).sum() > 20  # edges/label in T1's colour


def test_draw_detection_colours_follow_track_ids():
    det = MarkerDetector().detect(crossing_frame(3), None)
    a = viz.draw_detection(crossing_frame(3), det, track_ids=[4, None])
    b = viz.draw_detection(crossing_frame(3), det)
    col4 = np.array(viz.instance_color(4))
    assert (np.abs(a.astype(int) - col4).sum(axis=2) == 0).sum() > 20 and not np.array_equal(a, b)
    with pytest.raises(Exception, match="track ids"):
        viz.draw_detection(crossing_frame(3), det, track_ids=[1])


def test_bad_track_options_exit_2(crossing_video, tmp_path, capsys):
    for bad, msg in ((["--follow", "1"], "--follow needs --track"), (["--track", "--follow", "-1"], "track ID"),
                     (["--track", "--track-smooth", "1.5"], "smooth"), (["--track", "--track-max-missed", "-2"], "max_missed")):
        rc = stream.run(cli_args("--source", str(crossing_video), "--json-out", str(tmp_path / "x.jsonl"), *bad),
                        MarkerDetector(), None)
        err = capsys.readouterr().err
        assert rc == 2 and msg in err and "Traceback" not in err, err
    assert not (tmp_path / "x.jsonl").exists()


@pytest.mark.slow
def test_rendered_moving_sequence_keeps_track_ids(tmp_path):
    """A moving sim sequence (2 screwdrivers sliding, one passing behind the other, the camera moving) as a lossless
    video through `stream --track` with AnyOKP + effnet_lite0: each GT instance keeps one track ID."""
    import timm  # noqa: F401  (before any MuJoCo EGL context)

    from anyokp import AnyOKP, Prototypes

    okp = AnyOKP(backbone="effnet_lite0")
    from sim_scenes.dataset import write_support
    from sim_scenes.objects import get_object
    from sim_scenes.sequences import render_moving

    obj = get_object("screwdriver")
    write_support(obj, tmp_path, seed=12)
    sup = json.loads((tmp_path / "support.json").read_text())
    vis = np.asarray(sup["visible"], bool)
    srgb = cv2.imread(str(tmp_path / "support.png"))[..., ::-1]
    okp.learn(np.ascontiguousarray(srgb), np.asarray(sup["keypoints"])[vis],
              names=[n for n, v in zip(sup["names"], vis) if v]).save(tmp_path / "s.okp")
    kept = np.flatnonzero(vis)
    video, gts = tmp_path / "moving.mkv", []
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (640, 480))
    for rgb, fj in itertools.islice(render_moving(obj, seed=5, frames=40, n_instances=2), 8):
        vw.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        gts.append({i["instance"]: np.asarray(i["keypoints"])[kept] for i in fj["instances"]})
    vw.release()
    out = tmp_path / "det.jsonl"
    args = cli_args("--source", str(video), "--json-out", str(out), "--track")
    assert stream.run(args, okp, Prototypes.load(tmp_path / "s.okp")) == 0
    lines = read_lines(out)
    assert len(lines) == 8
    pairs = {}  # GT instance -> track ids it was matched to
    for r, gt in zip(lines, gts):
        for inst in r["instances"]:
            if inst["track_id"] is None:
                continue
            uv = {k["k"]: (k["u"], k["v"]) for k in inst["keypoints"]}
            dist = {g: np.median([np.hypot(*(np.subtract(uv[k], p[k]))) for k in uv]) for g, p in gt.items()}
            g = min(dist, key=dist.get)
            if dist[g] < 32:
                pairs.setdefault(g, []).append(inst["track_id"])
    assert len(pairs) == 2, pairs
    assert all(len(v) >= 5 and len(set(v)) == 1 for v in pairs.values()), pairs  # found in most frames, one ID each
    assert len({v[0] for v in pairs.values()}) == 2


def test_json_line_lists_recovered_and_split_instances_after_the_detected_ones():
    """The line's instances are the tracker's: a track that recovered its instance from ungrouped candidates shows
    it with recovered: true (after the detected ones), so a consumer sees every tracked instance of the frame."""
    from anyokp.track import Tracker
    from anyokp.types import Detection, Instance

    names = ["a", "b", "c"]
    tr = Tracker(3)
    def pts(x, y):
        return {0: (x, y), 1: (x + 20.0, y), 2: (x, y + 20.0)}
    def det(both: bool, t: int) -> Detection:
        a, b = Instance(pts(50.0 + t, 50.0), 0.9), Instance(pts(200.0 - t, 60.0), 0.8)
        c = np.array([(k, u, v, 0.7) for i in (a, b) for k, (u, v) in i.keypoints.items()])
        return Detection([a, b] if both else [a], c, 320, 240, names, "test")
    for t in range(3):
        tr.update(det(True, t))
    d = det(False, 3)
    rec = stream.frame_record(stream.Frame(3, np.zeros((240, 320, 3), np.uint8), 0.0, 0.0), d, 1.0, 1.0, 0, tr.update(d), 0.1)
    assert [(i["track_id"], i["recovered"]) for i in rec["instances"]] == [(0, False), (1, True)]
    assert rec["instances"][1]["keypoints"][0] == {"k": 0, "name": "a", "u": 197.0, "v": 60.0, "score": 0.7}
    assert rec["lost"] == [] and len(d.instances) == 1  # the detection itself is left as it was
