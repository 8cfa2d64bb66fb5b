"""Camera sources for the real robot (OpenCV VideoCapture: index, video file or URL) and the camera intrinsics file.

Live sources (an index or a URL) are read by a background thread that keeps only the newest frame, so a slow
perception step never sees a stale, buffered image; video files are read frame by frame.
"""
from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from anyokp.fileio import atomic_write_json, atomic_write_yaml
from anyokp.imageio import to_rgb_uint8
from robot.backends.base import CameraInfo
from robot.errors import RobotError

_URL_PREFIXES = ("rtsp://", "rtsps://", "http://", "https://", "udp://", "tcp://", "rtmp://", "gst:", "v4l2://")


def _parse_source(source: str | int) -> tuple[str | int, str]:
    """Return (what VideoCapture opens, kind) with kind one of 'index', 'file', 'url'."""
    if isinstance(source, (int, np.integer)):
        return int(source), "index"
    s = str(source).strip()
    if s.isdigit():
        return int(s), "index"
    if s.lower().startswith(_URL_PREFIXES):
        return s, "url"
    if Path(s).is_file():
        return s, "file"
    if s.startswith("/dev/video"):
        return s, "index"
    raise RobotError(f"camera source '{s}' is neither a camera index (0, 1, ...), an existing video file nor a URL "
                     f"(rtsp://, http://): check --camera")


class CameraSource:
    """An OpenCV camera: `read()` gives the newest frame as HxWx3 uint8 RGB, with a bounded reconnect policy."""

    def __init__(self, source: str | int, width: int | None = None, height: int | None = None,
                 fps: float | None = None, reconnect_attempts: int = 3, reconnect_delay_s: float = 0.5,
                 read_timeout_s: float = 2.0, loop: bool = False, threaded: bool | None = None,
                 capture_factory: Callable | None = None) -> None:
        import cv2

        self.target, self.kind = _parse_source(source)
        self.name = str(source)
        self.width, self.height, self.fps = width, height, fps
        self.reconnect_attempts = int(reconnect_attempts)
        self.reconnect_delay_s = float(reconnect_delay_s)
        self.read_timeout_s = float(read_timeout_s)
        self.loop = loop
        self.threaded = self.kind != "file" if threaded is None else threaded
        self._factory = capture_factory or cv2.VideoCapture
        self._cap = None
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._frame: np.ndarray | None = None
        self._frame_id = 0
        self._frame_t = 0.0  # time.monotonic() when the newest frame arrived
        self._read_id = 0
        self._error: str | None = None
        self._closed = False
        self._thread: threading.Thread | None = None
        self._open()
        if self.threaded:
            self._thread = threading.Thread(target=self._reader, name=f"camera {self.name}", daemon=True)
            self._thread.start()

    def _open(self) -> None:
        import cv2

        cap = self._factory(self.target)
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            raise RobotError(f"cannot open camera '{self.name}': check it is plugged in / the file or URL exists, "
                             f"and that no other program holds it")
        if self.kind != "file":
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            if self.width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            if self.height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            if self.fps:
                cap.set(cv2.CAP_PROP_FPS, self.fps)
        self._cap = cap

    def _grab_once(self) -> np.ndarray | None:
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            return None
        import cv2

        if bgr.ndim == 3 and bgr.shape[2] == 3:
            bgr = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        elif bgr.ndim == 3 and bgr.shape[2] == 4:
            bgr = cv2.cvtColor(bgr, cv2.COLOR_BGRA2RGB)
        return to_rgb_uint8(bgr, f"frame from camera '{self.name}'")

    def _read_with_reconnect(self) -> np.ndarray:
        """One frame; a live source that fails is reopened up to `reconnect_attempts` times."""
        frame = self._grab_once()
        if frame is not None:
            return frame
        if self.kind == "file":
            if self.loop:
                import cv2

                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                frame = self._grab_once()
                if frame is not None:
                    return frame
            raise RobotError(f"video '{self.name}' has no more frames (pass loop=True to replay it)")
        for _ in range(self.reconnect_attempts):
            if self._closed:
                break
            time.sleep(self.reconnect_delay_s)
            try:
                self._cap.release()
                self._open()
            except RobotError:
                continue
            frame = self._grab_once()
            if frame is not None:
                return frame
        raise RobotError(f"camera '{self.name}' stopped delivering frames and {self.reconnect_attempts} reconnect "
                         f"attempts failed: check the cable or the stream")

    def _reader(self) -> None:
        try:
            while not self._closed:
                try:
                    frame = self._read_with_reconnect()
                except RobotError as e:
                    with self._cond:
                        self._error = str(e)
                        self._cond.notify_all()
                    return
                with self._cond:
                    self._frame = frame
                    self._frame_id += 1
                    self._frame_t = time.monotonic()
                    self._cond.notify_all()
        finally:
            if self._closed:
                self._release()

    def _release(self) -> None:
        with self._lock:
            cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()

    def read_after(self, t: float) -> np.ndarray:
        """The newest frame that arrived after time.monotonic() `t` (waiting for one): after a move, a frame that
        cannot show where the arm was before it stopped. A file or unthreaded source reads on."""
        if not self.threaded:
            return self.read()
        deadline = time.monotonic() + self.read_timeout_s
        with self._cond:
            while self._frame_t <= t and self._error is None and not self._closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RobotError(f"camera '{self.name}' gave no frame within {self.read_timeout_s:.1f} s of the "
                                     "arm stopping: check the stream")
                self._cond.wait(left)
            if self._frame_t <= t:
                raise RobotError(self._error or f"camera '{self.name}' is closed")
            self._read_id = self._frame_id
            return self._frame.copy()

    def read(self) -> np.ndarray:
        """The newest frame (a live source waits for one newer than the last returned), HxWx3 uint8 RGB."""
        if self._closed:
            raise RobotError(f"camera '{self.name}' is closed")
        if not self.threaded:
            return self._read_with_reconnect()
        deadline = time.monotonic() + self.read_timeout_s
        with self._cond:
            while self._frame_id == self._read_id and self._error is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RobotError(f"camera '{self.name}' gave no new frame within {self.read_timeout_s:.1f} s")
                self._cond.wait(left)
            if self._frame_id == self._read_id:
                raise RobotError(self._error)
            self._read_id = self._frame_id
            return self._frame.copy()

    def close(self) -> None:
        """Stop the reader and release the device (idempotent)."""
        self._closed = True
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=self.read_timeout_s + self.reconnect_delay_s)
            if self._thread.is_alive():
                return  # still blocked inside the capture's read: the reader releases it when that returns
        self._release()

    def __enter__(self) -> "CameraSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_camera(source: str | int, **kwargs) -> CameraSource:
    """Open a camera index ('0'), a video file or a URL; RobotError with one line when it cannot be opened."""
    return CameraSource(source, **kwargs)


def _matrix(value, shape: tuple[int, ...], what: str, where: str) -> np.ndarray:
    if isinstance(value, dict) and "data" in value:  # ROS camera_info / OpenCV FileStorage style {rows, cols, data}
        value = value["data"]
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise RobotError(f"{where}: {what} must be numbers, got {value!r}") from None
    if a.size != int(np.prod(shape)) or not np.isfinite(a).all():
        raise RobotError(f"{where}: {what} must be {'x'.join(map(str, shape))} finite numbers, got {a.size} values")
    return a.reshape(shape)


def camera_info_from_dict(d: dict, where: str = "camera file") -> CameraInfo:
    """Validate {"width", "height", "K", "dist"} (ROS camera_info keys image_width/camera_matrix/... accepted too)."""
    if not isinstance(d, dict):
        raise RobotError(f"{where}: expected a mapping with width, height, K, dist")
    d = dict(d)
    for ours, ros in (("width", "image_width"), ("height", "image_height"), ("K", "camera_matrix"),
                      ("dist", "distortion_coefficients")):
        if ours not in d and ros in d:
            d[ours] = d[ros]
    missing = [k for k in ("width", "height", "K") if k not in d]
    if missing:
        raise RobotError(f"{where}: missing {missing}: a camera file holds width, height, K (3x3) and dist")
    w, h = d["width"], d["height"]
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h)):
        raise RobotError(f"{where}: width and height must be positive integers (pixels), got {w!r}, {h!r}")
    K = _matrix(d["K"], (3, 3), "K", where)
    if abs(K[2, 0]) + abs(K[2, 1]) > 1e-9 or abs(K[2, 2] - 1.0) > 1e-9 or abs(K[1, 0]) > 1e-9:
        raise RobotError(f"{where}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RobotError(f"{where}: focal lengths fx, fy must be positive, got {K[0, 0]}, {K[1, 1]}")
    if not (0 < K[0, 2] < w and 0 < K[1, 2] < h):
        raise RobotError(f"{where}: principal point ({K[0, 2]}, {K[1, 2]}) lies outside the {w}x{h} image: "
                         f"is the file for another resolution?")
    dist = d.get("dist") if d.get("dist") is not None else []
    if isinstance(dist, dict) and "data" in dist:
        dist = dist["data"]
    try:
        dist = np.asarray(dist, dtype=float).ravel()
    except (TypeError, ValueError, OverflowError):
        raise RobotError(f"{where}: dist must be a list of OpenCV distortion coefficients (numbers)") from None
    if dist.size not in (0, 4, 5, 8, 12, 14) or not np.isfinite(dist).all():
        raise RobotError(f"{where}: dist must hold 0, 4, 5, 8, 12 or 14 OpenCV coefficients, got {dist.size}")
    return CameraInfo(width=w, height=h, K=K, dist=dist)


def load_camera_file(path: str | os.PathLike) -> CameraInfo:
    """Read camera intrinsics from YAML (.yaml/.yml) or JSON (.json), OpenCV convention."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise RobotError(f"camera file '{p}' not found: calibrate with `python -m calib.intrinsics` or check the path")
    ext = p.suffix.lower()
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise RobotError(f"camera file '{p}' is not UTF-8 text: write it as YAML or JSON") from None
    try:
        if ext == ".json":
            d = json.loads(text)
        elif ext in (".yaml", ".yml"):
            if text.lstrip().startswith("%YAML"):
                raise RobotError(f"camera file '{p}' is an OpenCV FileStorage file: re-save it as plain YAML "
                                 f"with width, height, K, dist")
            d = yaml.safe_load(text)
        else:
            raise RobotError(f"camera file '{p}' must end in .yaml, .yml or .json")
    except (json.JSONDecodeError, yaml.YAMLError, RecursionError) as e:
        raise RobotError(f"camera file '{p}' cannot be parsed: {str(e).splitlines()[0]}") from None
    return camera_info_from_dict(d, f"camera file '{p}'")


def save_camera_file(path: str | os.PathLike, info: CameraInfo, overwrite: bool = True) -> Path:
    """Write camera intrinsics atomically as YAML or JSON by the extension, after validating them."""
    d = info.to_dict()
    p = Path(path)
    camera_info_from_dict(d, f"camera intrinsics for '{p}'")
    ext = p.suffix.lower()
    if ext == ".json":
        return atomic_write_json(p, d, overwrite)
    if ext in (".yaml", ".yml"):
        return atomic_write_yaml(p, d, overwrite)
    raise RobotError(f"camera file '{p}' must end in .yaml, .yml or .json")
