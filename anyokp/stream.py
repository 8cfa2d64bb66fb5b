"""Perception on a live source (camera index, video file, URL): one JSON line per processed frame, always the newest.

Cameras and URLs are read by a grabber thread that keeps only the newest frame, so a slow backbone drops frames
instead of building up delay. A video FILE is processed frame by frame by default (nothing dropped: offline
analysis); with `--realtime` it is played at its own FPS like a camera, and frames the detector cannot keep up
with are dropped and counted. Lost cameras/URLs are reopened a bounded number of times, then the stream exits 1.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any, Protocol

import cv2
import numpy as np

from .errors import AnyOKPError
from .fileio import check_output_path
from .types import Detection, instance_json

LOG_PREFIX = "stream:"


class SourceError(AnyOKPError):
    """The video source cannot be opened, or was lost and could not be reopened (exit code 1)."""


class Detector(Protocol):
    """What the stream needs of a model: `AnyOKP`, or anything with the same `detect` (one whose `views` is set, i.e.
    that selects views, is also given `prior_views=` when tracking)."""

    def detect(self, rgb: np.ndarray, protos: Any) -> Detection: ...


class Capture(Protocol):
    """The part of cv2.VideoCapture the stream uses (tests pass their own)."""

    def read(self) -> tuple[bool, np.ndarray | None]: ...
    def release(self) -> None: ...
    def isOpened(self) -> bool: ...
    def get(self, prop: int) -> float: ...


@dataclass
class Frame:
    """One frame from a source, stamped when it was grabbed."""

    index: int  # 0-based count of frames read from the source (gaps = dropped frames)
    rgb: np.ndarray
    timestamp: float  # wall clock (Unix seconds) at grab time
    grabbed: float  # time.perf_counter() at grab time, for latency
    pos_s: float | None = None  # position in a video file, seconds


# ---------------------------------------------------------------- sources


def parse_source(spec: str) -> tuple[str, int | str]:
    """('camera', index or /dev/video path) | ('url', url) | ('file', path) for a --source string."""
    s = str(spec).strip()
    if not s:
        raise SourceError("empty --source: give a camera index (0), a video file or a URL")
    if s.isdigit():
        return "camera", int(s)
    if s.startswith("/dev/video"):
        return "camera", s
    if "://" in s:
        return "url", s
    return "file", s


def open_capture(kind: str, target: int | str, timeout_s: float = 10.0) -> cv2.VideoCapture:
    """A cv2.VideoCapture for the source (URLs with open/read timeouts); may be unopened, check isOpened()."""
    if kind == "url":
        ms = int(timeout_s * 1000)
        return cv2.VideoCapture(
            str(target), cv2.CAP_FFMPEG, [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
        )
    return cv2.VideoCapture(target)


def _bgr_to_rgb(bgr: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB) if bgr.ndim == 2 else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _fps_of(cap: Capture) -> float | None:
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    return fps if 0.5 <= fps <= 1000 else None


class SequentialSource:
    """Every frame of a video file, in order, read on demand: nothing is dropped."""

    live = False

    def __init__(self, cap: Capture, name: str) -> None:
        self.cap, self.name = cap, name
        self.fps = _fps_of(cap)
        self.dropped = 0
        self.error: str | None = None
        self.ended = ""
        self._index = 0

    def read(self, stop: threading.Event) -> Frame | None:
        """The next frame, or None at the end of the file."""
        ok, bgr = self.cap.read()
        if not ok or bgr is None:
            self.ended = "end of file"
            return None
        pos = self._index / self.fps if self.fps else None
        f = Frame(self._index, _bgr_to_rgb(bgr), time.time(), time.perf_counter(), pos)
        self._index += 1
        return f

    def close(self) -> None:
        """Release the file."""
        self.cap.release()


class LatestFrameSource:
    """A grabber thread that keeps only the newest frame (older unread ones count as dropped).

    `pace_fps` plays a file at that rate (real-time emulation, ends at end of file); without it the source is live:
    a failed read releases the capture and `reopen` is tried `reconnects` times, `reconnect_delay` s apart.
    """

    def __init__(
        self,
        cap: Capture,
        name: str,
        reopen: Callable[[], Capture] | None = None,
        reconnects: int = 5,
        reconnect_delay: float = 1.0,
        pace_fps: float | None = None,
        log: IO[str] | None = None,
    ) -> None:
        self.cap, self.name = cap, name
        self.live = pace_fps is None
        self.fps = pace_fps if pace_fps else _fps_of(cap)
        self._reopen, self._reconnects, self._delay, self._pace = reopen, int(reconnects), float(reconnect_delay), pace_fps
        self._log = log if log is not None else sys.stderr
        self.dropped = 0
        self.reconnected = 0
        self.error: str | None = None
        self.ended = ""
        self._slot: Frame | None = None
        self._done = False
        self._halt = threading.Event()
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._grab_loop, name=f"grab {name}", daemon=True)
        self._thread.start()

    def _post(self, frame: Frame) -> None:
        with self._cond:
            if self._slot is not None:
                self.dropped += 1
            self._slot = frame
            self._cond.notify_all()

    def _finish(self, ended: str, error: str | None = None) -> None:
        with self._cond:
            self.ended, self.error, self._done = ended, error, True
            self._cond.notify_all()

    def _try_reconnect(self) -> bool:
        try:
            self.cap.release()
        except Exception:
            pass
        for attempt in range(1, self._reconnects + 1):
            print(f"{LOG_PREFIX} {self.name} lost; reconnecting ({attempt}/{self._reconnects})", file=self._log, flush=True)
            if self._halt.wait(self._delay):
                return False
            cap = self._reopen() if self._reopen else None
            if cap is not None and cap.isOpened():
                self.cap = cap
                self.reconnected += 1
                print(f"{LOG_PREFIX} {self.name} reconnected", file=self._log, flush=True)
                return True
            if cap is not None:
                cap.release()
        return False

    def _grab_loop(self) -> None:
        try:
            self._grab_frames()
        finally:  # only this thread touches the capture, so a read in progress is never released under it
            try:
                self.cap.release()
            except Exception:
                pass

    def _grab_frames(self) -> None:
        index, t0 = 0, None
        try:
            while not self._halt.is_set():
                ok, bgr = self.cap.read()
                if not ok or bgr is None:
                    if self._halt.is_set():
                        break
                    if not self.live:
                        self._finish("end of file")
                        return
                    if self._reopen is None or not self._try_reconnect():
                        if not self._halt.is_set():
                            n = self._reconnects if self._reopen else 0
                            self._finish("source lost", f"{self.name} disconnected and {n} reconnect attempts failed: check the camera/URL")
                            return
                        break
                    continue
                now = time.perf_counter()
                if self._pace:
                    t0 = now if t0 is None else t0
                    due = t0 + index / self._pace
                    if due > now and self._halt.wait(due - now):
                        break
                    now = time.perf_counter()
                pos = index / self.fps if (self.fps and not self.live) else None
                self._post(Frame(index, _bgr_to_rgb(bgr), time.time(), now, pos))
                index += 1
        except Exception as e:  # a backend that raises instead of returning False
            self._finish("source lost", f"{self.name} failed while reading ({type(e).__name__}: {e})")
            return
        self._finish("stopped")

    def read(self, stop: threading.Event) -> Frame | None:
        """The newest frame not yet read (waiting for one), or None once the source ended or `stop` is set."""
        with self._cond:
            while self._slot is None and not self._done and not stop.is_set():
                self._cond.wait(0.1)
            f, self._slot = self._slot, None
            return f

    def close(self) -> None:
        """Stop the grabber; it releases the capture when its current read returns."""
        self._halt.set()
        self._thread.join(timeout=5.0)


def open_source(
    spec: str,
    realtime: bool = False,
    reconnects: int = 5,
    reconnect_delay: float = 1.0,
    timeout_s: float = 10.0,
    log: IO[str] | None = None,
    opener: Callable[[str, int | str], Capture] | None = None,
) -> SequentialSource | LatestFrameSource:
    """Open --source: a file as a `SequentialSource` (or paced `LatestFrameSource` when `realtime`), a camera/URL
    as a live `LatestFrameSource`; cameras and URLs get `reconnects` attempts to open. Raises `SourceError`."""
    kind, target = parse_source(spec)
    log = log if log is not None else sys.stderr
    name = {"camera": f"camera {target}", "url": f"URL {target}", "file": f"video file '{target}'"}[kind]

    def _open() -> Capture:
        return opener(kind, target) if opener else open_capture(kind, target, timeout_s)

    if kind == "file":
        if not Path(str(target)).is_file():
            raise SourceError(f"{name} not found: give an existing file, a camera index (0) or a URL")
        cap = _open()
        if not cap.isOpened():
            raise SourceError(f"{name} cannot be opened by OpenCV: use a format FFmpeg reads (mp4, avi, mkv)")
        if realtime:
            fps = _fps_of(cap)
            if fps is None:
                cap.release()
                raise SourceError(f"{name} reports no frame rate, so it cannot be played in real time: drop --realtime")
            return LatestFrameSource(cap, name, pace_fps=fps, log=log)
        return SequentialSource(cap, name)
    for attempt in range(reconnects + 1):
        cap = _open()
        if cap.isOpened():
            return LatestFrameSource(cap, name, reopen=_open, reconnects=reconnects, reconnect_delay=reconnect_delay, log=log)
        cap.release()
        if attempt < reconnects:
            print(f"{LOG_PREFIX} {name} did not open; retrying ({attempt + 1}/{reconnects})", file=log, flush=True)
            time.sleep(reconnect_delay)
    raise SourceError(f"{name} cannot be opened after {reconnects + 1} attempts: check the index/URL and that nothing else uses it")


# ---------------------------------------------------------------- outputs


class JsonLines:
    """One JSON object per line to a file or stdout ('-'), flushed per frame so nothing written is lost."""

    def __init__(self, target: str | None, overwrite: bool = False) -> None:
        self._own = False
        self._f: IO[str] | None = None
        if target is None:
            return
        if target == "-":
            self._f = sys.stdout
            return
        p = check_output_path(target, overwrite)
        self._f, self._own = open(p, "w", encoding="utf-8"), True

    def write(self, obj: dict) -> None:
        """Append one line and flush it."""
        if self._f is not None:
            self._f.write(json.dumps(obj) + "\n")
            self._f.flush()

    def close(self) -> None:
        """Flush to disk and close (stdout is left open)."""
        if self._f is not None and self._own:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
        self._f = None


class VideoOut:
    """Annotated frames to a video file written as '.NAME.partial.EXT' and renamed when released, so a crash
    never leaves a half-written file under the user's name. Gaps in frame indices (dropped frames) repeat the
    previous annotated frame, so the video keeps the source's timing."""

    FOURCC = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "MJPG"}

    @classmethod
    def check_path(cls, path: str, overwrite: bool = False) -> Path:
        """Refuse a missing folder, an existing file (unless `overwrite`) or an extension OpenCV cannot write."""
        p = check_output_path(path, overwrite)
        if p.suffix.lower() not in cls.FOURCC:
            raise AnyOKPError(f"--video-out '{path}': use a .mp4, .avi, .mkv, .mov or .m4v file name")
        return p

    def __init__(self, path: str, fps: float, overwrite: bool = False) -> None:
        self.path = self.check_path(path, overwrite)
        self.tmp = self.path.with_name(f".{self.path.stem}.partial{self.path.suffix}")
        self.fps = float(fps)
        self.frames = 0
        self._w: cv2.VideoWriter | None = None
        self._last: tuple[int, np.ndarray] | None = None

    def write(self, rgb: np.ndarray, index: int) -> None:
        """Append the annotated frame of source frame `index` (RGB), holding the previous one over any gap."""
        bgr = np.ascontiguousarray(rgb[..., ::-1])
        if self._w is None:
            h, w = bgr.shape[:2]
            fourcc = cv2.VideoWriter_fourcc(*self.FOURCC[self.path.suffix.lower()])
            self._w = cv2.VideoWriter(str(self.tmp), fourcc, self.fps, (w, h))
            if not self._w.isOpened():
                raise AnyOKPError(f"cannot write video '{self.path}': check the folder is writable and the extension")
        elif bgr.shape[:2] != self._last[1].shape[:2]:
            bgr = cv2.resize(bgr, (self._last[1].shape[1], self._last[1].shape[0]))
        if self._last is not None:
            for _ in range(max(0, index - self._last[0] - 1)):
                self._w.write(self._last[1])
                self.frames += 1
        self._w.write(bgr)
        self.frames += 1
        self._last = (index, bgr)

    def close(self) -> None:
        """Release the writer and move the finished file to its name."""
        if self._w is None:
            return
        self._w.release()
        self._w = None
        if self.frames:
            os.replace(self.tmp, self.path)
        elif self.tmp.exists():
            self.tmp.unlink()


# ---------------------------------------------------------------- the loop


@dataclass
class StreamSummary:
    """What a stream did: counts, rates, latencies, and why it ended."""

    processed: int = 0
    dropped: int = 0
    elapsed_s: float = 0.0
    latencies_ms: list[float] = field(default_factory=list)
    ended: str = ""
    error: str | None = None

    @property
    def fps(self) -> float:
        return self.processed / self.elapsed_s if self.elapsed_s > 0 else 0.0

    def line(self) -> str:
        lat = np.asarray(self.latencies_ms) if self.latencies_ms else np.zeros(1)
        return (
            f"{LOG_PREFIX} {self.ended}: {self.processed} frames processed, {self.dropped} dropped, "
            f"{self.elapsed_s:.1f} s, {self.fps:.1f} fps, latency mean {lat.mean():.0f} ms / "
            f"p95 {np.percentile(lat, 95):.0f} ms / max {lat.max():.0f} ms"
        )


def frame_record(frame: Frame, det: Detection, latency_ms: float, detect_ms: float, dropped: int,
                 tracked: Any = None, track_ms: float | None = None) -> dict:
    """The JSON line of one processed frame: frame index, timestamp, latency, then the detection JSON fields.

    With `tracked` (the frame's `anyokp.track.TrackFrame`) every instance also gets `track_id` (null while its
    track is not confirmed), `age` (frames since its track began) and `missed` (frames it went unseen just before
    this one) and `recovered` (assembled by the tracker from candidates grouping left out, listed after the
    detected ones), and `lost` lists the confirmed tracks unseen now: track_id, age, missed, predicted keypoints."""
    d = det.to_json()
    d.pop("image", None)
    rec = {"frame": frame.index, "timestamp": round(frame.timestamp, 6)}
    if frame.pos_s is not None:
        rec["pos_s"] = round(frame.pos_s, 6)
    rec.update({"latency_ms": round(latency_ms, 2), "detect_ms": round(detect_ms, 2), "dropped": dropped})
    if track_ms is not None:
        rec["track_ms"] = round(track_ms, 3)
    rec.update(d)
    if tracked is not None:  # the tracker's instances: a mixed one split, the recovered ones after the detected
        rec["instances"] = [dict(instance_json(t.instance, det.names), track_id=t.track_id, age=t.age, missed=t.missed,
                                 recovered=t.recovered) for t in tracked.instances]
        rec["lost"] = [{"track_id": lt.track_id, "age": lt.age, "missed": lt.missed,
                        "keypoints": [{"k": k, "name": det.names[k] if k < len(det.names) else str(k),
                                       "u": round(u, 2), "v": round(v, 2)} for k, (u, v) in sorted(lt.keypoints.items())]}
                       for lt in tracked.lost]
    return rec


def run_stream(
    source: SequentialSource | LatestFrameSource,
    detector: Detector,
    protos: Any,
    json_out: JsonLines | None = None,
    video_out: VideoOut | None = None,
    server: Any = None,
    max_fps: float | None = None,
    status_every: float = 2.0,
    stop: threading.Event | None = None,
    names: bool = True,
    heatmap: bool = False,
    log: IO[str] | None = None,
    track: Any = None,
    follow: int | None = None,
    recorder: Any = None,
) -> StreamSummary:
    """Detect on the newest frame until the source ends or `stop` is set; write JSON lines, video and MJPEG.

    Latency is grab-to-detection time. The caller owns (and closes) the source and the outputs. `track` (an
    `anyokp.track.TrackerConfig`) tracks the instances across frames; `follow` then draws only that track ID.
    `recorder` (an `anyokp.recording.recorder.Recorder`) gets each processed frame and its keypoints, stamped with
    the grab time.
    """
    log = log if log is not None else sys.stderr
    stop = stop or threading.Event()
    summ = StreamSummary()
    t_start = time.perf_counter()
    period = 1.0 / max_fps if max_fps and max_fps > 0 else 0.0
    try:
        _loop(source, detector, protos, json_out, video_out, server, period, status_every, stop, names, heatmap, log, summ,
              track, follow, recorder)
    except KeyboardInterrupt:
        stop.set()
    except BrokenPipeError:  # the reader of stdout went away: end quietly, the rest is still closed properly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        summ.ended = "output pipe closed"
    summ.elapsed_s = time.perf_counter() - t_start
    summ.dropped = source.dropped
    summ.error = source.error
    if not summ.ended:
        summ.ended = "stopped" if stop.is_set() else (source.ended or "ended")
    return summ


def _loop(source, detector, protos, json_out, video_out, server, period, status_every, stop, names, heatmap, log, summ,
          track=None, follow=None, recorder=None):
    """The body of `run_stream`: take the newest frame, detect, track, write, draw, report; fills `summ` as it goes."""
    from . import viz

    tracker = None
    # tracked and selecting views: the views that held the last frame's keypoints are searched (anyokp.view_select)
    prior = None
    if track is not None and getattr(detector, "views", None) is not None:
        from .view_select import TrackPrior

        prior = TrackPrior()

    t_start = next_start = time.perf_counter()
    next_status = t_start + status_every if status_every > 0 else float("inf")
    window: deque[tuple[float, float]] = deque()  # (done time, latency ms) of the last status period
    while not stop.is_set():
        if period:
            wait = next_start - time.perf_counter()
            if wait > 0 and stop.wait(wait):
                break
            next_start = max(next_start + period, time.perf_counter())
        frame = source.read(stop)
        if frame is None:
            break
        t0 = time.perf_counter()
        views = prior.next() if prior is not None else None
        det = detector.detect(frame.rgb, protos) if views is None else detector.detect(frame.rgb, protos, prior_views=views)
        t1 = time.perf_counter()
        latency = (t1 - frame.grabbed) * 1000.0
        summ.processed += 1
        summ.latencies_ms.append(latency)
        tracked = track_ms = None
        if track is not None:
            if tracker is None:
                from .track import Tracker

                tracker = Tracker(len(det.names), track)
            tracked = tracker.update(det)
            if prior is not None:
                prior.update(det)
            track_ms = (time.perf_counter() - t1) * 1000.0
        rec = frame_record(frame, det, latency, (t1 - t0) * 1000.0, source.dropped, tracked, track_ms)
        if json_out is not None:
            json_out.write(rec)
        if recorder is not None:
            labels = None if tracked is None else [
                f"T{t.track_id} {t.instance.score:.2f}" if t.track_id is not None else f"new {t.instance.score:.2f}"
                for t in tracked.instances]
            recorder.detection(frame.timestamp, frame.rgb, det if tracked is None else
                               replace(det, instances=[t.instance for t in tracked.instances]), labels)
        if video_out is not None or server is not None:
            img = viz.draw_activation(frame.rgb, det.objectness) if heatmap and det.objectness is not None else frame.rgb
            if tracked is None:
                img = viz.draw_detection(img, det, names=names)
            else:
                keep = [i for i, t in enumerate(tracked.instances) if follow is None or t.track_id == follow]
                shown = replace(det, instances=[tracked.instances[i].instance for i in keep])
                img = viz.draw_detection(img, shown, names=names, track_ids=[tracked.instances[i].track_id for i in keep])
            if video_out is not None:
                video_out.write(img, frame.index)
            if server is not None:
                server.publish(img, rec)
        window.append((t1, latency))
        if t1 >= next_status:
            while window and window[0][0] < t1 - status_every:
                window.popleft()
            lat = [w[1] for w in window]
            print(
                f"{LOG_PREFIX} {summ.processed} frames, {source.dropped} dropped, {len(lat) / status_every:.1f} fps, "
                f"latency {np.mean(lat):.0f} ms (max {np.max(lat):.0f} ms)",
                file=log,
                flush=True,
            )
            next_status = t1 + status_every


# ---------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `stream` sub-command's options (shared by `python -m anyokp stream` and `python -m anyokp.stream`)."""
    parser.add_argument("--prototypes", required=True, help=".okp file made by `python -m anyokp learn`")
    parser.add_argument("--source", required=True, help="camera index (0), video file, or URL OpenCV opens")
    parser.add_argument("--backbone", default=None, help="feature extractor (default: the one the prototypes were learned with)")
    parser.add_argument("--weights", default=None, help="local checkpoint for a DINO backbone (.safetensors or .pth)")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    parser.add_argument("--runtime", default=None, choices=["auto", "torch", "onnxruntime", "openvino"],
                        help="who runs the backbone (default auto: the fastest installed on CPU, torch on CUDA)")
    parser.add_argument("--tau-e", type=float, default=None, help="edge similarity threshold (default per backbone, +0.05 for prototypes with several support views)")
    parser.add_argument("--tau-ins", type=float, default=None, help="instance score threshold: drop weaker sub-graphs (default 0 keeps all; 0.5 measured best for effnet_lite0 in sim)")
    parser.add_argument("--views", default=None, metavar="K|all",
                        help="support views searched densely per frame (default 8, ranked per frame); 'all': every view")
    parser.add_argument("--json-out", default="-", metavar="FILE|-", help="JSON lines, one per processed frame (default: stdout)")
    parser.add_argument("--video-out", metavar="FILE", help="write annotated frames to this video (.mp4/.avi)")
    parser.add_argument("--serve", type=int, metavar="PORT", help="serve annotated frames as MJPEG on this port (0: any free)")
    parser.add_argument("--host", default="127.0.0.1", help="address for --serve (default 127.0.0.1, this machine only)")
    parser.add_argument("--max-fps", type=float, metavar="F", help="process at most F frames per second")
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="for a video file: play it at its own FPS and drop frames the detector cannot keep up with "
        "(default: process every frame)",
    )
    parser.add_argument("--reconnects", type=int, default=5, help="attempts to reopen a lost camera/URL (default 5)")
    parser.add_argument("--reconnect-delay", type=float, default=1.0, help="seconds between reconnect attempts")
    parser.add_argument("--status-every", type=float, default=2.0, help="seconds between status lines on stderr (0: none)")
    parser.add_argument("--heatmap", action="store_true", help="draw the objectness heat map under the detections")
    parser.add_argument("--no-names", action="store_true", help="do not write keypoint names on the drawings")
    parser.add_argument("--overwrite", action="store_true", help="replace existing --json-out/--video-out/--record files")
    from .recording.cli import add_record_args

    add_record_args(parser)
    parser.add_argument("--track", action="store_true",
                        help="track instances across frames: stable track_id (and age, missed) per instance, one colour per track")
    parser.add_argument("--follow", type=int, metavar="ID", help="with --track: draw only the instance of this track ID")
    parser.add_argument("--track-max-missed", type=int, default=15, metavar="N",
                        help="frames a track survives unseen (occlusion, missed detections; default 15)")
    parser.add_argument("--track-gate", type=float, default=0.08, metavar="F",
                        help="largest keypoint distance from a track's prediction to assign, x image width (default 0.08)")
    parser.add_argument("--track-smooth", type=float, default=0.0, metavar="S",
                        help="per-keypoint smoothing: weight of the prediction in the reported keypoints (default 0: off)")


def _track_config(args: argparse.Namespace) -> Any:
    """The TrackerConfig of --track and its options (None without --track); AnyOKPError for bad values."""
    follow = getattr(args, "follow", None)
    if not getattr(args, "track", False):
        if follow is not None:
            raise AnyOKPError("--follow needs --track: add --track to give the instances track IDs")
        return None
    if follow is not None and follow < 0:
        raise AnyOKPError(f"--follow {follow}: give a track ID (0 or more) from the JSON lines' track_id")
    from .track import TrackerConfig

    gate = args.track_gate
    cfg = TrackerConfig(gate=gate, max_gate=max(gate, TrackerConfig.max_gate), max_missed=args.track_max_missed,
                        smooth=args.track_smooth)
    try:
        return cfg.check()
    except AnyOKPError as e:
        raise AnyOKPError(f"{e} (--track-gate, --track-max-missed, --track-smooth)") from None


def _load_detector(args: argparse.Namespace) -> tuple[Detector, Any]:
    """The AnyOKP model with the backbone and enhancement settings the prototypes were learned with."""
    from . import AnyOKP, Prototypes

    protos = Prototypes.load(args.prototypes)
    okp = AnyOKP.for_prototypes(protos, args.backbone, args.device, args.weights, tau_e=args.tau_e,
                                tau_ins=getattr(args, "tau_ins", None), runtime=getattr(args, "runtime", None),
                                views=getattr(args, "views", None))
    okp.check_compatible(protos)
    return okp, protos


def _install_stop_signals(stop: threading.Event, caught: list[str]) -> Callable[[], None]:
    """SIGINT/SIGTERM set `stop` and note their name in `caught` (a second Ctrl-C interrupts at once);
    returns a function restoring the previous handlers."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, _frame):
        if stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        caught.append(signal.Signals(signum).name)
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for s, h in old.items():
            signal.signal(s, h)

    return restore


def _close_recorder(recorder: Any, summ: StreamSummary | None, log: IO[str]) -> None:
    """The stream's last line on /summary, then the recording closed (renamed into place) and named on stderr."""
    if summ is not None:
        recorder.text(time.time(), summ.line(), "/summary")
    path = recorder.close()
    if path is not None:
        print(f"{LOG_PREFIX} recording {path}", file=log, flush=True)
    for e in recorder.errors + [getattr(r, "error", None) for r in [recorder] + getattr(recorder, "recorders", [])]:
        if e:
            print(f"{LOG_PREFIX} warning: recording: {e}", file=log, flush=True)


def run(args: argparse.Namespace, detector: Detector | None = None, protos: Any = None) -> int:
    """Run the `stream` sub-command: 0 on end of file/Ctrl-C/SIGTERM, 1 when the source fails, 2 on bad input.

    `detector`/`protos` replace the AnyOKP model and the --prototypes file (for tests and embedding)."""
    log = sys.stderr
    source = json_out = video_out = server = recorder = None
    stop = threading.Event()
    caught: list[str] = []
    restore = _install_stop_signals(stop, caught)
    summ: StreamSummary | None = None
    try:
        kind, target = parse_source(args.source)
        if kind == "file" and not Path(str(target)).is_file():
            raise SourceError(f"video file '{target}' not found: give an existing file, a camera index (0) or a URL")
        if args.json_out not in (None, "-"):
            check_output_path(args.json_out, args.overwrite)
        if args.video_out:
            VideoOut.check_path(args.video_out, args.overwrite)
        if args.max_fps is not None and not args.max_fps > 0:
            raise AnyOKPError(f"--max-fps {args.max_fps}: give a positive number of frames per second")
        if args.reconnects < 0 or args.reconnect_delay < 0:
            raise AnyOKPError("--reconnects and --reconnect-delay must be 0 or more")
        track = _track_config(args)
        from .recording.cli import check_record_args, open_recorder

        check_record_args(args)
        if detector is None:
            detector, protos = _load_detector(args)
        source = open_source(args.source, args.realtime, args.reconnects, args.reconnect_delay, log=log)
        json_out = JsonLines(args.json_out, args.overwrite)
        if args.video_out:
            video_out = VideoOut(args.video_out, source.fps or args.max_fps or 30.0, args.overwrite)
        if args.serve is not None:
            from .mjpeg import MJPEGServer

            server = MJPEGServer(args.serve, args.host, title=source.name)
            print(f"{LOG_PREFIX} serving {server.url} (stream at {server.url}stream.mjpg)", file=log, flush=True)
        recorder = open_recorder(args, lambda line: print(f"{LOG_PREFIX} {line}", file=log, flush=True),
                                 {"command": "anyokp stream", "source": str(args.source)})
        print(f"{LOG_PREFIX} reading {source.name}" + (" in real time" if args.realtime else ""), file=log, flush=True)
        summ = run_stream(
            source, detector, protos, json_out, video_out, server, args.max_fps, args.status_every, stop,
            names=not args.no_names, heatmap=args.heatmap, log=log, track=track, follow=getattr(args, "follow", None),
            recorder=recorder,
        )
    except SourceError as e:
        print(f"{LOG_PREFIX} {e}", file=log, flush=True)
        return 1
    except AnyOKPError as e:
        print(f"{LOG_PREFIX} {e}", file=log, flush=True)
        return 2
    except KeyboardInterrupt:
        caught.append("SIGINT")
    finally:
        if recorder is not None:
            _close_recorder(recorder, summ, log)
        for closer in (source, video_out, json_out, server):
            if closer is not None:
                try:
                    closer.close()
                except Exception as e:  # keep closing the others; a failed close is reported, not raised
                    print(f"{LOG_PREFIX} closing {type(closer).__name__} failed: {e}", file=log, flush=True)
        restore()
    if summ is None:
        print(f"{LOG_PREFIX} stopped by {caught[0] if caught else 'request'} before the first frame", file=log, flush=True)
        return 0
    if summ.ended == "stopped" and caught:
        summ.ended = f"stopped by {caught[0]}"
    print(summ.line(), file=log, flush=True)
    if summ.error:
        print(f"{LOG_PREFIX} {summ.error}", file=log, flush=True)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m anyokp.stream ...`: the same as `python -m anyokp stream ...`."""
    parser = argparse.ArgumentParser(prog="python -m anyokp.stream", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
