"""The pick's chosen instance kept as one track across the servo's looks, instead of re-choosing it each look.

Between looks the arm moves, so the image-space motion model of anyokp.track does not apply; the track's
prediction in a new view is the card's 3D keypoints at the current estimate, projected into that view. Each look's
instances are compared to it with the tracker's cost (median distance over shared keypoint identities,
anyokp.track.pair_costs) under a gate: the target is the instance nearest its prediction, and when that instance
has no valid pose from all its keypoints, the pose is fit to those near their prediction (within 5 % of the image
width, after the median offset of all), and when that fails too the look returns nothing (the servo tries its next
view) rather than a neighbouring duplicate's pose, which the old nearest-pose match would have taken.
"""
from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from anyokp.track import instance_array, pair_costs

from .perceive import Observation, Perception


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

    def __call__(self) -> list[np.ndarray]:
        return self.observe().valid_poses()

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
        """Look once; the base-frame pose of the instance that continues the target's track ([] when none does)."""
        obs = self.observe()
        self.last_instance = None
        if not obs.candidates:
            return []
        pred = self.predict(obs, T_base_object)
        det = np.stack([instance_array(c.instance, len(pred)) for c in obs.candidates])
        cost = pair_costs(pred[None], det)[0]
        i = int(np.argmin(cost))
        gate = self.gate * self.perception.camera.width
        if not cost[i] <= gate:
            self.log(f"  target track: no instance within {gate:.0f} px of its prediction")
            return []
        c = obs.candidates[i]
        self.last_instance = c.instance.id
        self.log(f"  target track: instance {c.instance.id}, {cost[i]:.0f} px from its prediction")
        if c.T_base_object is not None:
            return [c.T_base_object]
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
                return [T]
        return []
