"""The narrow interface every command records through: typed topics in (frames, detections, poses, transforms,
joints, markers, text), ROS 2 messages out to an MCAP file, a live Foxglove server, or both.

Times `t` are seconds on the robot's clock (sim time in the sim); a command never builds messages itself.
"""
from __future__ import annotations

import json
import queue
import threading
from abc import ABC, abstractmethod
from collections import Counter
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from anyokp.recording import messages as m
from anyokp.types import Detection

#: The topics and their ROS 2 types (docs/recordings.md lists what each holds).
TOPICS: dict[str, str] = {
    "/camera/image/compressed": "sensor_msgs/CompressedImage",
    "/camera/camera_info": "sensor_msgs/CameraInfo",
    "/camera/annotations": "foxglove_msgs/ImageAnnotations",
    "/instances/poses": "geometry_msgs/PoseArray",
    "/survey/poses": "geometry_msgs/PoseArray",
    "/chosen/pose": "geometry_msgs/PoseStamped",
    "/tf": "tf2_msgs/TFMessage",
    "/tf_static": "tf2_msgs/TFMessage",
    "/joint_states": "sensor_msgs/JointState",
    "/markers": "visualization_msgs/MarkerArray",
    "/phase": "std_msgs/String",
    "/summary": "std_msgs/String",
    "/log": "std_msgs/String",
    "/robot_description": "std_msgs/String",
}
CAMERA_FRAME = "camera"
BASE_FRAME = "base"


#: Messages waiting for the writer thread at most; a caller that finds the queue full waits (nothing is dropped).
QUEUE_SIZE = 64


class Recorder(ABC):
    """Builds each topic's ROS 2 message and hands it to `write`; subclasses say where it goes.

    With `threaded` the messages are built (JPEG, CDR) and written on one writer thread, so a caller only copies
    its arrays; otherwise in the caller's thread. Either way messages keep the order they were given in."""

    def __init__(self, threaded: bool = False) -> None:
        self.counts: Counter = Counter()  # messages written per topic
        self.errors: list[str] = []  # messages that could not be built or written (the first few)
        self._lock = threading.Lock()  # frame hooks may run on another thread than the task
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        if threaded:
            self._queue = queue.Queue(maxsize=QUEUE_SIZE)
            self._thread = threading.Thread(target=self._drain, name="recorder", daemon=True)
            self._thread.start()

    # --- what a sink implements ------------------------------------------------------------------------------------
    @abstractmethod
    def write(self, topic: str, type_name: str, msg: dict, t: float) -> None:
        """Put one message (a dict in `type_name`'s layout) on `topic` at time t (seconds)."""

    def attach(self, name: str, media_type: str, data: bytes, t: float = 0.0) -> None:
        """Store a file beside the messages (an MCAP attachment); sinks without attachments ignore it."""

    @abstractmethod
    def close(self, keep: bool = True) -> Path | None:
        """Finish; returns the file written, if any (keep=False discards it)."""

    def _emit(self, topic: str, build: Callable[[], dict], t: float) -> None:
        try:
            msg = build()
            if not topic:  # a side effect only (an attachment)
                return
            with self._lock:
                self.write(topic, TOPICS.get(topic, "std_msgs/String"), msg, t)
                self.counts[topic] += 1
        except Exception as e:  # a bad message is reported at close, the command goes on
            if len(self.errors) < 10:
                self.errors.append(f"{topic}: {type(e).__name__}: {e}")

    def _put(self, topic: str, build: Callable[[], dict], t: float) -> None:
        if self._queue is None:
            self._emit(topic, build, t)
        elif self._thread is not None:
            self._queue.put((topic, build, t))

    def _drain(self) -> None:
        assert self._queue is not None
        while True:
            item = self._queue.get()
            if item is None:
                return
            self._emit(*item)

    def _stop_thread(self) -> None:
        """Write what is queued and end the writer thread (subclasses' close() call it first)."""
        if self._thread is not None and self._queue is not None:
            self._queue.put(None)
            self._thread.join(timeout=120.0)
            self._thread = None

    # --- the topics ------------------------------------------------------------------------------------------------
    def image(self, t: float, rgb: np.ndarray, frame: str = CAMERA_FRAME) -> None:
        """A wrist/camera frame (RGB uint8) as JPEG."""
        rgb = np.array(rgb, copy=True)  # the camera may reuse its buffer
        self._put("/camera/image/compressed", lambda: m.compressed_image(t, frame, rgb), t)

    def camera_info(self, t: float, width: int, height: int, K, dist=None, frame: str = CAMERA_FRAME) -> None:
        """The camera's intrinsics (so a viewer projects 3D markers onto the image)."""
        K, dist = np.array(K, float), None if dist is None else np.array(dist, float)
        self._put("/camera/camera_info", lambda: m.camera_info(t, frame, width, height, K, dist), t)

    def annotations(self, t: float, detection: Detection, labels: Sequence[str] | None = None) -> None:
        """A detection's keypoints per instance, drawn over the image with the same stamp."""
        det = _snapshot(detection)
        self._put("/camera/annotations", lambda: m.image_annotations(t, det, labels), t)

    def detection(self, t: float, rgb: np.ndarray, detection: Detection, labels: Sequence[str] | None = None) -> None:
        """The frame a detection ran on and its annotations, one stamp."""
        self.image(t, rgb)
        self.annotations(t, detection, labels)

    def poses(self, t: float, poses: Iterable[np.ndarray], topic: str = "/instances/poses",
              frame: str = BASE_FRAME) -> None:
        """Instance poses (4x4, in `frame`) as a PoseArray."""
        poses = [np.array(T, float) for T in poses]
        self._put(topic, lambda: m.pose_array(t, frame, poses), t)

    def pose(self, t: float, T: np.ndarray, topic: str = "/chosen/pose", frame: str = BASE_FRAME) -> None:
        """One pose (the chosen instance) as a PoseStamped."""
        T = np.array(T, float)
        self._put(topic, lambda: m.pose_stamped(t, frame, T), t)

    def tf(self, t: float, transforms: Iterable[tuple[str, str, np.ndarray]] | Callable[[], Iterable],
           static: bool = False) -> None:
        """(parent, child, T_parent_child) transforms on /tf, or /tf_static for ones that never change; a callable
        giving them is called where the message is built (the writer thread: it must not share state)."""
        if callable(transforms):
            make = transforms
            self._put("/tf_static" if static else "/tf", lambda: m.tf_message(t, make()), t)
            return
        trs = [(p, c, np.array(T, float)) for p, c, T in transforms]
        self._put("/tf_static" if static else "/tf", lambda: m.tf_message(t, trs), t)

    def joints(self, t: float, names: Sequence[str], q: Sequence[float]) -> None:
        """The arm's joint positions."""
        names, q = list(names), np.array(q, float)
        self._put("/joint_states", lambda: m.joint_state(t, names, q), t)

    def markers(self, t: float, markers: list[dict]) -> None:
        """3D markers (messages.marker dicts) as one MarkerArray."""
        markers = list(markers)  # messages.marker dicts are built by the caller and not changed after
        self._put("/markers", lambda: {"markers": markers}, t)

    def text(self, t: float, text: str, topic: str = "/phase") -> None:
        """A line of text (the phase, a log line)."""
        self._put(topic, lambda: m.string(text), t)

    def summary(self, t: float, summary: dict) -> None:
        """The command's JSON summary, as printed."""
        self.text(t, json.dumps(summary, default=str), "/summary")

    def robot_description(self, urdf: str, t: float = 0.0, name: str = "robot_description.urdf") -> None:
        """The arm's URDF on /robot_description (what Foxglove's 3D panel draws) and as an attachment."""
        self.text(t, urdf, "/robot_description")
        self.attachment(name, "application/xml", urdf.encode("utf-8"), t)

    def attachment(self, name: str, media_type: str, data: bytes, t: float = 0.0) -> None:
        """A file stored beside the messages, in order with them: on the writer thread when there is one (a sink's
        `attach` called from another thread would interleave its bytes with a message being written)."""
        data = bytes(data)
        self._put("", lambda: self._attach_now(name, media_type, data, t), t)

    def _attach_now(self, name: str, media_type: str, data: bytes, t: float) -> dict:
        with self._lock:
            self.attach(name, media_type, data, t)
        return {}


def _snapshot(det: Detection) -> Detection:
    """The parts of a detection its annotations need, copied (the caller may change the instances later)."""
    from anyokp.types import Instance

    insts = [Instance(dict(i.keypoints), float(i.score), {}, list(i.edges), int(i.id)) for i in det.instances]
    return Detection(insts, np.zeros((0, 4)), det.width, det.height, list(det.names), det.backbone)


class Tee(Recorder):
    """Several recorders as one (--record and --foxglove together); give it unthreaded ones."""

    def __init__(self, recorders: Sequence[Recorder], threaded: bool = False) -> None:
        super().__init__(threaded)
        self.recorders = list(recorders)

    def write(self, topic: str, type_name: str, msg: dict, t: float) -> None:
        """Each recorder writes the message."""
        for r in self.recorders:
            r.write(topic, type_name, msg, t)

    def attach(self, name: str, media_type: str, data: bytes, t: float = 0.0) -> None:
        """Each recorder stores the file."""
        for r in self.recorders:
            r.attach(name, media_type, data, t)

    def close(self, keep: bool = True) -> Path | None:
        """Close all; returns the first file written."""
        self._stop_thread()
        for r in self.recorders:
            self.errors += r.errors
        paths = [r.close(keep) for r in self.recorders]
        return next((p for p in paths if p is not None), None)
