"""`--record` / `--foxglove` for the robot's commands: what the arm, the wrist camera and the perception produce,
put on anyokp.recording's topics with time stamps on the robot's clock (sim seconds in the sim).

Transforms form one tree, the URDF's (world -> base_link -> base, base_link -> shoulder_link -> ... -> tool0), as
robot_state_publisher would publish it from the joints; tool0 -> camera (the hand-eye) and tool0 -> tcp are static;
base -> instance_<i> (the survey's instances, left to right) and base -> chosen follow the perception.
"""
from __future__ import annotations

import re
from typing import Callable

import numpy as np

from anyokp.recording import messages as m
from anyokp.recording.recorder import Recorder
from robot.arms.ur_models import JOINT_NAMES, generate_urdf, robot_description

#: Keypoint spheres' diameter and the grasp arrow's length, metres.
KEYPOINT_M, ARROW_M = 0.012, 0.10


def urdf_joints(urdf: str) -> list[tuple[str, str, str]]:
    """(joint type, parent link, child link) of every joint of a URDF text."""
    out = []
    for jm in re.finditer(r'<joint\s[^>]*type="(\w+)"[^>]*>(.*?)</joint>', urdf, re.S):
        parent = re.search(r'<parent\s+link="([^"]+)"', jm.group(2))
        child = re.search(r'<child\s+link="([^"]+)"', jm.group(2))
        if parent and child:
            out.append((jm.group(1), parent.group(1), child.group(1)))
    return out


class RobotRecording:
    """Feeds a Recorder from a backend and its kinematics: moving frames, looks, phases, the survey, the choice."""

    def __init__(self, rec: Recorder, min_period_s: float = 0.0) -> None:
        self.rec = rec
        self.backend = None
        self.kin = None
        self._joints: list[tuple[str, str, str]] = []
        self.min_period_s = float(min_period_s)  # moving frames closer than this on the robot's clock are skipped
        self._last_frame_t = -np.inf
        self.card = None
        self.T_tool0_camera: np.ndarray | None = None
        self.frames = self.looks = 0
        #: the latest moving frame, written when the next one comes: a look at the same instant replaces it (the
        #: same view), so each detection has exactly one image with its stamp
        self._held: tuple[float, np.ndarray] | None = None

    # --- set-up -------------------------------------------------------------------------------------------------
    def start(self, backend, kin, camera=None, T_tool0_camera: np.ndarray | None = None,
              T_tool0_tcp: np.ndarray | None = None, card=None) -> None:
        """The arm is known: its URDF (drawable on /robot_description, the kinematics' own as an attachment), the
        static transforms, the camera's intrinsics and the current joints."""
        from robot.motion.kinematics import URKinematics

        self.backend, self.card = backend, card
        model = kin.robot_model
        self.kin = URKinematics(model=model)  # its own: the links' transforms are computed on the writer thread
        urdf = robot_description(model)
        self._joints = urdf_joints(urdf)
        t = self.now()
        self.rec.text(t, generate_urdf(model), "/robot_description")  # cylinder links: any viewer draws it
        self.rec.attachment(f"{model}.urdf", "application/xml", urdf.encode("utf-8"), t)  # the kinematics' URDF
        static = [(p, c, self._rel(np.zeros(6), p, c)) for ty, p, c in self._joints if ty == "fixed"]
        if T_tool0_camera is not None:
            self.T_tool0_camera = np.asarray(T_tool0_camera, float)
            static.append(("tool0", "camera", self.T_tool0_camera))
        if T_tool0_tcp is not None:
            static.append(("tool0", "tcp", np.asarray(T_tool0_tcp, float)))
        self.rec.tf(t, static, static=True)
        if camera is not None:
            self.camera = camera
            self.rec.camera_info(t, camera.width, camera.height, camera.K, camera.dist)
        self.arm(t)

    def now(self) -> float:
        """The robot's clock (seconds); 0 before the backend is known."""
        return float(self.backend.time()) if self.backend is not None else 0.0

    def _rel(self, q: np.ndarray, parent: str, child: str) -> np.ndarray:
        return np.linalg.inv(self.kin.fk(q, parent)) @ self.kin.fk(q, child)

    def link_transforms(self, q: np.ndarray) -> list[tuple[str, str, np.ndarray]]:
        """The moving joints' (parent, child, T) at joints q, from one forward-kinematics pass."""
        import pinocchio as pin

        model, data = self.kin.model, self.kin.data
        pin.framesForwardKinematics(model, data, np.asarray(q, float))
        pose = {}

        def of(name: str) -> np.ndarray:
            if name not in pose:
                pose[name] = data.oMf[model.getFrameId(name)].homogeneous
            return pose[name]
        return [(p, c, np.linalg.inv(of(p)) @ of(c)) for ty, p, c in self._joints if ty != "fixed"]

    # --- the arm ------------------------------------------------------------------------------------------------
    def arm(self, t: float | None = None) -> None:
        """The measured joints and the moving links' transforms."""
        if self.backend is None:
            return
        t = self.now() if t is None else t
        q = np.array(self.backend.joint_positions(), float)
        self.rec.joints(t, JOINT_NAMES, q)
        self.rec.tf(t, lambda: self.link_transforms(q))

    def frame(self, rgb: np.ndarray) -> None:
        """A wrist frame taken while the arm moves (the sim's frame hook), with the arm's state."""
        if self.backend is None:
            return
        t = self.now()
        if t - self._last_frame_t < self.min_period_s:
            return
        self._last_frame_t = t
        self._release(t)
        self._held = (t, np.array(rgb, copy=True))
        self.arm(t)

    def _release(self, t: float | None) -> None:
        """Write the held moving frame unless a look at time t replaces it (t None: write it)."""
        if self._held is not None:
            if t is None or self._held[0] != t:
                self.rec.image(*self._held)
                self.frames += 1
            self._held = None

    # --- perception ---------------------------------------------------------------------------------------------
    def observation(self, obs) -> None:
        """One look (robot.perception.perceive.Observation): the frame with its keypoints, and the poses it gave."""
        t = self.now()
        self._release(t)
        self.looks += 1
        labels = [f"#{c.instance.id} {c.instance.score:.2f}" + ("" if c.T_base_object is not None else " no pose")
                  for c in obs.candidates]
        self.rec.detection(t, obs.rgb, obs.detection, labels)
        self.rec.poses(t, obs.valid_poses())
        self.arm(t)

    def look(self, rgb: np.ndarray, names: list[str], uv, label: str = "") -> None:
        """A still frame with named keypoints (onboarding's clicks and kept detections; calibration's corners)."""
        from anyokp.types import Detection, Instance

        t = self.now()
        self._release(t)
        self.looks += 1
        uv = np.asarray(uv, float).reshape(-1, 2)
        inst = Instance({k: (float(u), float(v)) for k, (u, v) in enumerate(uv)}, 1.0)
        h, w = np.asarray(rgb).shape[:2]
        det = Detection([inst] if len(uv) else [], np.zeros((0, 4)), w, h, list(names), "")
        self.rec.detection(t, rgb, det, [f"{label} {len(uv)}".strip()] if len(uv) else None)
        self.arm(t)

    def points(self, points: dict[str, np.ndarray], ns: str = "points", frame: str = "base") -> None:
        """Named 3D points (metres, in `frame`) as spheres with their names."""
        from anyokp.viz import identity_color

        t = self.now()
        names = list(points)
        xyz = [np.asarray(points[n], float)[:3] for n in names]
        out = [m.marker(t, frame, ns, 0, m.SPHERE_LIST, scale=(KEYPOINT_M,) * 3, points=xyz,
                        colors=[identity_color(k) for k in range(len(xyz))])]
        for k, (n, p) in enumerate(zip(names, xyz), 1):
            T = np.eye(4)
            T[:3, 3] = p + np.array([0.0, 0.0, 0.015])
            out.append(m.marker(t, frame, f"{ns}/names", k, m.TEXT, T=T, scale=(0.0, 0.0, 0.012), text=n))
        self.rec.markers(t, out)

    def survey(self, poses_left_to_right: list[np.ndarray]) -> None:
        """The survey's instances, left to right: /survey/poses and base -> instance_<i>."""
        t = self.now()
        self.rec.poses(t, poses_left_to_right, "/survey/poses")
        self.rec.tf(t, [("base", f"instance_{i}", T) for i, T in enumerate(poses_left_to_right)])

    def chosen(self, T_base_object: np.ndarray, what: str = "chosen") -> None:
        """The chosen instance (or the servo's latest estimate of it): its pose, base -> chosen, and markers of the
        card's 3D keypoints and the grasp there."""
        t = self.now()
        T = np.asarray(T_base_object, float)
        self.rec.pose(t, T)
        self.rec.tf(t, [("base", "chosen", T)])
        if self.card is not None:
            self.rec.markers(t, card_markers(t, self.card, T, what))

    def handeye(self, T_tool0_camera: np.ndarray, T_base_board: np.ndarray) -> None:
        """A hand-eye solution: tool0 -> camera as solved (on /tf_static, replacing the guess) and base -> board."""
        t = self.now()
        self.T_tool0_camera = np.asarray(T_tool0_camera, float)
        self.rec.tf(t, [("tool0", "camera", self.T_tool0_camera)], static=True)
        self.rec.tf(t, [("base", "board", np.asarray(T_base_board, float))])

    def phase(self, name: str, detail: str = "") -> None:
        """What the task does now, and the arm's state."""
        t = self.now()
        self.rec.text(t, f"{name}: {detail}" if detail else name)
        self.arm(t)

    def log(self, line: str) -> None:
        """A log line on /log."""
        self.rec.text(self.now(), line, "/log")

    def summary(self, summary: dict) -> None:
        """The JSON summary, as printed (the last message: the held frame goes first)."""
        self._release(None)
        self.rec.summary(self.now(), summary)

    def hook(self) -> Callable[[np.ndarray], None]:
        """The frame hook to give the sim."""
        return self.frame


def card_markers(t: float, card, T_base_object: np.ndarray, ns: str = "chosen") -> list[dict]:
    """The card's 3D keypoints (spheres, each in its identity's colour), the grasp (an arrow along the approach,
    ending at the grasp point) and the object's name, in the base frame."""
    from anyokp.viz import identity_color

    T = np.asarray(T_base_object, float)
    kp = (T[:3, :3] @ np.asarray(card.keypoints_3d, float).T).T + T[:3, 3]
    G = T @ np.asarray(card.grasp_pose, float)
    T_arrow = G.copy()
    T_arrow[:3, :3] = G[:3, :3] @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)  # marker x along tcp z
    T_arrow[:3, 3] = G[:3, 3] - ARROW_M * G[:3, 2]
    top = T[:3, 3] + np.array([0, 0, float(card.size[2]) + 0.03])
    T_text = np.eye(4)
    T_text[:3, 3] = top
    return [m.marker(t, "base", f"{ns}/keypoints", 0, m.SPHERE_LIST, scale=(KEYPOINT_M,) * 3, points=kp,
                     colors=[identity_color(k) for k in range(len(kp))]),
            m.marker(t, "base", f"{ns}/grasp", 0, m.ARROW, T=T_arrow, scale=(ARROW_M, 0.008, 0.008),
                     color=(255, 80, 40)),
            m.marker(t, "base", f"{ns}/label", 0, m.TEXT, T=T_text, scale=(0.0, 0.0, 0.03), text=card.name)]
