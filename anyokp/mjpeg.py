"""A small MJPEG HTTP server so a person can watch annotated frames in a browser (standard library only).

Routes: `/` a plain page showing the stream, `/stream.mjpg` multipart/x-mixed-replace JPEG frames,
`/latest.json` the latest detection JSON. Binds to 127.0.0.1 unless told otherwise.
"""
from __future__ import annotations

import json
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np

from .errors import AnyOKPError

BOUNDARY = "anyokpframe"
_PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>AnyOKP stream</title>
<style>body{{background:#222;color:#ddd;font-family:sans-serif;margin:1em}}img{{max-width:100%}}</style></head>
<body><h3>AnyOKP stream: {title}</h3><img src="/stream.mjpg" alt="stream">
<p id="tracks"></p>
<p><a href="/latest.json" style="color:#9cf">latest detection JSON</a></p>
<script>
// with `stream --track`: the track IDs in view (and the lost ones) from the latest JSON, twice a second
async function showTracks() {{
  try {{
    const j = await (await fetch("/latest.json", {{cache: "no-store"}})).json();
    const seen = (j.instances || []).filter(i => i.track_id != null).map(i => "T" + i.track_id + " (age " + i.age + ")");
    const lost = (j.lost || []).map(l => "T" + l.track_id + " lost for " + l.missed);
    document.getElementById("tracks").textContent = seen.length || lost.length ? "tracks: " + seen.concat(lost).join(", ") : "";
  }} catch (e) {{}}
}}
setInterval(showTracks, 500);
</script></body></html>
"""


LOSSLESS = "lossless"  # a stream quality: lossless JPEG (SOF3), bit-exact frames (the virtual UR's wrist camera)


def parse_quality(text: str | int) -> int | str:
    """A stream quality from the command line: 1-100 or 'lossless'; anything else is one line of AnyOKPError."""
    if str(text).strip().lower() == LOSSLESS:
        return LOSSLESS
    try:
        q = int(text)
    except (TypeError, ValueError):
        q = 0
    if not 1 <= q <= 100:
        raise AnyOKPError(f"JPEG quality '{text}': give 1-100 or '{LOSSLESS}'")
    return q


def jpeg_params(quality: int, full_chroma: bool = False) -> list[int]:
    """OpenCV's JPEG encoder settings of the stream: the quality and, with full_chroma, 4:4:4 (no chroma
    subsampling: the default 4:2:0 shifts colour edges by up to a pixel)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    if full_chroma:
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    return params


def encode_jpeg(rgb: np.ndarray, quality: int | str, full_chroma: bool = False) -> bytes:
    """One RGB uint8 frame as JPEG bytes: OpenCV's baseline encoder at `quality` 1-100, or with `LOSSLESS`
    libjpeg-turbo's lossless mode (through imagecodecs; RGB kept, left predictor), which libjpeg-turbo 3 and
    FFmpeg decode bit-exactly (browsers do not show it)."""
    rgb = np.ascontiguousarray(rgb)
    if quality == LOSSLESS:
        import imagecodecs

        return bytes(imagecodecs.jpeg8_encode(rgb, lossless=True, predictor=1))
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), jpeg_params(int(quality), full_chroma))
    if not ok:
        raise AnyOKPError("cannot JPEG-encode the frame")
    return buf.tobytes()


def jpeg_round_trip(rgb: np.ndarray, quality: int | str, full_chroma: bool = True) -> np.ndarray:
    """An RGB frame as a client of the stream decodes it (encoded with `encode_jpeg`, decoded by OpenCV)."""
    buf = np.frombuffer(encode_jpeg(rgb, quality, full_chroma), np.uint8)
    return np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])


class FrameBoard:
    """The latest JPEG frame and JSON, shared between the producer and every HTTP client thread."""

    def __init__(self, quality: int | str = 80, full_chroma: bool = False) -> None:
        self.quality = quality if quality == LOSSLESS else int(quality)
        self.full_chroma = full_chroma
        self._cond = threading.Condition()
        self._jpeg: bytes | None = None
        self._json: bytes = b"{}"
        self._seq = 0
        self.closed = False

    def publish(self, rgb: np.ndarray | None, latest: dict | None = None) -> None:
        """Encode and post a new frame (RGB uint8) and/or the latest JSON; wakes waiting clients."""
        jpeg = None if rgb is None else encode_jpeg(rgb, self.quality, self.full_chroma)
        data = json.dumps(latest).encode() if latest is not None else None
        with self._cond:
            if jpeg is not None:
                self._jpeg = jpeg
                self._seq += 1
            if data is not None:
                self._json = data
            self._cond.notify_all()

    def republish(self) -> None:
        """Post the last frame again, not encoded again (a still camera's stream stays fresh for its readers)."""
        with self._cond:
            if self._jpeg is not None:
                self._seq += 1
                self._cond.notify_all()

    def wait_frame(self, after: int, timeout: float) -> tuple[int, bytes | None]:
        """The newest frame with sequence number > `after` (waiting up to `timeout` s), or (after, None)."""
        with self._cond:
            self._cond.wait_for(lambda: self.closed or (self._seq > after and self._jpeg is not None), timeout)
            if self.closed or self._seq <= after or self._jpeg is None:
                return after, None
            return self._seq, self._jpeg

    def latest_json(self) -> bytes:
        with self._cond:
            return self._json

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


def _handler(board: FrameBoard, title: str) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, fmt, *args):  # keep stderr for the stream's own status lines
            pass

        def _send(self, body: bytes, ctype: str, status: int = HTTPStatus.OK) -> None:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):
            path = self.path.split("?", 1)[0]
            if path in ("/", "/index.html"):
                self._send(_PAGE.format(title=title).encode(), "text/html; charset=utf-8")
            elif path == "/latest.json":
                self._send(board.latest_json(), "application/json")
            elif path == "/stream.mjpg":
                self._stream()
            else:
                self._send(b"not found: try /, /stream.mjpg or /latest.json\n", "text/plain", HTTPStatus.NOT_FOUND)

        def _stream(self) -> None:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            seq = 0
            try:
                while not board.closed:
                    seq, jpeg = board.wait_frame(seq, timeout=0.5)
                    if jpeg is None:
                        continue
                    head = f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n".encode()
                    self.wfile.write(head + jpeg + b"\r\n")
                    self.wfile.flush()
            except (BrokenPipeError, ConnectionResetError, TimeoutError):
                pass  # the browser went away

    return Handler


class LocalHTTPServer:
    """A threading HTTP server for one handler class in a background thread (shared by the stream and the annotator)."""

    def __init__(self, handler: type[BaseHTTPRequestHandler], host: str = "127.0.0.1", port: int = 0,
                 hint: str = "choose another --serve port or --host") -> None:
        try:
            self._httpd = ThreadingHTTPServer((host, int(port)), handler)
        except OSError as e:
            raise AnyOKPError(f"cannot serve on {host}:{port} ({e.strerror or e}): {hint}") from None
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True)
        self._thread.start()

    @property
    def host(self) -> str:
        return str(self._httpd.server_address[0])

    @property
    def port(self) -> int:
        return int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def close(self) -> None:
        """Stop serving and release the port."""
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=2.0)


class MJPEGServer:
    """Serve a `FrameBoard` over HTTP in a background thread; `publish` new frames, `close` when done."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1", title: str = "", quality: int | str = 80,
                 full_chroma: bool = False) -> None:
        self.board = FrameBoard(quality, full_chroma)
        self._http = LocalHTTPServer(_handler(self.board, title), host, port)

    @property
    def host(self) -> str:
        return self._http.host

    @property
    def port(self) -> int:
        return self._http.port

    @property
    def url(self) -> str:
        return self._http.url

    def publish(self, rgb: np.ndarray | None, latest: dict | None = None) -> None:
        """Post the newest annotated frame (RGB uint8) and/or detection JSON to every viewer."""
        self.board.publish(rgb, latest)

    def republish(self) -> None:
        """Send the last frame again to every viewer without encoding it again."""
        self.board.republish()

    def close(self) -> None:
        """Stop serving: open streams end, the port is released."""
        self.board.close()
        self._http.close()

    def __enter__(self) -> "MJPEGServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
