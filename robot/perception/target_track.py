"""The pick's chosen instance kept as one track across the servo's looks, instead of re-choosing it each look.

Between looks the arm moves, so the image-space motion model of anyokp.track does not apply; the track's
prediction in a new view is the card's 3D keypoints at the current estimate, projected into that view. Each look's
instances are compared to it with the tracker's cost (median distance over shared keypoint identities,
anyokp.track.pair_costs) under a gate: the target is the instance nearest its prediction, and when that instance
has no valid pose from all its keypoints, the pose is fit to those near their prediction (within 5 % of the image
width, after the median offset of all), and when that fails too the look returns nothing (the servo tries its next
view) rather than a neighbouring duplicate's pose, which the old nearest-pose match would have taken.

A target in a touching row may come out of grouping mixed with its neighbours in every close look, as in the survey
(drill 1026: 0.3 mm off after the survey's views together, then lost from four servo views). A look that misses it
with the servo's own support views (Perception.protos) detects the same frame again with every view; the keypoints
detected near its prediction in the looks that do not pose it are kept, with the camera pose of each look, and once
two looks hold them they are posed together (robot.geometry.multiview_pose, upright on the table), the fit standing only when
it is the same object as the estimate (robot.geometry.footprint.same_instance).
"""
from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from anyokp.track import instance_array, pair_costs
from robot.geometry.footprint import may_cross, same_instance
from robot.geometry.multiview_pose import Sighting, fit_instances, refine_from, viewpoints
from robot.geometry.pose import MIN_LEAN_DEG, PREFERRED_LEAN_PX, fit_leaning_looks, lean_deg
from robot.motion.controller import pose_error
from robot.perception.perceive import Observation, Perception


class TrackedTarget:
    """A `Perceive` for PBVSPicker: called plainly, every valid pose in view; `around(T)`, the target's only."""

    def __init__(self, observe: Callable[[], Observation], perception: Perception, gate: float = 0.15,
                 log: Callable[[str], None] | None = None, keypoint_gate: float = 0.05) -> None:
        self.observe, self.perception, self.gate = observe, perception, float(gate)
        #: a keypoint this far from its prediction (fraction of the image width) is left out when the target's
        #: keypoints all together give no pose
        self.keypoint_gate = float(keypoint_gate)
        self.log = log or (lambda _msg: None)
        self.last_instance: int | None = None  # detection id of the target in the last look, None when not seen
        #: keypoints within `together_gate` (fraction of the image width) of their prediction, from the looks that
        #: did not pose the target, for posing it from those looks together
        self.together_gate = 0.10
        self.sightings: list[Sighting] = []
        self.looks = 0
        #: a target seen lying across another (Perception.lean "require"): each look's leaning-fit keypoints and
        #: camera pose, posed together once two looks hold them (one look's keypoints are 5-10 px off)
        self.leaning_looks: list[tuple[dict, np.ndarray]] = []
        self._last_inliers: dict = {}
        #: the inlier keypoints and camera pose of every look that posed the target upright, and of the survey's
        #: observations of it (`seed`): `fused` poses the target from all of them together
        self.posed_looks: list[Sighting] = []
        self.seed_looks: list[Sighting] = []

    def __call__(self) -> list[np.ndarray]:
        return self.observe().valid_poses()

    def seed(self, observations: list) -> None:
        """The survey's posed observations of the target (robot.perception.survey.Found.observations): their inlier
        keypoints join the close looks in `fused`."""
        for c in observations:
            if c.T_base_object is None or not c.pose.ok:
                continue
            kps = {k: c.instance.keypoints[k] for k in c.pose.inliers if k in c.instance.keypoints}
            T_bc = c.T_base_object @ np.linalg.inv(c.pose.T_camera_object)
            self.seed_looks.append(Sighting(kps, T_bc, -1 - len(self.seed_looks), float(c.instance.score)))

    def fused(self, T_est: np.ndarray, tol_px: float = 10.0, max_shift_m: float = 0.015,
              max_turn_deg: float = 10.0) -> np.ndarray | None:
        """The upright pose that the close looks and the survey's observations give together (one look's keypoints
        are several pixels off, each look differently: the looks' poses differ by 2-5 mm and 3-8 deg), refined from
        the servo's estimate T_est; None when the target is not posed upright on a known table, when fewer than two
        viewpoints agree, or when the result strays from T_est (a stale or mixed observation)."""
        p = self.perception
        if (getattr(p, "table_z", None) is None or not getattr(p, "upright", True) or getattr(p, "lean", "auto")
                == "require" or not self.posed_looks or lean_deg(T_est) > 1.0):
            return None
        looks = self.seed_looks + self.posed_looks
        yaw = float(np.arctan2(T_est[1, 0], T_est[0, 0]))
        m = refine_from(np.array([T_est[0, 3], T_est[1, 3], yaw]), looks, np.asarray(p.card.keypoints_3d, float),
                        p.camera.K, p.camera.dist, p.table_z, tol_px=tol_px)
        if m is None or not any(looks[s].view >= 0 for s, _ in m.inliers):  # no close look among them
            return None
        if len(set(viewpoints([looks[s].T_base_camera for s, _ in m.inliers]).tolist())) < 2:
            return None
        T = m.T_base_object
        shift, turn = pose_error(T_est, T)
        if shift > max_shift_m or np.degrees(turn) > max_turn_deg:
            return None
        self.log(f"  target track: posed from {len(m.views)} looks together ({len(m.inliers)} keypoints, "
                 f"reproj {m.rms_px:.1f} px)")
        return T

    def predict(self, obs: Observation, T_base_object: np.ndarray) -> np.ndarray:
        """(K, 2) pixels where the target's keypoints should be in this look (NaN behind the camera)."""
        cam = self.perception.camera
        T_co = np.linalg.inv(obs.T_base_camera) @ T_base_object
        P = np.asarray(self.perception.card.keypoints_3d, float)
        uv, _ = cv2.projectPoints(P, cv2.Rodrigues(T_co[:3, :3])[0], T_co[:3, 3], cam.K, cam.dist)
        uv = uv.reshape(-1, 2)
        uv[(P @ T_co[:3, :3].T + T_co[:3, 3])[:, 2] <= 0] = np.nan
        return uv

    def around(self, T_base_object: np.ndarray) -> list[np.ndarray]:
        """Look once; the base-frame pose of the instance that continues the target's track, else the pose these
        looks give together ([] when neither does)."""
        obs = self.observe()
        self.last_instance, self._last_inliers = None, {}
        self.looks += 1
        T = self._tracked(obs, T_base_object) if obs.candidates else None
        p = self.perception
        if T is None and getattr(p, "survey_protos", None) is not None and p.survey_protos is not p.protos:
            # the close looks detect with the support view's own turns (Perception.protos); the target missed there
            # may stand out with every view (drill 1026: a touching row, posed 2 mm off in one of four looks so)
            self.log("  target track: not in the close look's detection; detecting the frame with every support view")
            obs = p.detect_frame(obs.rgb, obs.T_base_camera, survey=True)
            T = self._tracked(obs, T_base_object) if obs.candidates else None
        if T is not None:
            if self._last_inliers and getattr(p, "lean", "auto") != "require":
                self.posed_looks.append(Sighting(dict(self._last_inliers), obs.T_base_camera, self.looks))
            return [self._leaning_together(obs, T)]
        return self._looks_together(obs, self.predict(obs, T_base_object), T_base_object) if obs.candidates else []

    def _leaning_together(self, obs: Observation, T: np.ndarray) -> np.ndarray:
        """T, or for a target lying across another (Perception.lean "require") the leaning pose all its looks so far
        give together (robot.geometry.pose.fit_leaning_looks), when it fits them within PREFERRED_LEAN_PX and leans."""
        p = self.perception
        if getattr(p, "lean", "auto") != "require" or not self._last_inliers:
            return T
        self.leaning_looks.append((dict(self._last_inliers), obs.T_base_camera))
        if len(self.leaning_looks) < 2:
            return T
        P = np.asarray(p.card.keypoints_3d, float)
        looks = [(P[sorted(k)], np.array([k[i] for i in sorted(k)], float), T_bc) for k, T_bc in self.leaning_looks]
        T_fused, err = fit_leaning_looks(looks, p.camera.K, p.camera.dist, T, p.table_z, p.card.size, lean_starts=5)
        rms = float(np.sqrt(np.mean(err ** 2)))
        if rms > PREFERRED_LEAN_PX or not MIN_LEAN_DEG <= lean_deg(T_fused) <= p.card.max_lean_deg:
            return T
        self.log(f"  target track: posed leaning from {len(looks)} looks together ({lean_deg(T_fused):.0f} deg, "
                 f"reproj {rms:.1f} px)")
        return T_fused

    def _tracked(self, obs: Observation, T_base_object: np.ndarray) -> np.ndarray | None:
        """The pose of the instance nearest the prediction (or of its keypoints near it), None when it has none or
        when that pose is a neighbour's (robot.geometry.footprint.same_instance: its footprint beside the estimate's)."""
        T = self._nearest_pose(obs, self.predict(obs, T_base_object))
        size = getattr(self.perception.card, "size", None)
        if T is not None and size is not None and not same_instance(T, T_base_object, size,
                                                                    may_cross=may_cross(self.perception.card)):
            d = np.linalg.norm(T[:2, 3] - T_base_object[:2, 3])
            self.log(f"  target track: that pose stands {100 * d:.1f} cm from the estimate, its footprint beside the "
                     "estimate's: a neighbour's")
            return None
        return T

    def _nearest_pose(self, obs: Observation, pred: np.ndarray) -> np.ndarray | None:
        """The pose of the instance whose keypoints lie nearest the prediction, within the gate (None if none)."""
        det = np.stack([instance_array(c.instance, len(pred)) for c in obs.candidates])
        cost = pair_costs(pred[None], det)[0]
        i = int(np.argmin(cost))
        gate = self.gate * self.perception.camera.width
        if not cost[i] <= gate:
            self.log(f"  target track: no instance within {gate:.0f} px of its prediction")
            return None
        c = obs.candidates[i]
        self.last_instance = c.instance.id
        self._last_inliers = {k: c.instance.keypoints[k] for k in c.pose.inliers if k in c.instance.keypoints} \
            if c.T_base_object is not None else {}
        self.log(f"  target track: instance {c.instance.id}, {cost[i]:.0f} px from its prediction")
        if c.T_base_object is not None:
            return c.T_base_object
        # no pose from all its keypoints (a neighbour's or a look-alike's mixed in): the ones that agree with the
        # prediction, once shifted by the median offset of all (the estimate so far may be a centimetre off)
        ks = [k for k in c.instance.keypoints if np.isfinite(pred[k]).all()]
        off = np.array([c.instance.keypoints[k] for k in ks], float) - pred[ks] if ks else np.zeros((0, 2))
        shift = np.median(off, axis=0) if len(ks) else np.zeros(2)
        near = {k: c.instance.keypoints[k] for k, d in zip(ks, off)
                if np.hypot(*(d - shift)) <= self.keypoint_gate * self.perception.camera.width}
        if len(near) < len(c.instance.keypoints):
            _, T = self.perception.pose_of(near, obs.T_base_camera)
            if T is not None:
                self.log(f"  target track: posed from the {len(near)} of its {len(c.instance.keypoints)} keypoints "
                         "near the prediction")
                return T
        return None

    def _looks_together(self, obs: Observation, pred: np.ndarray, T_base_object: np.ndarray) -> list[np.ndarray]:
        """Keep this look's keypoints near the prediction; the pose the looks kept so far give together when it is
        the target's (upright on a known table only: the servo's poses are fit there), else []."""
        p = self.perception
        gate = self.together_gate * p.camera.width
        ok = np.isfinite(pred).all(axis=1)
        for c in obs.candidates:
            near = {k: uv for k, uv in c.instance.keypoints.items()
                    if k < len(pred) and ok[k] and np.hypot(*(np.asarray(uv, float) - pred[k])) <= gate}
            if near:
                self.sightings.append(Sighting(near, obs.T_base_camera, self.looks, float(c.instance.score)))
        if getattr(p, "table_z", None) is None or not getattr(p, "upright", True):
            return []
        fits = [m for m in fit_instances(self.sightings, np.asarray(p.card.keypoints_3d, float), p.camera.K,
                                         p.camera.dist, p.table_z)
                if same_instance(m.T_base_object, T_base_object, p.card.size,
                                 may_cross=may_cross(p.card))]
        if not fits:
            return []
        m = min(fits, key=lambda m: float(np.linalg.norm(m.T_base_object[:2, 3] - T_base_object[:2, 3])))
        self.log(f"  target track: posed by {len(set(m.views))} looks together (keypoints {m.keypoint_ids}, reproj "
                 f"{m.rms_px:.1f} px)")
        return [m.T_base_object]
