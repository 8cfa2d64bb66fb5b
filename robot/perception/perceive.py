"""One look through the wrist camera: detect instances (AnyOKP), estimate each pose (PnP), express it in the base frame."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anyokp.types import Detection
from robot.backends.base import CameraInfo, RobotBackend
from robot.errors import RobotError
from robot.geometry.pose import PoseEstimate, estimate_pose
from robot.io.cards import ObjectCard
from robot.perception.select import Candidate


@dataclass
class Observation:
    """The frame, what AnyOKP found in it, and every instance with its pose estimate."""

    rgb: np.ndarray
    detection: Detection
    candidates: list[Candidate]
    T_base_camera: np.ndarray

    def valid_poses(self) -> list[np.ndarray]:
        """Base-frame poses of the instances whose PnP succeeded."""
        return [c.T_base_object for c in self.candidates if c.T_base_object is not None]


#: The most a support view may be turned in-plane for the servo's close looks to detect with it (degrees), when the
#: detector searches every view it is given (no view selection, or SERVO_SELECTED_VIEWS off).
SERVO_TURN_DEG = 45.0
#: The servo detects with the selected views of all the prototypes (the survey's) when the detector selects views.
SERVO_SELECTED_VIEWS = True


class Perception:
    """Detector + prototypes + object card + camera model + hand-eye: frames in, base-frame instance poses out.

    The reprojection limit defaults to 14 px: AnyOKP's 64x64 grid puts keypoints to about one cell (10 px) of a 640 px
    image.
    With `upright` (table-top picking) poses are fit with 4 DoF: objects stand on a surface parallel to the base's
    x-y plane; with `table_z` (that surface's height in the base frame, when known) poses off it are refused and
    the others are refit with their height on it.
    """

    def __init__(self, okp, protos, card: ObjectCard, camera: CameraInfo, T_tool0_camera: np.ndarray,
                 max_reproj_px: float = 14.0, upright: bool = True, table_z: float | None = None,
                 table_tol_m: float = 0.03) -> None:
        if len(protos.names) != len(card.keypoint_names):
            raise RobotError(f"the prototypes have {len(protos.names)} keypoints but the card '{card.name}' has "
                             f"{len(card.keypoint_names)}: learn them from this object's support keypoints")
        self.okp, self.card = okp, card
        #: the survey detects with every support view; the close looks, from the support viewpoint, with the views
        #: turned by at most SERVO_TURN_DEG (a survey sees objects at any yaw, a servo view sees its target upright)
        #: and, where the prototypes name them (meta "servo_sources", e.g. the sim's side views left out), only the
        #: real views taken from that viewpoint
        #: With view selection on (okp.views, anyokp.view_select) and SERVO_SELECTED_VIEWS, the close looks also detect
        #: with every view, each frame searching the ones it ranks first, instead of the near views alone.
        self.survey_protos = self.protos = protos
        selecting = SERVO_SELECTED_VIEWS and getattr(okp, "views", None) is not None
        if hasattr(protos, "turned_at_most") and not selecting:
            near = protos.turned_at_most(SERVO_TURN_DEG)
            sources = getattr(protos, "meta", {}).get("servo_sources")
            if sources is not None:
                views = protos.meta.get("views") or [{}] * protos.n_views
                near = [v for v in near if views[v].get("source", 0) in set(sources)] or near
            if len(near) < protos.n_views:
                self.protos = protos.select_views(near)
        self.camera = camera
        self.T_tool0_camera = np.asarray(T_tool0_camera, float)
        self.max_reproj_px = max_reproj_px
        self.upright = upright
        self.table_z, self.table_tol_m = table_z, table_tol_m
        #: (H, W) bool pixels where the robot's own tool shows (robot.perception.survey.tool_mask): keypoints there are dropped
        self.tool_mask: np.ndarray | None = None
        #: for a card whose object may lie across another (robot.geometry.pose.estimate_pose's `lean`): "auto" decides each
        #: pose by its fit (the survey), "prefer" takes a leaning one wherever one fits (its crossing looks),
        #: "require" only leaning poses (the servo to a target the survey saw lying across another), "never"
        #: upright poses only (the servo to one it saw upright)
        self.lean = "auto"

    def observe(self, backend: RobotBackend, max_reproj_px: float | None = None, survey: bool = False) -> Observation:
        """Grab a frame, detect, and estimate the pose of every detected instance (reprojection limit overridable:
        a coarse survey can accept more than the close look that guides the grasp; `survey`: with every support
        view, `survey_protos`)."""
        limit = self.max_reproj_px if max_reproj_px is None else float(max_reproj_px)
        T_base_camera = backend.tcp_pose() @ self.T_tool0_camera
        rgb = backend.camera_frame()
        h, w = rgb.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise RobotError(f"camera frames are {w}x{h} but the camera file is for {self.camera.width}x"
                             f"{self.camera.height}: calibrate at the streaming resolution")
        return self.detect_frame(rgb, T_base_camera, limit, survey)

    def detect_frame(self, rgb: np.ndarray, T_base_camera: np.ndarray, max_reproj_px: float | None = None,
                     survey: bool = False) -> Observation:
        """Detect and pose the instances of a frame taken from T_base_camera (observe's work after the grab; the
        servo re-detects a close look's frame with every support view when its own views missed the target)."""
        limit = self.max_reproj_px if max_reproj_px is None else float(max_reproj_px)
        det = self.okp.detect(rgb, self.survey_protos if survey else self.protos)
        if self.tool_mask is not None:
            det.instances = drop_masked(det.instances, self.tool_mask)
        cands = [Candidate(inst, *self.pose_of(inst.keypoints, T_base_camera, limit)) for inst in det.instances]
        return Observation(rgb, det, cands, T_base_camera)

    def pose_of(self, keypoints: dict, T_base_camera: np.ndarray, max_reproj_px: float | None = None
                ) -> tuple[PoseEstimate, np.ndarray | None]:
        """The pose of one instance's keypoints {id: (u, v)} seen from T_base_camera: the estimate, and the
        base-frame pose when it is valid (else None)."""
        limit = self.max_reproj_px if max_reproj_px is None else float(max_reproj_px)
        est = estimate_pose(keypoints, self.card.keypoints_3d, self.camera.K, self.camera.dist,
                            max_reproj_px=limit, ransac_px=1.5 * limit,
                            T_support_camera=T_base_camera if self.upright else None,
                            support_z=self.table_z if self.upright else None, support_tol_m=self.table_tol_m,
                            max_lean_deg=0.0 if self.lean == "never" else
                            float(getattr(self.card, "max_lean_deg", 0.0) or 0.0),
                            object_size=getattr(self.card, "size", None),
                            lean="auto" if self.lean == "never" else self.lean)
        return est, (T_base_camera @ est.T_camera_object if est.ok else None)


def drop_masked(instances: list, mask: np.ndarray) -> list:
    """Instances with their keypoints on masked pixels (the robot's own tool) removed; emptied instances dropped."""
    H, W = mask.shape
    out = []
    for inst in instances:
        keep = {k: uv for k, uv in inst.keypoints.items()
                if not mask[min(max(int(round(uv[1])), 0), H - 1), min(max(int(round(uv[0])), 0), W - 1)]}
        if len(keep) == len(inst.keypoints):
            out.append(inst)
        elif keep:
            inst.keypoints = keep
            inst.keypoint_scores = {k: s for k, s in (inst.keypoint_scores or {}).items() if k in keep}
            inst.edges = [e for e in (inst.edges or []) if e[0] in keep and e[1] in keep]
            out.append(inst)
    return out
