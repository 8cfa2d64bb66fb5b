"""The annotator's HTTP handlers: static page, loopback-only Host/Origin, save (format, atomicity, overwrite rules),
opening JSON/COCO, GrabCut, query upload, "Try", and the CLI's bad-input exit codes."""
from __future__ import annotations

import base64
import http.client
import io
import json
import re
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from anyokp.annotate import AnnotatorServer, live_grabber, serve
from anyokp.annotate_session import AnnotationSession, encode_png
from anyokp.annotations import load_support_keypoints
from anyokp.errors import AnyOKPError
from anyokp.imageio import load_rgb

W, H = 160, 120


def _noise(seed: int = 0, w: int = W, h: int = H) -> np.ndarray:
    return (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)


@pytest.fixture
def image(tmp_path) -> Path:
    p = tmp_path / "support.png"
    cv2.imwrite(str(p), _noise()[..., ::-1])
    return p


def _request(srv: AnnotatorServer, method: str, path: str, body: bytes | dict | None = None,
             headers: dict | None = None) -> tuple[int, dict, bytes]:
    host, port = srv.url.split("//")[1].rstrip("/").split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=60)
    data = json.dumps(body).encode() if isinstance(body, dict) else body
    conn.request(method, path, body=data, headers=headers or {})
    r = conn.getresponse()
    out = (r.status, {k.lower(): v for k, v in r.getheaders()}, r.read())
    conn.close()
    return out


def _server(image, out, keypoints=None, **kw) -> AnnotatorServer:
    return AnnotatorServer(AnnotationSession(image, out, keypoints, **kw), port=0)


def test_page_assets_and_security_headers(image, tmp_path):
    with _server(image, tmp_path / "out.json") as srv:
        st, hd, body = _request(srv, "GET", "/")
        assert st == 200 and b'src="/annotate.js"' in body
        assert "connect-src 'self'" in hd["content-security-policy"] and "default-src 'none'" in hd["content-security-policy"]
        for asset, ctype in (("/annotate.js", "text/javascript"), ("/annotate.css", "text/css")):
            st, hd, body = _request(srv, "GET", asset)
            assert st == 200 and hd["content-type"].startswith(ctype) and len(body) > 500
        # every asset is local: no absolute URL to another host in the page's files
        for asset in ("/", "/annotate.js", "/annotate.css"):
            text = _request(srv, "GET", asset)[2].decode()
            assert "http://" not in text and "https://" not in text and "//cdn" not in text
        assert _request(srv, "GET", "/../annotate.py")[0] == 404
        assert _request(srv, "GET", "/web/annotate.js")[0] == 404
        st, _, png = _request(srv, "GET", "/api/image.png")
        assert st == 200 and np.array_equal(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1], _noise())
        st, _, body = _request(srv, "GET", "/api/state")
        state = json.loads(body)
        assert (state["width"], state["height"], state["keypoints"], state["has_mask"]) == (W, H, [], False)


@pytest.mark.parametrize("headers", [{"Host": "evil.example:80"}, {"Host": "192.168.1.5"},
                                     {"Origin": "http://evil.example"}, {"Origin": "http://127.0.0.1:1"}])
def test_non_loopback_host_or_origin_is_refused(image, tmp_path, headers):
    out = tmp_path / "out.json"
    with _server(image, out) as srv:
        port = srv.url.rstrip("/").rsplit(":", 1)[1]
        hd = {"Host": f"127.0.0.1:{port}"} | headers
        assert _request(srv, "GET", "/api/state", headers=hd)[0] == 403
        st, _, body = _request(srv, "POST", "/api/save", {"names": ["a", "b"], "keypoints": [[1, 1], [2, 2]]},
                               headers=hd | {"Content-Type": "application/json"})
        assert st == 403 and "refused" in json.loads(body)["error"]
        assert not out.exists()
        ok = {"Host": f"localhost:{port}", "Origin": f"http://localhost:{port}"}
        assert _request(srv, "GET", "/api/state", headers=ok)[0] == 200


def test_save_writes_what_learn_reads_with_mask(image, tmp_path):
    out = tmp_path / "support.json"
    mask = np.zeros((H, W), np.uint8)
    mask[20:90, 30:120] = 255
    b64 = "data:image/png;base64," + base64.b64encode(encode_png(mask)).decode()
    with _server(image, out) as srv:
        st, _, body = _request(srv, "POST", "/api/save", {"names": ["tip", " handle "], "keypoints": [[10.25, 20.5], [159, 119]],
                                                          "mask": b64})
        assert st == 200, body
        res = json.loads(body)
        assert res["closing"] is True and srv.wait_saved(1) == out
    ann = load_support_keypoints(out)
    assert ann.names == ["tip", "handle"]
    np.testing.assert_allclose(ann.keypoints, [[10.25, 20.5], [159, 119]])
    assert ann.mask == tmp_path / "support_mask.png" and res["mask"] == str(ann.mask)
    assert np.array_equal(load_rgb(ann.mask)[..., 0] > 127, mask > 0)  # exactly how `learn` reads it
    assert json.loads(out.read_text())["image"] == "support.png"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["support.json", "support.png", "support_mask.png"]  # no temp left


def test_an_array_image_for_onboarding(tmp_path):
    out = tmp_path / "view0.json"
    with AnnotatorServer(AnnotationSession(_noise(2), out), port=0) as srv:  # a camera frame, no file
        state = json.loads(_request(srv, "GET", "/api/state")[2])
        assert (state["width"], state["height"], state["image"]) == (W, H, "support image")
        assert _request(srv, "POST", "/api/save", {"names": ["a", "b"], "keypoints": [[1, 1], [2, 2]]})[0] == 200
    assert "image" not in json.loads(out.read_text()) and load_support_keypoints(out).names == ["a", "b"]


@pytest.mark.parametrize("body, msg", [
    ({"names": ["a"], "keypoints": [[1, 1]]}, "at least 2"),
    ({"names": ["a", "a"], "keypoints": [[1, 1], [2, 2]]}, "two keypoints are named 'a'"),
    ({"names": ["a", ""], "keypoints": [[1, 1], [2, 2]]}, "has no name"),
    ({"names": ["a", "b"], "keypoints": [[1, 1], [W, 2]]}, "outside the 160x120 image"),
    ({"names": ["a", "b"], "keypoints": [[1, 1], [2, "x"]]}, "number pairs"),
    ({"names": ["a"], "keypoints": [[1, 1], [2, 2]]}, "one name per keypoint"),
    ({"names": ["a", "b"], "keypoints": [[1, 1], [2, 2]], "mask": "!!"}, "base64"),
    ({"names": ["a", "b"], "keypoints": [[1, 1], [2, 2]], "mask": base64.b64encode(b"junk").decode()}, "mask cannot be read"),
])
def test_bad_save_is_one_message_and_writes_nothing(image, tmp_path, body, msg):
    out = tmp_path / "out.json"
    with _server(image, out) as srv:
        st, _, resp = _request(srv, "POST", "/api/save", body)
        assert st == 400 and msg in json.loads(resp)["error"]
        st, _, resp = _request(srv, "POST", "/api/save", b"{not json")
        assert st == 400 and "not JSON" in json.loads(resp)["error"]
        assert _request(srv, "GET", "/api/state")[0] == 200  # still serving
        assert srv.wait_saved(0) is None
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["support.png"]


def test_existing_output_is_kept_unless_loaded_or_asked(image, tmp_path):
    out = tmp_path / "theirs.json"
    out.write_text('{"keep": "me"}\n')
    good = {"names": ["a", "b"], "keypoints": [[1, 1], [2, 2]]}
    with _server(image, out) as srv:
        st, _, resp = _request(srv, "POST", "/api/save", good)
        assert st == 409 and json.loads(resp)["needs_overwrite"] is True and "Overwrite" in json.loads(resp)["error"]
        assert out.read_text() == '{"keep": "me"}\n'
        assert _request(srv, "POST", "/api/save", good | {"overwrite": True})[0] == 200
    assert load_support_keypoints(out).names == ["a", "b"]
    # editing a file: --keypoints X --out X overwrites X, and the page starts from its keypoints and mask
    mask = np.zeros((H, W), np.uint8)
    mask[5:50, 5:60] = 255
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    out.write_text(json.dumps({"names": ["x", "y"], "keypoints": [[3, 4], [50, 60]], "mask": "m.png"}))
    with _server(image, out, out) as srv:
        state = json.loads(_request(srv, "GET", "/api/state")[2])
        assert state["names"] == ["x", "y"] and state["keypoints"] == [[3, 4], [50, 60]] and state["has_mask"]
        st, _, png = _request(srv, "GET", "/api/mask.png")
        assert np.array_equal(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE) > 127, mask > 0)
        b64 = base64.b64encode(encode_png(mask)).decode()
        assert _request(srv, "POST", "/api/save", {"names": ["x", "z"], "keypoints": [[3, 4], [9, 9]], "mask": b64})[0] == 200
    ann = load_support_keypoints(out)
    assert ann.names == ["x", "z"] and ann.mask == tmp_path / "m.png"  # the loaded mask file is reused
    # CLI-level --overwrite allows it too
    # a mask file that exists and was not opened is kept too
    (tmp_path / "fresh_mask.png").write_bytes(b"theirs")
    with _server(image, tmp_path / "fresh.json") as srv:
        st, _, resp = _request(srv, "POST", "/api/save", good | {"mask": base64.b64encode(encode_png(mask)).decode()})
        assert st == 409 and "fresh_mask.png" in json.loads(resp)["error"]
        assert not (tmp_path / "fresh.json").exists() and (tmp_path / "fresh_mask.png").read_bytes() == b"theirs"
    other = tmp_path / "other.json"
    other.write_text("{}")
    with _server(image, other, overwrite=True) as srv:
        assert _request(srv, "POST", "/api/save", good)[0] == 200


def test_open_support_json_and_coco(image, tmp_path):
    coco = {"images": [{"id": 1}], "categories": [{"id": 1, "keypoints": ["tip", "mid", "end"]}],
            "annotations": [{"image_id": 1, "category_id": 1, "keypoints": [10, 20, 2, 0, 0, 0, 30.5, 40, 1]}]}
    with _server(image, tmp_path / "out.json") as srv:
        st, _, body = _request(srv, "POST", "/api/open", json.dumps(coco).encode(), {"X-Filename": "c.json"})
        assert st == 200 and json.loads(body) == {"names": ["tip", "end"], "keypoints": [[10.0, 20.0], [30.5, 40.0]]}
        st, _, body = _request(srv, "POST", "/api/open", b'{"names": ["a"], "keypoints": [[1, 2]]}')
        assert st == 200 and json.loads(body)["names"] == ["a"]
        for bad, msg in ((b"\x89PNG", "not a JSON file"), (b'{"names": ["a", "b"], "keypoints": [[1, 2]]}', "2 names for 1"),
                         (b"[1, 2]", "must hold a JSON object")):
            st, _, body = _request(srv, "POST", "/api/open", bad, {"X-Filename": "k.json"})
            assert st == 400 and msg in json.loads(body)["error"], body
            assert "/tmp" not in json.loads(body)["error"]  # names the user's file, not the temp copy


def test_grabcut_box_finds_the_object(tmp_path):
    rng = np.random.default_rng(3)
    img = (rng.random((H, W, 3)) * 60).astype(np.uint8)  # dark noisy background
    truth = np.zeros((H, W), bool)
    truth[30:90, 40:120] = True
    img[truth] = (rng.random((int(truth.sum()), 3)) * 40 + np.array([200, 120, 30])).astype(np.uint8)
    p = tmp_path / "s.png"
    cv2.imwrite(str(p), img[..., ::-1])
    with _server(p, tmp_path / "out.json") as srv:
        st, hd, png = _request(srv, "POST", "/api/grabcut", {"box": [30, 20, 130, 100]})
        assert st == 200 and hd["content-type"] == "image/png"
        m = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE) > 127
        iou = (m & truth).sum() / (m | truth).sum()
        assert iou > 0.9, iou
        for box, msg in (([10, 10, 12, 12], "too small"), ([0, 0, W, H], "whole image"), (None, "x0, y0, x1, y1"),
                         ([1, 2, "a", 4], "x0, y0, x1, y1")):
            st, _, body = _request(srv, "POST", "/api/grabcut", {"box": box})
            assert st == 400 and msg in json.loads(body)["error"]


def test_grabcut_on_a_large_photo_works_on_a_reduced_crop():
    from anyokp.annotate_session import grabcut

    rng = np.random.default_rng(4)
    h, w = 1200, 1600
    img = (rng.random((h, w, 3)) * 60).astype(np.uint8)
    truth = np.zeros((h, w), bool)
    cv2.ellipse(truth.view(np.uint8), (800, 600), (420, 300), 15, 0, 360, 1, -1)
    img[truth] = (rng.random((int(truth.sum()), 3)) * 40 + np.array([40, 160, 210])).astype(np.uint8)
    box = [330, 250, 1270, 950]
    m = grabcut(img, box, max_side=300)  # the crop is ~1400 px across: segmented at 300 px, mask at full size
    assert m.shape == (h, w) and (m & truth).sum() / (m | truth).sum() > 0.9
    assert not m[:, :330].any() and not m[:, 1271:].any() and not m[:250].any() and not m[951:].any()


def test_bad_query_image_keeps_the_server(image, tmp_path):
    with _server(image, tmp_path / "out.json") as srv:
        for data in (b"", b"not an image", encode_png(_noise())[:200]):
            st, _, body = _request(srv, "POST", "/api/query", data)
            assert st == 400 and "query image cannot be read" in json.loads(body)["error"]
        st, _, body = _request(srv, "POST", "/api/try", {"names": ["a", "b"], "keypoints": [[1, 1], [5, 5]]})
        assert st == 400 and "no query image yet" in json.loads(body)["error"]
        st, _, body = _request(srv, "POST", "/api/try", {"names": ["a", "b"], "keypoints": [[1, 1], [5, 5]], "source": "live"})
        assert st == 400 and "no live source" in json.loads(body)["error"]
        st, _, body = _request(srv, "POST", "/api/query", encode_png(_noise(1, 64, 48)))
        assert st == 200 and json.loads(body) == {"width": 64, "height": 48}
        assert _request(srv, "POST", "/api/nothing", b"{}")[0] == 404


@pytest.mark.slow
def test_try_learns_the_clicks_and_draws_detections(tmp_path):
    from tests.photo_scenes import NAMES, query_scene, support_scene

    sup, kps = support_scene()
    p = tmp_path / "support.png"
    cv2.imwrite(str(p), sup[..., ::-1])
    query, gt = query_scene(3)
    frames = []

    def grab() -> np.ndarray:
        frames.append(1)
        return query

    with AnnotatorServer(AnnotationSession(p, tmp_path / "out.json", backbone="effnet_lite0", grab=grab), port=0) as srv:
        assert _request(srv, "POST", "/api/query", encode_png(query))[0] == 200
        body = {"names": NAMES, "keypoints": kps.tolist()}
        st, _, resp = _request(srv, "POST", "/api/try", body)
        assert st == 200, resp
        r = json.loads(resp)
        assert r["backbone"] == "effnet_lite0" and r["instances"] == len(gt) == len(r["detection"]["instances"])
        drawing = cv2.imdecode(np.frombuffer(base64.b64decode(r["image"].split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert drawing.shape[0] == query.shape[0] and drawing.shape[1] > query.shape[1]  # support | query, Fig. 8 style
        st, _, resp = _request(srv, "POST", "/api/try", body | {"source": "live"})
        assert st == 200 and json.loads(resp)["instances"] == len(gt) and frames == [1]
        # keypoints moved, same images: no backbone pass, and the same answer as without the feature cache
        moved = body | {"keypoints": (kps + [[3, -2], [0, 0], [0, 0], [0, 0]]).tolist()}
        okp = srv.session._model
        hits = okp._features.hits
        cached = json.loads(_request(srv, "POST", "/api/try", moved)[2])
        assert okp._features.hits == hits + 2  # support (learn) and query (detect) both from the cache
        del okp._features  # the model's own method again
        srv.session._protos_key = None
        fresh = json.loads(_request(srv, "POST", "/api/try", moved)[2])
        assert cached["detection"] == fresh["detection"]


def test_serve_blocks_until_saved(image, tmp_path):
    out = tmp_path / "s.json"
    urls: list[str] = []
    result: list = []
    t = threading.Thread(target=lambda: result.append(serve(image, out, port=0, on_ready=urls.append, log=io.StringIO())))
    t.start()
    while not urls and t.is_alive():
        t.join(0.05)
    assert t.is_alive() and urls[0].startswith("http://127.0.0.1:")
    host, port = urls[0].split("//")[1].rstrip("/").split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=10)
    conn.request("POST", "/api/save", json.dumps({"names": ["a", "b"], "keypoints": [[1, 1], [2, 2]]}))
    assert conn.getresponse().status == 200
    t.join(5)
    assert not t.is_alive() and result == [out] and load_support_keypoints(out).names == ["a", "b"]


@pytest.mark.parametrize("args, msg", [
    (["--image", "missing.png", "--out", "o.json"], "not found"),
    (["--image", "junk.png", "--out", "o.json"], "cannot be read"),
    (["--image", "support.png", "--out", "nodir/o.json"], "does not exist"),
    (["--image", "support.png", "--keypoints", "missing.json", "--out", "o.json"], "not found"),
    (["--image", "support.png", "--out", "o.json", "--port", "70000"], "not a TCP port"),
])
def test_cli_bad_input_is_one_line_exit_2(image, tmp_path, args, msg):
    (tmp_path / "junk.png").write_bytes(b"nope")
    r = subprocess.run([sys.executable, "-m", "anyokp", "annotate", *args], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1 and r.stdout == "", r.stderr
    assert not (tmp_path / "o.json").exists()


def test_cli_busy_port_is_one_line_exit_2(image, tmp_path):
    with _server(image, tmp_path / "x.json") as srv:
        port = srv.url.rstrip("/").rsplit(":", 1)[1]
        r = subprocess.run([sys.executable, "-m", "anyokp", "annotate", "--image", str(image), "--out", "o.json",
                            "--port", port], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot serve on 127.0.0.1" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _video(path: Path, n: int = 3) -> Path:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    for i in range(n):
        vw.write(np.full((H, W, 3), 40 * (i + 1), np.uint8))
    vw.release()
    return path


def test_live_grabber_reads_a_source_then_reports_its_end(tmp_path):
    grab, close = live_grabber(str(_video(tmp_path / "v.avi")))
    try:
        frames = [grab() for _ in range(3)]
        assert all(f.shape == (H, W, 3) for f in frames) and frames[0].mean() < frames[2].mean()
        with pytest.raises(AnyOKPError, match="gave no frame"):
            grab()
    finally:
        close()
    with pytest.raises(AnyOKPError, match="not found"):
        live_grabber(str(tmp_path / "missing.mp4"))


def test_cli_serves_until_saved_and_prints_only_the_result(image, tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "anyokp", "annotate", "--image", str(image), "--out", "s.json",
                             "--port", "0", "--source", str(_video(tmp_path / "v.avi")), "--json", "r.json"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = None
        for _ in range(50):
            line = proc.stderr.readline()
            m = re.search(r"open (http://127\.0\.0\.1:\d+/)", line)
            if m or not line:
                url = m and m.group(1)
                break
        assert url, "no URL on stderr"
        host, port = url.split("//")[1].rstrip("/").split(":")
        conn = http.client.HTTPConnection(host, int(port), timeout=10)
        conn.request("POST", "/api/save", json.dumps({"names": ["a", "b"], "keypoints": [[1, 1], [2, 2]]}))
        assert conn.getresponse().status == 200
        out, _ = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0 and json.loads(out) == {"keypoints": "s.json", "mask": None, "names": ["a", "b"]}
    assert json.loads((tmp_path / "r.json").read_text()) == json.loads(out)
    assert load_support_keypoints(tmp_path / "s.json").names == ["a", "b"]


_json_values = st.recursive(st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True)
                            | st.text(max_size=8), lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=3),
                            max_leaves=12)
_point = st.lists(st.one_of(st.floats(-5, 200), st.just(float("nan")), st.integers(-5, 200), st.text(max_size=2), st.none()),
                  min_size=1, max_size=3)
_bodies = st.fixed_dictionaries({}, optional={
    "names": st.one_of(_json_values, st.lists(st.one_of(st.text(max_size=4), st.integers()), max_size=4)),
    "keypoints": st.one_of(_json_values, st.lists(_point, max_size=4)),
    "mask": st.one_of(_json_values, st.text(alphabet="AB=+/", max_size=12)),
    "overwrite": _json_values})


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=_bodies)
@example(body={"names": ["a", " b"], "keypoints": [[1, 2], [3.5, 4]], "mask": None, "overwrite": 0})
def test_any_save_body_is_saved_or_one_error_and_nothing_written(tmp_path, body):
    d = Path(tempfile.mkdtemp(dir=tmp_path))
    out = d / "s.json"
    session = AnnotationSession(_noise(), out)
    try:
        res = session.save(body)
    except AnyOKPError as e:
        assert "\n" not in str(e) and str(e)
        assert list(d.iterdir()) == []
    else:
        assert load_support_keypoints(out).names == [n.strip() for n in body["names"]] and res["saved"] == str(out)
