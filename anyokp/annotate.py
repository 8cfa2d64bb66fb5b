"""`python -m anyokp annotate`: click the support keypoints in a local web page, save `support.json` for `learn`.

The page (anyokp/web/, no CDN, no build step) talks only to this server; the server binds 127.0.0.1 and refuses
requests whose Host or Origin is not this loopback server (DNS rebinding, other sites' pages). Routes:
`/` the page and its assets; `GET /api/state`, `/api/image.png`, `/api/mask.png`; `POST /api/save`,
`/api/grabcut`, `/api/open`, `/api/query`, `/api/try`. The annotation logic is in annotate_session.py.
"""
from __future__ import annotations

import argparse
import base64
import ipaddress
import json
import os
import sys
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler
from importlib import resources
from pathlib import Path
from typing import IO, Callable
from urllib.parse import urlsplit

import numpy as np

from .annotate_session import MAX_UPLOAD_BYTES, AnnotationSession, OverwriteRefused, encode_png, grabcut, parse_keypoint_file
from .cli_io import add_json_argument, check_json_argument, emit_result
from .errors import AnyOKPError
from .mjpeg import LocalHTTPServer

#: The page's files (anyokp/web/); nothing else is served from disk.
STATIC = {"/": ("index.html", "text/html; charset=utf-8"), "/index.html": ("index.html", "text/html; charset=utf-8"),
          "/annotate.js": ("annotate.js", "text/javascript; charset=utf-8"),
          "/annotate.css": ("annotate.css", "text/css; charset=utf-8")}
#: The browser may load and connect to this server only (and show images it built itself).
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; connect-src 'self'; "
       "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1"}


def _static(name: str) -> bytes:
    return resources.files("anyokp").joinpath("web", name).read_bytes()


def is_loopback(host: str) -> bool:
    """True for localhost and loopback IP addresses (127.0.0.0/8, ::1)."""
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _host_of(netloc: str) -> tuple[str, int | None]:
    try:
        u = urlsplit(f"//{netloc}")
        return (u.hostname or ""), u.port
    except ValueError:
        return "", None


def make_handler(session: AnnotationSession, allowed_hosts: set[str], on_saved: Callable[[], None],
                 keep_open: bool) -> type[BaseHTTPRequestHandler]:
    """The request handler class: static page, JSON API, loopback-only Host/Origin."""

    class Handler(BaseHTTPRequestHandler):
        server_version = "anyokp-annotate"

        def log_message(self, fmt, *args):  # stderr is the user's; errors reach the page instead
            pass

        def _send(self, body: bytes, ctype: str, status: int = HTTPStatus.OK) -> None:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("Content-Security-Policy", CSP)
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header("Referrer-Policy", "no-referrer")
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        def _json(self, obj: dict, status: int = HTTPStatus.OK) -> None:
            self._send(json.dumps(obj).encode(), "application/json", status)

        def _error(self, msg: str, status: int = HTTPStatus.BAD_REQUEST, **extra) -> None:
            self._json({"error": msg, **extra}, status)

        def _allowed(self) -> bool:
            """Host must name this server by a loopback name; Origin, when sent, too."""
            host, port = _host_of(self.headers.get("Host", ""))
            if host not in allowed_hosts or port not in (None, self.server.server_address[1]):
                self._error("refused: this annotator only answers http://127.0.0.1 (loopback) requests", HTTPStatus.FORBIDDEN)
                return False
            origin = self.headers.get("Origin")
            if origin is not None:
                o = urlsplit(origin)
                if o.scheme != "http" or o.hostname not in allowed_hosts or o.port != self.server.server_address[1]:
                    self._error("refused: requests from other sites are not answered", HTTPStatus.FORBIDDEN)
                    return False
            return True

        def do_HEAD(self):
            self.do_GET()

        def do_GET(self):
            if not self._allowed():
                return
            path = self.path.split("?", 1)[0]
            if path in STATIC:
                name, ctype = STATIC[path]
                self._send(_static(name), ctype)
            elif path == "/api/state":
                self._json(session.state() | {"keep_open": keep_open})
            elif path == "/api/image.png":
                self._send(session.image_png, "image/png")
            elif path == "/api/mask.png":
                png = session.mask_png()
                if png is None:
                    self._error("no mask loaded", HTTPStatus.NOT_FOUND)
                else:
                    self._send(png, "image/png")
            else:
                self._error(f"not found: {path}", HTTPStatus.NOT_FOUND)

        def _body(self) -> bytes | None:
            try:
                n = int(self.headers.get("Content-Length", ""))
            except ValueError:
                self._error("a request body with Content-Length is required", HTTPStatus.LENGTH_REQUIRED)
                return None
            if n < 0 or n > MAX_UPLOAD_BYTES:
                self._error(f"upload of {n} bytes is over the {MAX_UPLOAD_BYTES >> 20} MiB limit", HTTPStatus.REQUEST_ENTITY_TOO_LARGE)
                return None
            return self.rfile.read(n)

        def _json_body(self, data: bytes) -> dict:
            try:
                obj = json.loads(data.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError):
                raise AnyOKPError("request body is not JSON") from None
            if not isinstance(obj, dict):
                raise AnyOKPError("request body must be a JSON object")
            return obj

        def do_POST(self):
            if not self._allowed():
                return
            data = self._body()
            if data is None:
                return
            path = self.path.split("?", 1)[0]
            try:
                if path == "/api/save":
                    result = session.save(self._json_body(data))
                    self._json(result | {"closing": not keep_open})
                    on_saved()
                elif path == "/api/grabcut":
                    m = grabcut(session.rgb, self._json_body(data).get("box"))
                    self._send(encode_png(m.astype(np.uint8) * 255), "image/png")
                elif path == "/api/open":
                    ann = parse_keypoint_file(data, self.headers.get("X-Filename", "keypoints.json"))
                    self._json({"names": list(ann.names), "keypoints": ann.keypoints.tolist()})
                elif path == "/api/query":
                    self._json(session.set_query(data))
                elif path == "/api/try":
                    png, info = session.try_detect(self._json_body(data))
                    self._json(info | {"image": "data:image/png;base64," + base64.b64encode(png).decode()})
                else:
                    self._error(f"not found: {path}", HTTPStatus.NOT_FOUND)
            except OverwriteRefused as e:
                self._error(str(e), HTTPStatus.CONFLICT, needs_overwrite=True)
            except AnyOKPError as e:
                self._error(str(e))
            except (BrokenPipeError, ConnectionResetError):
                pass
            except Exception as e:  # keep serving: the page shows what went wrong
                self._error(f"internal error ({type(e).__name__}: {e}); the annotator is still running",
                            HTTPStatus.INTERNAL_SERVER_ERROR)

    return Handler


class AnnotatorServer:
    """The annotator's HTTP server in a background thread; `wait_saved` blocks until the page saved."""

    def __init__(self, session: AnnotationSession, host: str = "127.0.0.1", port: int = 8080, keep_open: bool = False) -> None:
        self.session = session
        allowed = set(LOOPBACK_NAMES)
        if host not in ("", "0.0.0.0", "::"):
            allowed.add(host)
        self._http = LocalHTTPServer(make_handler(session, allowed, self._saved, keep_open), host, port,
                                     hint="choose another --port or --host")

    def _saved(self) -> None:
        self.session.saved.set()

    @property
    def url(self) -> str:
        return self._http.url

    def wait_saved(self, timeout: float | None = None) -> Path | None:
        """Block until the page saved (or `timeout` s passed); the saved JSON path or None."""
        self.session.saved.wait(timeout)
        return self.session.saved_path if self.session.saved.is_set() else None

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "AnnotatorServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def serve(image: str | os.PathLike | np.ndarray, out: str | os.PathLike, keypoints: str | os.PathLike | None = None, *,
          host: str = "127.0.0.1", port: int = 8080, overwrite: bool = False, backbone: str = "auto",
          device: str | None = None, weights: str | None = None, rotations: tuple[float, ...] | None = None,
          grab: Callable[[], np.ndarray] | None = None, keep_open: bool = False,
          on_ready: Callable[[str], None] | None = None, log: IO[str] | None = None,
          timeout: float | None = None) -> Path | None:
    """Serve the annotator for `image` until the page saves `out` (or Ctrl-C with keep_open); the saved path, None
    when nothing was saved within `timeout` seconds.

    `grab` returns the newest RGB frame of a live source for "Try"; `on_ready(url)` is called once serving (e.g.
    `webbrowser.open`); raises `AnyOKPError` on bad input (before serving).
    """
    log = log if log is not None else sys.stderr
    session = AnnotationSession(image, out, keypoints, overwrite=overwrite, backbone=backbone, device=device,
                                weights=weights, rotations=rotations, grab=grab)
    with AnnotatorServer(session, host, port, keep_open) as srv:
        if not is_loopback(host):
            print(f"warning: serving on {host}, reachable from the network; the page refuses other hosts' names", file=log)
        print(f"annotator: open {srv.url} in a browser; Save writes {session.out}"
              + ("" if keep_open else " and ends this command") + " (Ctrl-C stops)", file=log, flush=True)
        if on_ready is not None:
            on_ready(srv.url)
        if keep_open:
            try:
                threading.Event().wait()
            except KeyboardInterrupt:
                return srv.session.saved_path
        if timeout is not None:
            return srv.wait_saved(timeout)
        while not srv.session.saved.is_set():
            srv.wait_saved(0.5)
        return srv.session.saved_path


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `annotate` sub-command's options."""
    p.add_argument("--image", required=True, help="the support image (PNG/JPEG)")
    p.add_argument("--keypoints", default=None, help="open this support JSON or COCO keypoint file to edit it")
    p.add_argument("--out", required=True, help="support JSON to write (the mask goes beside it as <name>_mask.png)")
    p.add_argument("--overwrite", action="store_true", help="allow replacing an existing --out that was not opened")
    p.add_argument("--port", type=int, default=8080, help="port to serve on (default 8080; 0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1, loopback only)")
    p.add_argument("--source", default=None, help="live camera index, video file or URL for 'Try' (optional)")
    p.add_argument("--keep-open", action="store_true", help="keep serving after Save (stop with Ctrl-C)")
    p.add_argument("--backbone", default="auto", help="backbone for 'Try' (default auto)")
    p.add_argument("--device", default=None, help="cpu or cuda for 'Try'")
    p.add_argument("--weights", default=None, help="local DINO checkpoint for 'Try'")
    p.add_argument("--rotations", default=None, help="support views for 'Try', e.g. 0,-45,45")
    add_json_argument(p, "the saved paths and keypoint names")


def live_grabber(spec: str) -> tuple[Callable[[], np.ndarray], Callable[[], None]]:
    """(grab, close) for a --source (camera index, video file, URL): grab() is its newest RGB frame."""
    from .stream import open_source

    source = open_source(spec, log=sys.stderr)
    stop = threading.Event()

    def grab() -> np.ndarray:
        frame = source.read(stop)
        if frame is None:
            raise AnyOKPError(f"live source '{spec}' gave no frame (it ended or was lost)")
        return frame.rgb

    return grab, source.close


def run(args: argparse.Namespace) -> int:
    """CLI entry: serve until saved; the saved paths as JSON on stdout."""
    from .views import parse_rotations

    check_json_argument(args)
    rotations = parse_rotations(args.rotations) if args.rotations else None
    if not 0 <= args.port <= 65535:
        raise AnyOKPError(f"--port {args.port} is not a TCP port: use 1-65535 (0 picks a free one)")
    grab, close = live_grabber(args.source) if args.source is not None else (None, None)
    try:
        saved = serve(args.image, args.out, args.keypoints, host=args.host, port=args.port, overwrite=args.overwrite,
                      backbone=args.backbone, device=args.device, weights=args.weights, rotations=rotations,
                      grab=grab, keep_open=args.keep_open)
    except KeyboardInterrupt:
        print("annotator stopped: nothing saved", file=sys.stderr)
        return 130
    finally:
        if close is not None:
            close()
    if saved is None:
        print("annotator stopped: nothing saved", file=sys.stderr)
        return 130
    doc = json.loads(Path(saved).read_text())
    emit_result({"keypoints": str(saved), "mask": str(Path(saved).parent / doc["mask"]) if doc.get("mask") else None,
                 "names": doc["names"]}, args.json)
    return 0
