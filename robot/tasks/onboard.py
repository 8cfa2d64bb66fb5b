"""`python -m robot.onboard --object NAME --out DIR`: a new object without CAD, from views the robot takes itself.

The user gives the first view's 2D keypoints (a `support.json` for the image taken at the first pose; in sim the
projection of the object's keypoints in that view stands in for the clicks, the only ground truth used). The wrist
camera then visits N views on a cap around the object; in each, the prototypes learned so far detect the keypoints,
and the detections that agree with the views before (reprojection, or the two-view geometry) become a new support
view. Every keypoint is triangulated in the base frame from all views that found it (robot.geometry.triangulate), and its
depth along the click's ray is then fixed by photo-consistency with all views (robot.geometry.ray_refine). The points are
expressed in a table-top object frame: origin on the table under the keypoints' centroid, z up (the base z axis,
the table normal), x towards the first keypoint. Written to DIR (atomically, as one folder): card.yaml,
prototypes.okp (all views), views/view_NN.png + .json (support JSON + the camera pose), report.json.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from robot.backends.base import CameraInfo, RobotBackend
from robot.errors import RobotError
from robot.geometry.frames import look_at
from robot.geometry.triangulate import TriangulationError, project, projection_matrix, triangulate
from robot.motion.controller import Controller
from robot.motion.kinematics import build_kinematics
from robot.tasks.onboard_evidence import Evidence, other_views_evidence, truth_error_mm

#: The onboarding output folder's files (DESIGN.md, "Second wave").
CARD, PROTOTYPES, REPORT, VIEWS = "card.yaml", "prototypes.okp", "report.json", "views"


@dataclass
class OnboardConfig:
    """How the views are chosen and which detections are trusted."""

    views: int = 9  # support views in all, the user's first one included (9 reach +-75 deg of azimuth from the first)
    #: (azimuth from the first view, elevation or None for the first view's), in the order they are tried: steps of
    #: 25 deg at the first view's elevation, with lower views between them (their epipolar lines cross the others')
    poses_deg: tuple[tuple[float, float | None], ...] = (
        (25.0, None), (-25.0, None), (0.0, 40.0), (50.0, None), (-50.0, None), (40.0, 40.0), (-40.0, 40.0),
        (75.0, None), (-75.0, None), (100.0, None), (-100.0, None), (125.0, None), (-125.0, None))
    min_elevation_deg: float = 35.0  # steeper than this above the table
    #: views taken once a placement's keypoints are placed, from where the object is detected later (farther and
    #: lower than the cap, as the pick's survey and a camera across the table see it): (azimuth from the first view,
    #: elevation, distance over the first view's), tried in this order. They add support views, not depth: their
    #: keypoints are the placed points' projections where the view's patch matches, as in every view.
    working_poses_deg: tuple[tuple[float, float, float], ...] = (
        (0.0, 45.0, 1.35), (45.0, 45.0, 1.35), (-45.0, 45.0, 1.35), (0.0, 70.0, 1.35), (90.0, 45.0, 1.35),
        (-90.0, 45.0, 1.35), (60.0, 70.0, 1.35), (-60.0, 70.0, 1.35), (135.0, 45.0, 1.35), (-135.0, 45.0, 1.35))
    working_views: int = 0  # how many of those (0: none)
    accept_px: float = 6.0  # a detection agreeing with the views so far within this is added to its view
    triangulate_px: float = 4.0  # a view whose observation is off by more is rejected at the final triangulation
    min_angle_deg: float = 5.0  # rays of a keypoint must be at least this far apart
    min_view_keypoints: int = 3  # a view with fewer consistent detections adds nothing
    #: in-plane rotations learned on top of every view of the final prototypes (anyokp.views; () keeps the model's own):
    #: the views are taken with the camera upright, but the object may lie turned in a later image
    rotations: tuple[float, ...] = ()
    scales: tuple[float, ...] = (1.0,)  # scaled copies of every view in the final prototypes (not while surveying)
    patch_px: int = 10  # half-size of the patch a detection is refined with
    search_px: int = 12  # how far (px) refinement may move a detection
    min_ncc: float = 0.6  # refinement below this correlation keeps the detection as it was
    ray_patch_px: int = 6  # half-size of the first view's patch swept along a keypoint's ray
    min_ray_ncc: float = 0.5  # a ray fit scoring less places nothing (with one view >= view_ncc at least)
    view_ncc: float = 0.8  # a view whose patch correlates this well at the fit sees the keypoint
    chain_views: bool = True  # a view so found serves in turn as the reference for its own neighbours
    min_keypoint_height_m: float = 0.004  # keypoints lie on the object, at least this far above the table
    lone_depth_margin: float = 0.1  # a keypoint no two detections triangulate needs a ray fit this clear of rivals
    #: a ray fit lower than this above the table, of a keypoint no other view detects, is not trusted (measured: the
    #: screwdriver's butt_end, clicked on its rounded end, placed 6-9 mm above the table, 2 cm under its true height)
    low_unconfirmed_m: float = 0.01
    min_depth_margin: float = 0.05  # the ray fit must beat any other depth along the ray (> 5 mm away) by this
    drop_unconfirmed: bool = False  # leave out keypoints no second view confirms (else: an error, exit 2)
    placements: int = 1  # the object shown this many times, turned on the table in between (its other sides)
    register_m: float = 0.005  # a later placement's shared keypoints must fit the first's within this
    #: where one view cannot fix a keypoint's depth, ask for its position in a second view (setup.second_click) and
    #: place it by the two exact rays; in up to this many views, those whose ray meets the first's at an angle in
    #: second_click_deg, nearest 40 deg first (0: never ask)
    second_click_views: int = 3
    second_click_deg: tuple[float, float] = (15.0, 70.0)
    #: a ray fit whose score stays within 0.02 of its best over this much of the ray (m) does not fix the depth (an
    #: outline, or an edge along the epipolar lines; set on seeds 101-505 and 0: 16 of the 18 keypoints placed > 4 mm
    #: off reach 5 mm, and 26 % of those within 2.5 mm): it is asked a second click, else refused
    wide_peak_m: float = 0.005
    #: where no view taken shows the keypoint for a second click, up to this many new views aimed at it are taken,
    #: one at each of these angles from the first view's ray in turn (a rounded end hides from some, not all)
    aimed_views: int = 3
    aimed_tilts_deg: tuple[float, ...] = (40.0, 25.0, 55.0)
    #: a ray fit whose smaller patch (ray_refine's small_radius, 3 px) fits this far (m) from it along the ray, with
    #: an NCC of small_patch_ncc at least, is asked a second click, else refused (set on the bench's saved views of
    #: seeds 101-505 and 606-1111: 22 of the 29 keypoints placed > 4 mm off reach 2 mm, 21 of the 180 within 2.5 mm)
    small_patch_shift_m: float = 0.002
    small_patch_ncc: float = 0.5
    #: as is a ray fit against_views of whose views correlate below against_ncc at it (the extinguisher's gauge: 2
    #: of the 29 > 4 mm off, 1 of the 180 within 2.5 mm)
    against_ncc: float = -0.3
    against_views: int = 2
    #: as is a ray fit of a keypoint detected in few_detections views at most (the clicked one included) that some
    #: other view scores below disagree_ncc at: little evidence, and a view that sees another surface there (set on
    #: seeds 101-1616: all 6 screwdriver butt_ends placed > 5 mm off so, and 3 of the 251 keypoints within 2.5 mm)
    few_detections: int = 2
    disagree_ncc: float = 0.15
    #: as is a ray fit whose smaller patch fits small_far_m away or more at an NCC of small_far_ncc at least (a
    #: weaker patch, but far: the screwdriver's butt_end on 1616 and 2121, 8.5 and 10 mm at NCC about 0.3-0.5; no
    #: keypoint within 2.5 mm on seeds 101-2121 fits so)
    small_far_m: float = 0.005
    small_far_ncc: float = 0.2
    #: as is a ray fit whose peak is soft_width_m wide at least (under wide_peak_m), whose rival peak is within
    #: soft_margin of it and whose 2D detections miss it by soft_residual_px RMS at least: three soft signs together
    #: (set on seeds 606-2121: every watering-can handle_top, 3-5 mm off on a plain capsule's outline, 8 of the 15
    #: keypoints > 3 mm off, and 13 of the 229 within 2.5 mm)
    soft_width_m: float = 0.003
    soft_margin: float = 0.35
    soft_residual_px: float = 2.5
    #: as is a ray fit whose rival peak is within near_margin of it and that near_against_views of its views see
    #: inverted (below against_ncc): two weak signs at once (set on seeds 101-2626: the extinguisher's gauge on 606
    #: and 2626, 9.0 and 8.6 mm off, 2 of the 30 keypoints > 5 mm off, and 1 of the 402 within 2.5 mm)
    near_margin: float = 0.1
    near_against_views: int = 1
    #: as is a ray fit that the evidence independent of it disagrees with (robot.tasks.onboard_evidence): the other
    #: views' detections, triangulated among themselves, lie others_depth_mm or more from it along the click's ray,
    #: or, where they do not triangulate, one of them lies others_px or more off its projection (set on seeds
    #: 2727-3131, see docs/benchmarks.md: the extinguisher's gauge on 2727 and nozzle on 2929, 8.4 and 14.6 mm off)
    others_depth_mm: float = 5.0
    others_px: float = 10.0
    #: as is a ray fit that fewer than others_min_detections other views detected: nothing independent of the fit
    #: can check its depth (set on seeds 3232-3636: the hammer's face on 3232, 9.3 mm off, one other detection 6.3 px
    #: off; 1 of the 145 keypoints on 2727-3131 and 1 on 3232-3636 asked so)
    others_min_detections: int = 2
    #: up to this many keypoints more, asked off the line where the placed ones cannot fix the pose's rotation
    more_keypoints: int = 2


@dataclass
class OnboardSetup:
    """What onboarding needs, whatever the backend: a robot behind the safety layer, its camera, the table."""

    backend: RobotBackend
    camera: CameraInfo
    T_tool0_camera: np.ndarray
    table_z: float  # table top height in the base frame
    first_joints: np.ndarray
    first_clicks: Callable[[np.ndarray], tuple[list[str], np.ndarray]]  # image at the first pose -> names, (K, 2)
    closers: list[Callable[[], None]] = field(default_factory=list)
    truth_keypoints: Callable[[], np.ndarray] | None = None  # sim: true 3D keypoints, for the report only
    truth_view: Callable[[np.ndarray], tuple[list[str], np.ndarray]] | None = None  # sim: true 2D keypoints of a view
    robot_model: str = "ur5"  # robot.arms.ur_models name: the kinematics the views are planned with
    #: before placement p (1, 2, ...): the object is turned on the table (sim: the stand-in does it; a robot: the
    #: user, asked to); gets the keypoint names placed so far
    next_placement: Callable[[int, list[str]], None] | None = None
    #: a second click: (keypoint name, a view already taken, its index) -> the keypoint's pixel there (distorted, as
    #: seen), or None when it cannot be seen there (sim: the stand-in answers from the view's ground truth)
    second_click: Callable[[str, "View", int], np.ndarray | None] | None = None
    #: one more keypoint where the placed ones cannot fix the pose's rotation: (names placed, the views taken, the
    #: direction (base frame) from their centroid where one helps most) -> {keypoint name: [(view index, pixel
    #: (distorted)), ...]} clicked in two views or more (sim: the stand-in clicks those it sees; None: not asked)
    more_clicks: Callable[[list[str], list["View"], np.ndarray], dict[str, list[tuple[int, np.ndarray]]]] | None = None


@dataclass
class View:
    """One accepted support view: image, camera pose, and its keypoints by name."""

    rgb: np.ndarray
    T_base_camera: np.ndarray
    joints: np.ndarray
    keypoints: dict[str, np.ndarray]
    source: str  # "user", "detected" (on the cap) or "working" (a working-distance view)
    truth: dict[str, list[float]] | None = None  # sim only: the true visible keypoints (evaluation, never used)
    placement: int = 0  # which placement of the object it was taken in (0: the first)


@dataclass
class Placement:
    """One placement of the object: its views (the first has the user's clicks, base frame as measured) and the 3D
    point of each keypoint clicked there (same frame), with the views that see it (indices into `visited`)."""

    names: list[str]
    visited: list[View]
    grays: list[np.ndarray]
    points: dict[str, np.ndarray]
    seen: dict[str, list[int]]
    report: dict[str, dict]
    dropped: list[str]
    skipped: list[int]
    registration: dict = field(default_factory=lambda: {"placement": 0})
    refused: dict = field(default_factory=dict)  # keypoints left out because their depth was not fixed: why
    G: np.ndarray = field(default_factory=lambda: np.eye(4))  # its base frame -> the first placement's


class Onboarder:
    """Runs the onboarding on a prepared setup; `run()` returns the card, prototypes, views and report in memory."""

    def __init__(self, setup: OnboardSetup, okp, config: OnboardConfig | None = None, log: Callable[[str], None] | None = None,
                 dry_run: bool = False, recording=None) -> None:
        from anyokp.cli_io import log as stderr_log

        self.s, self.okp, self.cfg = setup, okp, config or OnboardConfig()
        self.log = log or stderr_log
        self.dry_run = dry_run
        self.kin = build_kinematics(setup.robot_model, T_tool0_camera=setup.T_tool0_camera)
        self.recording = recording  # robot.io.recording.RobotRecording (--record / --foxglove) or None
        if recording is not None:
            recording.start(setup.backend, self.kin, setup.camera, setup.T_tool0_camera)
            inner = self.log

            def log_both(line: str) -> None:
                inner(line)
                recording.log(line)
            self.log = log_both
        self.ctrl = Controller(self.kin)
        self.K = setup.camera.K

    # -- geometry -------------------------------------------------------------------------------------------
    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Pixels without lens distortion (pinhole K), what triangulation assumes."""
        uv = np.asarray(uv, np.float64).reshape(-1, 1, 2)
        if not np.any(self.s.camera.dist):
            return uv.reshape(-1, 2)
        return cv2.undistortPoints(uv, self.K, self.s.camera.dist, P=self.K).reshape(-1, 2)

    def centre_estimate(self, T_base_camera: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Where the clicked keypoints' rays meet a plane 4 cm above the table: a first guess of the object's centre."""
        d = np.c_[self.undistort(uv), np.ones(len(uv))] @ np.linalg.inv(self.K).T @ T_base_camera[:3, :3].T
        o = T_base_camera[:3, 3]
        z = self.s.table_z + 0.04
        ok = d[:, 2] < -1e-6
        if not ok.any():
            raise RobotError("the first view does not look down at the table: start from a pose that sees the object "
                             "from above")
        t = (z - o[2]) / d[ok, 2]
        return (o + t[:, None] * d[ok]).mean(axis=0)

    def plan(self, T_first: np.ndarray, q_first: np.ndarray, centre: np.ndarray,
             poses: tuple[tuple[float | None, ...], ...] | None = None, n: int | None = None,
             q_start: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """Reachable camera poses around `centre`, (joints, T_base_camera, azimuth offset) for up to n of them in
        the order given: by default the cap at the first view's distance (views-1 of `poses_deg`); `poses` are
        (azimuth offset, elevation or None for the first view's[, distance over the first view's]) in degrees."""
        rel = T_first[:3, 3] - centre
        dist = float(np.linalg.norm(rel))
        az0 = float(np.arctan2(rel[1], rel[0]))
        el0 = float(np.arcsin(np.clip(rel[2] / dist, -1, 1)))
        poses = self.cfg.poses_deg if poses is None else poses
        n = self.cfg.views - 1 if n is None else n
        out, q_seed, skipped = [], q_first, 0
        for daz, el_deg, *factor in poses:
            if len(out) + skipped >= n:
                break
            el = max(el0 if el_deg is None else np.radians(el_deg), np.radians(self.cfg.min_elevation_deg))
            az = az0 + np.radians(daz)
            r = dist * (factor[0] if factor else 1.0)
            eye = centre + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            if eye[2] < self.s.table_z + 0.15:
                continue
            T = look_at(eye, centre)
            q_from = out[-1][0] if out else (q_first if q_start is None else q_start)  # where the arm comes from
            q_up = q_first.copy()  # the first view's elbow-up posture turned toward the eye
            q_up[0] += float(np.arctan2(eye[1], eye[0]) - np.arctan2(T_first[1, 3], T_first[0, 3]))
            through_table = False  # a solution converged, but the arm would pass through the table to it
            # then pulled toward the first view's posture, then from that posture turned toward the eye
            for seed, posture in ((q_seed, None), (q_from, q_first), (q_up, q_up)):
                res = self.ctrl.solve_ik(seed, T, "camera", q_posture=posture, max_steps=800)
                if not (res.converged and self.kin.within_limits(res.q)):
                    continue
                if self.clear_of_table(q_from, res.q):
                    out.append((res.q, T, daz))
                    break
                through_table = True
            else:
                if through_table:  # left out, not replaced: the views asked stay the same whatever the IK finds
                    skipped += 1
                    self.log(f"  the view at azimuth {daz:+.0f} deg is left out: the arm would pass through the "
                             "table to reach it")
        return out

    #: frames that must stay above the table top by their margin (m) at a view and on the joint move to it
    TABLE_CLEARANCE = (("forearm_link", 0.06), ("wrist_1_link", 0.05), ("wrist_2_link", 0.05),
                       ("wrist_3_link", 0.05), ("camera", 0.05))

    def clear_of_table(self, q_from: np.ndarray, q_to: np.ndarray, samples: int = 12) -> bool:
        """Whether the arm stays above the table on the joint-linear move q_from -> q_to (an IK solution can put
        the upper arm through the table: the sim's arm then stops on it, a real one protective-stops)."""
        for a in np.linspace(0.0, 1.0, samples):
            q = (1 - a) * np.asarray(q_from, float) + a * np.asarray(q_to, float)
            if any(self.kin.fk(q, f)[2, 3] < self.s.table_z + m for f, m in self.TABLE_CLEARANCE):
                return False
        return True

    # -- the run --------------------------------------------------------------------------------------------
    def run(self) -> dict:
        """For each placement of the object: first view + clicks -> views around it -> its keypoints on their rays;
        then the placements registered into the first one, the card's frame and the multi-view prototypes."""
        placements: list[Placement] = []
        placed: dict[str, np.ndarray] = {}  # every keypoint placed so far, in the first placement's base frame
        for p in range(self.cfg.placements):
            if p > 0:
                if self.s.next_placement is None:
                    raise RobotError("this setup cannot have the object turned: use --placements 1")
                self.s.backend.move_joints(self.s.first_joints, 0.5, 1.0)
                self.s.next_placement(p, [n for q in placements for n in q.points])
            got = self.survey(p, placements)
            if isinstance(got, dict):  # dry run: the first placement's plan
                return got
            if got is not None and p > 0:
                try:
                    got.G = self.register(p, got, placed)
                except RobotError as e:
                    got = self._left_out(p, str(e).removeprefix(f"placement {p + 1} "))
            if got is not None:
                placements.append(got)
                for n, X in got.points.items():
                    placed.setdefault(n, (got.G @ np.r_[X, 1.0])[:3])
        if placements:
            self.more_keypoints(placements[0], placed)
        self.s.backend.move_joints(self.s.first_joints, 0.5, 1.0)
        return self.assemble(placements)

    def more_keypoints(self, pl: Placement, placed: dict[str, np.ndarray]) -> None:
        """Where the keypoints placed fix the pose's rotation poorly (onboard_posability.rotation_conditioning), one
        more keypoint off their line, clicked by the user in views already taken (setup.more_clicks) and triangulated
        from those exact rays, into the first placement; up to cfg.more_keypoints times."""
        from robot.tasks.onboard_posability import (MAX_ROTATION_DEG, add_direction, direction_words,
                                                    rotation_conditioning, servo_distance)

        hw = (self.s.camera.height, self.s.camera.width)
        for _ in range(self.cfg.more_keypoints):
            names = list(placed)
            X = np.array([placed[n] for n in names])
            T_bo = object_frame(X, self.s.table_z)
            kp3 = (np.c_[X, np.ones(len(X))] @ np.linalg.inv(T_bo).T)[:, :3]
            dist = servo_distance(card_size(kp3), self.K, hw)
            rot, axis = rotation_conditioning(kp3, self.K, dist)
            if rot <= MAX_ROTATION_DEG or self.s.more_clicks is None:
                return  # a card still weak is refused by the posability check, saying where to add a keypoint
            want = add_direction(kp3, self.K, dist, axis)
            why = (f"its {len(names)} keypoints fix the pose's rotation about the object axis "
                   f"{np.round(axis, 2).tolist()} to {rot:.1f} deg per px only (limit {MAX_ROTATION_DEG:.0f})")
            self.log(f"posability: {why}: click one more keypoint well off their line (best {direction_words(want)}) "
                     "in two of the views taken")
            best = None
            for name, clicks in self.s.more_clicks(names, pl.visited, T_bo[:3, :3] @ want).items():
                if name in placed or len(clicks) < 2:
                    continue
                try:
                    t = triangulate([self.K] * len(clicks), [pl.visited[i].T_base_camera for i, _ in clicks],
                                    self.undistort(np.array([uv for _, uv in clicks], float)),
                                    self.cfg.triangulate_px, self.cfg.min_angle_deg, name)
                except TriangulationError as e:
                    self.log(f"{name}: its clicks do not meet ({e})")
                    continue
                if len(t.inliers) < 2 or t.point[2] < self.s.table_z + self.cfg.min_keypoint_height_m:
                    continue
                new = (np.linalg.inv(T_bo) @ np.r_[t.point, 1.0])[:3]
                r = rotation_conditioning(np.vstack([kp3, new]), self.K, dist)[0]
                if best is None or r < best[0]:
                    best = (r, name, t, [clicks[k][0] for k in t.inliers])
            if best is None:
                self.log("posability: no keypoint off their line was clicked in two views that meet")
                return
            r, name, t, views = best
            pl.names.append(name)
            pl.points[name] = placed[name] = t.point
            pl.seen[name] = sorted(views)
            pl.report[name] = {"method": "added off the line", "asked_because": why, "clicked_in_view": views[0],
                               "views": sorted(views), "detected_in": [], "residual_px": round(float(t.rms_px), 3),
                               "rotation_deg_1px_after": round(r, 2)}
            self.log(f"keypoint '{name}': added off the line, clicked in views {sorted(views)} ({t.rms_px:.2f} px): "
                     f"the rotation is now fixed to {r:.1f} deg per px")

    def survey(self, p: int, before: list[Placement]) -> Placement | dict | None:
        """One placement: the views around the object, each adding its consistent detections as a support view, and
        the depth of every keypoint clicked in its first view (None: a later placement left out, with a warning)."""
        from anyokp.cli_io import progress
        from anyokp.views import SupportView

        b = self.s.backend
        if not self.dry_run:
            b.move_joints(self.s.first_joints, 0.5, 1.0)
        q0 = b.joint_positions()
        T0 = b.tcp_pose() @ self.s.T_tool0_camera
        rgb0 = b.camera_frame()
        names, uv0 = self.s.first_clicks(rgb0)
        tag = "" if self.cfg.placements == 1 else f"placement {p + 1}: "
        if self.recording is not None:
            self.recording.phase(f"{tag}first view", f"{len(names)} keypoint(s) clicked")
            self.recording.look(rgb0, names, uv0, "clicked")
        if p == 0 and len(names) < 4:
            raise RobotError(f"the first view has {len(names)} keypoints: click at least 4 (a pose needs 4)")
        placed = [n for q in before for n in q.points]
        if p > 0 and len([n for n in names if n in placed]) < 2:
            return self._left_out(p, f"its first view has {len([n for n in names if n in placed])} of the keypoints "
                                     f"placed before ({', '.join(placed)}): click at least 2 of them, to register it")
        centre = self.centre_estimate(T0, uv0)
        plan = self.plan(T0, q0, centre)
        working = self.plan(T0, q0, centre, self.cfg.working_poses_deg, self.cfg.working_views,
                            q_start=plan[-1][0] if plan else None)
        self.log(f"onboarding: {tag}object near ({centre[0]:.3f}, {centre[1]:.3f}) m in the base frame; "
                 f"{len(plan)} more view(s) reachable of {self.cfg.views - 1} asked"
                 + (f", {len(working)} working-distance view(s) of {self.cfg.working_views}"
                    if self.cfg.working_views else ""))
        for i, (q, T, daz) in enumerate(plan + working, 1):
            c = T[:3, 3]
            kind = "working view" if i > len(plan) else "view"
            self.log(f"  {kind} {i}: azimuth {daz:+.0f} deg from the first, camera at ({c[0]:.3f}, {c[1]:.3f}, "
                     f"{c[2]:.3f}) m, joints {np.round(q, 3).tolist()}")
        if not plan:
            raise RobotError("no view around the object is reachable: move the object closer to the robot's "
                             "workspace centre")
        if self.dry_run:
            if self.cfg.placements > 1:
                self.log(f"then {self.cfg.placements - 1} more placement(s): the object turned, the same views again")

            def rows(views, kind):
                return [{"joints": np.round(q, 5).tolist(), "azimuth_deg": daz, "kind": kind,
                         "camera_position": np.round(T[:3, 3], 4).tolist(),
                         "distance_m": round(float(np.linalg.norm(T[:3, 3] - centre)), 4)} for q, T, daz in views]

            return {"dry_run": True, "placements": self.cfg.placements,
                    "planned_views": rows(plan, "cap") + rows(working, "working")}
        views = [View(rgb0, T0, q0, dict(zip(names, np.asarray(uv0, float))), "user", self._truth(rgb0), p)]
        protos = self.okp.learn_views([SupportView(rgb0, dict(zip(names, uv0)))])
        skipped = []
        for i, (q, T_plan, daz) in enumerate(progress(plan, desc=f"onboarding {tag}views", unit="view"), 1):
            if self.recording is not None:
                self.recording.phase(f"{tag}view {i}", f"azimuth {daz:+.0f} deg")
            b.move_joints(q, 0.5, 1.0)
            T = b.tcp_pose() @ self.s.T_tool0_camera
            rgb = b.camera_frame()
            det = self.okp.detect(rgb, protos)
            self.refine(det, protos.names, views, rgb, T)
            kept = self.consistent_detection(det, protos.names, views, T, centre)
            if self.recording is not None:
                self.recording.look(rgb, list(kept), list(kept.values()), "kept")
            if len(kept) < self.cfg.min_view_keypoints:
                self.log(f"{tag}view {i}: {len(kept)} detection(s) agree with the views so far; none learned from it")
                skipped.append(View(rgb, T, b.joint_positions(), {}, "detected", self._truth(rgb), p))
                continue
            views.append(View(rgb, T, b.joint_positions(), kept, "detected", self._truth(rgb), p))
            protos = self.okp.add_views(protos, [SupportView(rgb, kept)])
            self.log(f"{tag}view {i}: added with {len(kept)} keypoint(s): {', '.join(kept)}")
        try:
            placement = self.place(names, views, skipped, centre, need=4 if p == 0 else 2)
        except RobotError as e:
            if p == 0:
                raise
            return self._left_out(p, str(e))
        if self.recording is not None:
            self.recording.phase(f"{tag}placed", f"{len(placement.points)} keypoint(s) on their rays")
            self.recording.points(placement.points, f"placement_{p + 1}")
        for q, _, _ in progress(working, desc=f"onboarding {tag}working-distance views", unit="view"):
            b.move_joints(q, 0.5, 1.0)
            rgb = b.camera_frame()
            placement.visited.append(View(rgb, b.tcp_pose() @ self.s.T_tool0_camera, b.joint_positions(), {},
                                          "working", self._truth(rgb), p))
            placement.grays.append(self.gray(rgb))
        return placement

    def _left_out(self, p: int, why: str) -> None:
        """A later placement that cannot be used: an error, or (--drop-unconfirmed) a warning and the others kept."""
        if not self.cfg.drop_unconfirmed:
            raise RobotError(f"placement {p + 1}: {why}; or pass --drop-unconfirmed to go on without it")
        self.log(f"warning: placement {p + 1} left out: {why} (--drop-unconfirmed)")
        return None

    def _truth(self, rgb: np.ndarray) -> dict[str, list[float]] | None:
        if self.s.truth_view is None:
            return None
        n, uv = self.s.truth_view(rgb)
        return {k: np.round(p, 3).tolist() for k, p in zip(n, uv)}

    def refine(self, det, names: list[str], views: list[View], rgb: np.ndarray, T: np.ndarray) -> None:
        """Move each detected keypoint to the best normalised cross-correlation, within a few grid cells, of its
        patch in the nearest view that has it (cap views share its distance): the 64x64 grid alone is 10 px coarse."""
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        r, search = self.cfg.patch_px, self.cfg.search_px
        for inst in det.instances:
            for k, uv in list(inst.keypoints.items()):
                have = [v for v in views if names[k] in v.keypoints]
                if not have:
                    continue
                ref = min(have, key=lambda v: np.arccos(np.clip(v.T_base_camera[:3, 2] @ T[:3, 2], -1, 1)))
                g_ref = cv2.cvtColor(ref.rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
                u0, v0 = ref.keypoints[names[k]]
                # cap views keep the first view's distance: the patch needs no rescaling
                tpl = cv2.getRectSubPix(g_ref, (2 * r + 1, 2 * r + 1), (float(u0), float(v0)))
                win = cv2.getRectSubPix(gray, (2 * (r + search) + 1, 2 * (r + search) + 1), (float(uv[0]), float(uv[1])))
                if tpl.std() < 4.0:
                    continue  # a flat patch: nothing to correlate
                res = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED)
                _, score, _, (bx, by) = cv2.minMaxLoc(res)
                if score < self.cfg.min_ncc:
                    continue
                dx, dy = _subpixel_peak(res, bx, by)
                inst.keypoints[k] = (float(uv[0]) + bx + dx - search, float(uv[1]) + by + dy - search)

    def consistent_detection(self, det, names: list[str], views: list[View], T: np.ndarray, centre: np.ndarray
                             ) -> dict[str, np.ndarray]:
        """The detected instance that agrees best with the views so far, reduced to its agreeing keypoints.

        A keypoint seen in 2+ views must reproject within accept_px; one seen once must triangulate with that
        view to a point above the table near the object within accept_px; a new name is taken only from an
        instance that already agrees on 2+ keypoints.
        """
        best: dict[str, np.ndarray] = {}
        for inst in det.instances:
            kept, new = {}, {}
            for k, uv in inst.keypoints.items():
                name = names[k]
                obs = [(v.T_base_camera, v.keypoints[name]) for v in views if name in v.keypoints]
                q = np.asarray(uv, float)
                if not obs:
                    new[name] = q
                elif self._agrees(obs, T, q, centre, name):
                    kept[name] = q
            if len(kept) >= 2:
                kept.update(new)
            if len(kept) > len(best):
                best = kept
        return best

    def _agrees(self, obs: list, T: np.ndarray, uv: np.ndarray, centre: np.ndarray, name: str) -> bool:
        Ts = [o[0] for o in obs] + [T]
        pix = self.undistort(np.array([o[1] for o in obs] + [uv]))
        try:
            t = triangulate([self.K] * len(Ts), Ts, pix, self.cfg.accept_px, self.cfg.min_angle_deg, name)
        except TriangulationError:
            return False
        X = t.point
        return (len(Ts) - 1 in t.inliers and X[2] > self.s.table_z - 0.01 and np.linalg.norm(X[:2] - centre[:2]) < 0.3
                and t.residuals_px[-1] < self.cfg.accept_px)

    def place(self, names: list[str], views: list[View], skipped: list[View], centre: np.ndarray,
              need: int = 4) -> Placement:
        """Every keypoint clicked in this placement's first view in 3D (this placement's base frame).

        A keypoint's 3D point lies on the first view's ray through its click, at the depth that is most
        photo-consistent with all views (robot.geometry.ray_refine), searched around the triangulation of its detections
        where they triangulate; a keypoint whose depth no view confirms, or is ambiguous, is an error (or left out).
        """
        from robot.geometry.ray_refine import refine_on_ray

        visited = [views[0]] + sorted(views[1:] + skipped, key=lambda v: v.T_base_camera[:3, 3].tolist())
        grays = [self.gray(v.rgb) for v in visited]
        T0 = visited[0].T_base_camera
        points, seen, report, dropped = {}, {}, {}, []
        uncertain: dict[str, str] = {}  # keypoints whose ray fit is in doubt and that no second click placed: why
        for name in names:
            obs = [(i, v) for i, v in enumerate(visited) if name in v.keypoints]
            t = None
            if len(obs) >= 2:
                try:
                    t = triangulate([self.K] * len(obs), [v.T_base_camera for _, v in obs],
                                    self.undistort(np.array([v.keypoints[name] for _, v in obs])),
                                    self.cfg.triangulate_px, self.cfg.min_angle_deg, name)
                except TriangulationError as e:
                    self.log(f"{name}: {e}; trying photo-consistency along the first view's ray")
            uv0 = self.undistort(np.asarray(visited[0].keypoints[name])[None])[0]
            X0 = t.point if t is not None else _closest_on_ray(self.K, T0, uv0, centre)
            span = 0.03 if t is not None else 0.08  # triangulations of 2D detections are off by up to ~2.5 cm
            fit = refine_on_ray(self.K, T0, grays[0], uv0, [(g, v.T_base_camera) for g, v in zip(grays[1:], visited[1:])],
                                X0, radius=self.cfg.ray_patch_px, span_m=span,
                                min_z=self.s.table_z + self.cfg.min_keypoint_height_m)
            sees = [] if fit is None else [i + 1 for i, c in enumerate(fit.per_view) if c >= self.cfg.view_ncc]
            why = self._unconfirmed_why(fit, t is not None, sees, len(obs))
            if why is None and len(obs) < 2 and fit.point[2] < self.s.table_z + self.cfg.low_unconfirmed_m:
                why = (f"its depth fit lies {1000 * (fit.point[2] - self.s.table_z):.0f} mm above the table and no "
                       "other view detects it: the click's patch may show the table past the object's outline")
            det_px = None if fit is None else self._detections_rms(fit.point, [(visited[i], v.keypoints[name])
                                                                             for i, v in obs])
            ev = None if fit is None else other_views_evidence(
                self.K, T0, fit.point, [v.T_base_camera for i, v in obs if i > 0],
                self.undistort(np.array([v.keypoints[name] for i, v in obs if i > 0]).reshape(-1, 2)),
                self.cfg.triangulate_px, self.cfg.min_angle_deg)
            doubt = None if why is not None else self._uncertain_why(fit, len(obs), det_px, ev)
            why = why or doubt
            two = None if why is None else self.second_click(name, why, visited, uv0, fit.point if doubt else X0)
            if two is not None:
                points[name], seen[name] = two[0], [0, two[1]]
                report[name] = {"method": "second click", "asked_because": why, "second_view": two[1],
                                "views": [0, two[1]], "detected_in": [i for i, _ in obs], "residual_px": two[2]}
                if two[1] >= len(visited):
                    report[name]["second_view"] = "aimed"
                    report[name]["views"] = seen[name] = [0]
                continue
            if doubt:
                uncertain[name] = why
                why = None
            if why is not None:
                if not self.cfg.drop_unconfirmed:
                    raise RobotError(f"keypoint '{name}': {why}; click it where it is clearly visible and seen face-on, "
                                     "add views (--views), or pass --drop-unconfirmed to leave it out")
                self.log(f"warning: keypoint '{name}': {why}: left out of the card (--drop-unconfirmed)")
                dropped.append(name)
                continue
            points[name], seen[name] = fit.point, [0] + sees
            rep = {"method": "ray photo-consistency", "ncc": round(fit.ncc, 3),
                   "depth_margin": round(fit.ncc - fit.rival_ncc, 3), "peak_width_mm": round(1000 * fit.peak_width_m, 1),
                   "small_patch_mm": round(1000 * fit.small_shift_m, 1), "small_ncc": round(fit.small_ncc, 3),
                   "view_ncc": np.round(fit.per_view, 3).tolist()}
            rep.update(views=seen[name], detected_in=[i for i, _ in obs],
                       residual_px=None if det_px is None else round(det_px, 3), **ev.to_json())
            truth = self._truth_error(name, fit.point, visited)
            if truth is not None:
                rep["sim_truth"] = truth
            report[name] = rep
        refused = self.settle_uncertain(uncertain, points, seen, report, dropped, need)
        if len(points) < need:
            raise RobotError(f"only {len(points)} keypoints could be placed in 3D: "
                             + ("a pose needs 4" if need == 4 else f"registering a placement needs {need}"))
        skipped_idx = [i for i, v in enumerate(visited) if any(v is w for w in skipped)]
        return Placement(list(names), visited, grays, points, seen, report, dropped, skipped_idx, refused=refused)

    def settle_uncertain(self, uncertain: dict[str, str], points: dict, seen: dict, report: dict, dropped: list,
                         need: int) -> dict[str, str]:
        """Keypoints whose depth fit is in doubt (_uncertain_why) and that no second click placed: refused (left out,
        reported) while `need` keypoints remain, else kept with a warning and `depth_uncertain` in the report;
        returns the refused."""
        refused = {}
        keep = len(points) - len(uncertain) < need
        for name, why in uncertain.items():
            if keep:
                self.log(f"warning: keypoint '{name}' kept with an uncertain depth: {why}, no second click placed it, "
                         f"and the card needs {need} keypoints; it may be several mm off")
                report[name]["depth_uncertain"] = why
                continue
            self.log(f"warning: keypoint '{name}' refused: {why}, and no second click placed it; left out of the "
                     "card (click it again where another view shows it)")
            del points[name], seen[name]
            report.pop(name)
            dropped.append(name)
            refused[name] = why
        return refused

    def assemble(self, placements: list[Placement]) -> dict:
        """The placements in the first one's base frame (each registered on the keypoints it shares with those
        before), the object frame, and the final support views (every placed keypoint's projection in every view
        that sees it), learned into the multi-view prototypes."""
        from anyokp.views import SupportView, normalise_rotations, normalise_scales

        visited, points, seen, report, dropped, skipped = [], {}, {}, {}, [], []
        for pl in placements:
            G = pl.G
            off = len(visited)
            visited += [dataclasses.replace(v, T_base_camera=G @ v.T_base_camera) for v in pl.visited]
            skipped += [off + i for i in pl.skipped]
            dropped += [n for n in pl.dropped if n not in points and n not in dropped]
            for n, X in pl.points.items():
                if n in points:
                    continue
                points[n] = (G @ np.r_[X, 1.0])[:3]
                seen[n] = [off + i for i in pl.seen[n]]
                report[n] = {"clicked_in_view": off, "placement": pl.registration["placement"], **pl.report[n],
                             "views": seen[n], "detected_in": [off + i for i in pl.report[n]["detected_in"]]}
        grays = [g for pl in placements for g in pl.grays]
        shared = {pl.registration["placement"]: pl.registration.get("shared", ()) for pl in placements}
        for n in points:  # the views that show the keypoint's patch (views_showing)
            seen[n] = sorted(set(seen[n]) | {i for i, v in enumerate(visited)  # clicked again in a later placement
                                             if v.source == "user" and n in v.keypoints and n in shared[v.placement]})
            seen[n] = self.views_showing(points[n], seen[n], visited, grays)
            report[n]["views"] = seen[n]
        order = [n for pl in placements for n in pl.names if n in points]
        order = list(dict.fromkeys(order))
        if len(order) < 4:
            raise RobotError(f"only {len(order)} keypoints could be placed in 3D: a pose needs 4")
        X = np.array([points[n] for n in order])
        T_base_object = object_frame(X, self.s.table_z)
        kp3 = (np.c_[X, np.ones(len(X))] @ np.linalg.inv(T_base_object).T)[:, :3]
        final = []
        for i, v in enumerate(visited):
            ks = [n for n in order if i in seen[n]]
            clicked = [n for n in ks if v.source == "user" and n in v.keypoints]  # the user's clicks as given
            proj = [n for n in ks if n not in clicked]
            kv = {n: np.asarray(v.keypoints[n], float) for n in clicked}
            if proj:
                kv.update(zip(proj, self.project_distorted(np.array([points[n] for n in proj]), v.T_base_camera)))
            kv = {n: kv[n] for n in order if n in kv}
            kv = {n: q for n, q in kv.items() if _in_image(np.asarray(q)[None], v.rgb)[0]}
            if v.source == "user" or len(kv) >= self.cfg.min_view_keypoints:
                final.append(dataclasses.replace(v, keypoints=kv, source="projected" if v.source == "detected" else v.source))
        support = [SupportView(v.rgb, v.keypoints, T_object_camera=np.linalg.inv(T_base_object) @ v.T_base_camera,
                               unlabelled=self.unlabelled_spots(v, points))
                   for v in final]
        as_surveyed = self.okp.scales, self.okp.rotations
        self.okp.scales = normalise_scales(self.cfg.scales)
        if self.cfg.rotations:
            self.okp.rotations = normalise_rotations(self.cfg.rotations)
        try:  # the views were taken at one distance, camera upright: the copies serve later images, not the survey
            protos = self.okp.learn_views(support)
        finally:
            self.okp.scales, self.okp.rotations = as_surveyed
        if list(protos.names) != order:  # learn_views orders names by first appearance: keep one order everywhere
            idx = [order.index(n) for n in protos.names]
            kp3, order = kp3[idx], list(protos.names)
        return {"names": order, "keypoints_3d": kp3, "T_base_object": T_base_object, "views": final,
                "support": support, "prototypes": protos, "report": report, "skipped_views": skipped,
                "dropped": [n for n in dropped if n not in points],
                "refused": {n: w for pl in placements for n, w in pl.refused.items() if n not in points},
                "placements": [pl.registration for pl in placements],
                "view_pose": np.linalg.inv(T_base_object) @ final[0].T_base_camera}

    def views_showing(self, X: np.ndarray, found: list[int], visited: list, grays: list) -> list[int]:
        """`found` grown by every view whose patch at X matches the nearest view already showing it (NCC >=
        view_ncc), repeated with each view so added, so that a keypoint is carried around the object step by step
        rather than judged only against views 60-100 deg away, where no patch matches."""
        from robot.geometry.ray_refine import point_view_ncc

        found, judged = list(found), set()
        axis = np.array([v.T_base_camera[:3, 2] for v in visited])
        while True:
            added = []
            for i in [i for i in range(len(visited)) if i not in found]:
                ref = max(found, key=lambda j: float(axis[j] @ axis[i]))
                if (i, ref) in judged:
                    continue
                judged.add((i, ref))
                uv = project(projection_matrix(self.K, visited[ref].T_base_camera), X[None])[0]
                ncc = point_view_ncc(self.K, visited[ref].T_base_camera, grays[ref], uv,
                                     [(grays[i], visited[i].T_base_camera)], X, radius=self.cfg.ray_patch_px)
                if ncc[0] >= self.cfg.view_ncc:
                    added.append(i)
            if not added or not self.cfg.chain_views:
                return sorted(found + added)
            found += added

    def register(self, p: int, pl: Placement, points: dict[str, np.ndarray]) -> np.ndarray:
        """The turn and shift on the table (4x4, base frame) that takes this placement's keypoints onto those
        placed before, from the keypoints both placed (the object stands the same way up, so 2 suffice): the
        largest set of them that agrees within register_m, so one shared keypoint placed off cannot skew it."""
        common = [n for n in pl.points if n in points]
        if len(common) < 2:
            raise RobotError(f"placement {p + 1} placed {len(common)} of the keypoints placed before "
                             f"({', '.join(points)}): click at least 2 of them in its first view")
        A = np.array([pl.points[n] for n in common])
        B = np.array([points[n] for n in common])
        best = None
        for i, j in itertools.combinations(range(len(common)), 2):
            G, err = _planar_fit(A[[i, j]], B[[i, j]], A, B)
            inl = err <= self.cfg.register_m
            if inl[[i, j]].all():
                G, err = _planar_fit(A[inl], B[inl], A, B)
                inl = err <= self.cfg.register_m
            key = (int(inl.sum()), -float(err[inl].sum()) if inl.any() else 0.0)
            if best is None or key > best[0]:
                best = (key, G, err, inl)
        _, G, err, inl = best
        ang = float(np.degrees(np.arctan2(G[1, 0], G[0, 0])))
        pl.registration = {"placement": p, "shared": [n for n, k in zip(common, inl) if k],
                           "not_agreeing": [n for n, k in zip(common, inl) if not k], "turn_deg": round(ang, 2),
                           "residual_mm": {n: round(1000 * float(e), 3) for n, e in zip(common, err)}}
        if inl.sum() < 2:
            worst = common[int(np.argmax(err))]
            raise RobotError(f"placement {p + 1} does not fit the one before: '{worst}' is {1000 * err.max():.1f} mm "
                             "off after the best turn on the table (keep the object the same way up, and click the "
                             "same points)")
        if not inl.all():
            self.log(f"placement {p + 1}: {', '.join(pl.registration['not_agreeing'])} placed "
                     f"{', '.join(f'{1000 * e:.1f}' for e in err[~inl])} mm away from the first placement's: "
                     "registered without, the first placement's point kept")
        self.log(f"placement {p + 1}: turned {ang:+.1f} deg on the table, registered on "
                 f"{', '.join(pl.registration['shared'])} (at most {1000 * err[inl].max():.2f} mm off)")
        return G

    def second_click(self, name: str, why: str, visited: list[View], uv0: np.ndarray, X0: np.ndarray
                     ) -> tuple[np.ndarray, int, float] | None:
        """(point, view index, rms px) of a keypoint placed by the first click's ray and a second click in another
        view (setup.second_click), tried in the views whose ray meets the first's at a good angle; None without."""
        if self.s.second_click is None or self.cfg.second_click_views <= 0:
            return None
        T0 = visited[0].T_base_camera
        d0 = T0[:3, :3] @ (np.linalg.inv(self.K) @ np.r_[uv0, 1.0])
        d0 /= np.linalg.norm(d0)
        lo, hi = self.cfg.second_click_deg
        cands = []
        for i, v in enumerate(visited[1:], 1):
            d = X0 - v.T_base_camera[:3, 3]
            ang = float(np.degrees(np.arccos(np.clip(d0 @ d / np.linalg.norm(d), -1.0, 1.0))))
            uv = self.project_distorted(X0[None], v.T_base_camera)
            if lo <= ang <= hi and _in_image(uv, v.rgb)[0]:
                cands.append((abs(ang - 40.0), i))
        for _, i in sorted(cands)[:self.cfg.second_click_views]:
            t = self._two_rays(name, uv0, T0, self.s.second_click(name, visited[i], i), visited[i].T_base_camera,
                               f"in view {i}")
            if t is None:
                continue
            self.log(f"keypoint '{name}': {why}; placed by a second click in view {i} (two rays, "
                     f"{t.rms_px:.2f} px)")
            return t.point, i, round(float(t.rms_px), 3)
        aimed = self.aimed_poses(X0, T0, d0)
        if aimed:
            q_back = self.s.backend.joint_positions()
            try:
                return self._aimed_click(name, why, aimed, visited, uv0, T0)
            finally:  # back where the survey left the arm, along the path checked on the way out
                for q, _ in aimed[-2::-1]:
                    self.s.backend.move_joints(q, 0.5, 1.0)
                self.s.backend.move_joints(q_back, 0.5, 1.0)
        self.log(f"keypoint '{name}': no second click placed it ({len(cands)} view(s) at a good angle)")
        return None

    def _two_rays(self, name: str, uv0: np.ndarray, T0: np.ndarray, uv, T: np.ndarray, where: str):
        """The keypoint where the first click's ray (uv0 from T0) meets a second click's (uv from T, distorted
        pixels; None: not clicked): the triangulation, or None where the rays do not meet or meet under the table."""
        if uv is None:
            return None
        uv1 = self.undistort(np.asarray(uv, float).reshape(1, 2))[0]
        try:
            t = triangulate([self.K] * 2, [T0, T], np.array([uv0, uv1]), self.cfg.triangulate_px,
                            self.cfg.min_angle_deg, name)
        except TriangulationError as e:
            self.log(f"{name}: the second click {where} does not meet the first's ray ({e})")
            return None
        if len(t.inliers) < 2 or t.point[2] < self.s.table_z + self.cfg.min_keypoint_height_m:
            return None
        return t

    def _aimed_click(self, name: str, why: str, aimed: list, visited: list[View], uv0: np.ndarray, T0: np.ndarray
                     ) -> tuple[np.ndarray, int, float] | None:
        """The second click asked in new views aimed at the keypoint (moving there in turn), as in second_click."""
        for k, (q, T) in enumerate(aimed):
            self.s.backend.move_joints(q, 0.5, 1.0)
            rgb = self.s.backend.camera_frame()
            T = self.s.backend.tcp_pose() @ self.s.T_tool0_camera
            v = View(rgb, T, self.s.backend.joint_positions(), {}, "aimed", self._truth(rgb), visited[0].placement)
            t = self._two_rays(name, uv0, T0, self.s.second_click(name, v, len(visited) + k), T,
                               "in a view aimed at it")
            if t is None:
                continue
            self.log(f"keypoint '{name}': {why}; placed by a second click in a new view aimed at it (two rays, "
                     f"{t.rms_px:.2f} px)")
            return t.point, len(visited) + k, round(float(t.rms_px), 3)
        self.log(f"keypoint '{name}': no second click placed it, in {len(aimed)} new view(s) aimed at it either")
        return None

    def aimed_poses(self, X: np.ndarray, T0: np.ndarray, d0: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Up to `aimed_views` reachable camera poses (joints, T_base_camera) looking at X from the first view's
        distance, one per tilt of aimed_tilts_deg from the first view's ray, above the table and reached clear of it."""
        if self.cfg.aimed_views <= 0:
            return []
        r = float(np.linalg.norm(X - T0[:3, 3]))
        back = -d0 / np.linalg.norm(d0)  # from X towards the first camera
        a = np.cross(back, [0.0, 0.0, 1.0])
        a = a / np.linalg.norm(a) if np.linalg.norm(a) > 1e-6 else np.array([1.0, 0.0, 0.0])
        b = np.cross(back, a)
        q_from = self.s.backend.joint_positions()
        out = []
        for tilt in np.radians(self.cfg.aimed_tilts_deg):  # one view per tilt, the first reachable way round
            for phi in np.radians([0.0, 180.0, 90.0, -90.0, 45.0, -45.0, 135.0, -135.0]):
                u = np.cos(tilt) * back + np.sin(tilt) * (np.cos(phi) * a + np.sin(phi) * b)
                eye = X + r * u
                if eye[2] < self.s.table_z + 0.15 or u[2] < np.sin(np.radians(self.cfg.min_elevation_deg)):
                    continue
                T = look_at(eye, X)
                res = self.ctrl.solve_ik(q_from, T, "camera", max_steps=800)
                if res.converged and self.kin.within_limits(res.q) and self.clear_of_table(q_from, res.q):
                    out.append((res.q, T))
                    q_from = res.q
                    break
            if len(out) >= self.cfg.aimed_views:
                break
        return out

    def _truth_error(self, name: str, X: np.ndarray, visited: list[View]) -> dict | None:
        """Sim only, for the report: X against the truth triangulated from the views' true pixels."""
        tv = [v for v in visited if v.truth is not None and name in v.truth]
        if len(tv) < 2:
            return None
        return truth_error_mm(self.K, X, [v.T_base_camera for v in tv],
                              self.undistort(np.array([v.truth[name] for v in tv], float)))

    def _detections_rms(self, X: np.ndarray, det: list) -> float | None:
        """RMS (px) of the keypoint's 2D detections (view, distorted pixel) against X's projections; None without."""
        res = [float(np.linalg.norm(project(projection_matrix(self.K, v.T_base_camera), X[None])[0]
                                    - self.undistort(np.asarray(q)[None])[0])) for v, q in det]
        return float(np.sqrt(np.mean(np.square(res)))) if res else None

    def _uncertain_why(self, fit, n_found: int, det_px: float | None = None, ev: Evidence | None = None) -> str | None:
        """Why a ray fit that passed _unconfirmed_why may still be several mm off (None when none): its peak is wide,
        a smaller patch fits elsewhere on the ray, several views show the patch inverted at it (or one does, and a
        rival depth fits nearly as well), the keypoint was
        detected in `n_found` views only and another view disagrees, or a soft peak that its detections miss by
        `det_px` RMS, or the other views' detections `ev` disagree with it or are too few to check it."""
        if fit.peak_width_m >= self.cfg.wide_peak_m - 1e-9:
            return (f"its depth fit is not sharp (NCC within 0.02 of its best over {1000 * fit.peak_width_m:.0f} mm "
                    "of the ray): it lies on an outline or on an edge the views slide along")
        if fit.small_ncc >= self.cfg.small_patch_ncc and fit.small_shift_m >= self.cfg.small_patch_shift_m - 1e-9:
            return (f"a smaller patch around the click fits {1000 * fit.small_shift_m:.1f} mm away along the ray: the "
                    "patch straddles an outline or a step, and its centre may lie at another depth")
        if fit.small_ncc >= self.cfg.small_far_ncc and fit.small_shift_m >= self.cfg.small_far_m - 1e-9:
            return (f"a smaller patch around the click fits {1000 * fit.small_shift_m:.1f} mm away along the ray (NCC "
                    f"{fit.small_ncc:.2f}): the click may lie on a rounded end or an outline, at another depth")
        seen = fit.per_view > -0.999  # -1: the patch left the image
        against = int((seen & (fit.per_view < self.cfg.against_ncc)).sum())
        if against >= self.cfg.against_views:
            return (f"{against} views show the inverse of the patch at the fit (NCC < {self.cfg.against_ncc:.1f}): "
                    "they see another surface there, and the depth may be wrong")
        if against >= self.cfg.near_against_views and fit.ncc - fit.rival_ncc < self.cfg.near_margin:
            return (f"another depth along the ray fits it nearly as well ({fit.ncc - fit.rival_ncc:.2f} below) and "
                    f"{against} view(s) show the inverse of the patch at the fit: the depth may be wrong")
        if n_found <= self.cfg.few_detections and (seen & (fit.per_view < self.cfg.disagree_ncc)).any():
            low = float(fit.per_view[seen].min())
            return (f"it was detected in {n_found} view(s) only, and another view does not see the patch at the fit "
                    f"(NCC {low:.2f}): the click may lie on an outline or a rounded end, at another depth")
        if (det_px is not None and det_px >= self.cfg.soft_residual_px and fit.peak_width_m >= self.cfg.soft_width_m - 1e-9
                and fit.ncc - fit.rival_ncc < self.cfg.soft_margin):
            return (f"its depth fit is soft ({1000 * fit.peak_width_m:.0f} mm wide, {fit.ncc - fit.rival_ncc:.2f} above "
                    f"another depth) and its detections miss it by {det_px:.1f} px: it may lie on a plain rounded "
                    "surface's outline, a few mm off")
        return None if ev is None else self._others_disagree(ev)

    def _others_disagree(self, ev: Evidence) -> str | None:
        """Why the other views' detections contradict a ray fit, or are too few to check it (None when they agree)."""
        if ev.tri_depth_mm is not None and abs(ev.tri_depth_mm) >= self.cfg.others_depth_mm:
            side = "nearer the camera (higher)" if ev.tri_depth_mm < 0 else "farther from the camera (lower)"
            return (f"the other views' detections triangulate {abs(ev.tri_depth_mm):.1f} mm from its depth fit along "
                    f"the ray (the fit {side}): the fit may have locked on another depth")
        if ev.tri_depth_mm is None and ev.max_px is not None and ev.max_px >= self.cfg.others_px:
            return (f"a detection in another view lies {ev.max_px:.1f} px off its depth fit's projection, and the "
                    "others do not triangulate: the fit may have locked on another depth")
        if ev.n_other < self.cfg.others_min_detections:
            seen = ("no other view detected it" if ev.n_other == 0 else
                    f"only {'one' if ev.n_other == 1 else ev.n_other} other view{'s' if ev.n_other > 1 else ''} "
                    f"detected it ({ev.max_px:.1f} px off the fit's projection)")
            return f"{seen}: no independent check of its depth, and the fit may have locked on another depth"
        return None

    def _unconfirmed_why(self, fit, triangulated: bool, sees: list[int], n_found: int) -> str | None:
        """Why a keypoint's ray fit cannot place it (None when it can). The fit alone decides: a triangulation of
        the 2D detections only seeds it, as those detections are off by 5-50 mm where they chase a look-alike."""
        if fit is None or not sees or fit.ncc < self.cfg.min_ray_ncc:
            return (f"found in {n_found} view(s), but no other view confirms its depth along the first view's ray"
                    + ("" if fit is None else f" (best NCC {fit.ncc:.2f})"))
        if fit.ncc - fit.rival_ncc < self.cfg.min_depth_margin:
            gap = 1000 * abs(fit.rival_depth_m - fit.depth_m)
            return (f"two depths {gap:.0f} mm apart along the first view's ray fit it alike (NCC {fit.ncc:.3f} and "
                    f"{fit.rival_ncc:.3f}): it is seen edge-on or on a plain surface there")
        if not triangulated and (fit.ncc - fit.rival_ncc < self.cfg.lone_depth_margin or len(sees) < 2):
            # without a triangulation to bound it the sweep is wide: only a clear fit seen by 2 views confirms it
            return (f"no two detections triangulate it and its depth fit is not clear enough (NCC {fit.ncc:.2f}, "
                    f"{fit.rival_ncc:.2f} at another depth)")
        return None

    def gray(self, rgb: np.ndarray) -> np.ndarray:
        """Float grey image without lens distortion (what the ray refinement's pinhole model needs)."""
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        return cv2.undistort(g, self.K, self.s.camera.dist) if np.any(self.s.camera.dist) else g

    def unlabelled_spots(self, view: View, points: dict[str, np.ndarray]) -> np.ndarray:
        """(M, 2) pixels of the placed keypoints a view does not label that fall in its image in front of the
        camera: they may show there (their patch just did not match), so the search keeps them out (SupportView)."""
        rest = [n for n in points if n not in view.keypoints]
        if not rest:
            return np.zeros((0, 2))
        X = np.array([points[n] for n in rest])
        Ti = np.linalg.inv(view.T_base_camera)
        ahead = (X @ Ti[:3, :3].T + Ti[:3, 3])[:, 2] > 0
        if not ahead.any():
            return np.zeros((0, 2))
        uv = self.project_distorted(X[ahead], view.T_base_camera)
        return uv[_in_image(uv, view.rgb)]

    def project_distorted(self, X: np.ndarray, T_base_camera: np.ndarray) -> np.ndarray:
        """Image pixels (with the lens distortion) of base-frame points seen from T_base_camera."""
        Ti = np.linalg.inv(T_base_camera)
        rvec, _ = cv2.Rodrigues(Ti[:3, :3])
        uv, _ = cv2.projectPoints(np.asarray(X, float).reshape(-1, 1, 3), rvec, Ti[:3, 3], self.K,
                                  np.asarray(self.s.camera.dist, float))
        return uv.reshape(-1, 2)


def _in_image(uv: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """(N,) bool: which pixels (N, 2) lie inside the image."""
    h, w = rgb.shape[:2]
    return (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)


def _planar_fit(A: np.ndarray, B: np.ndarray, A_all: np.ndarray, B_all: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The turn about z and shift in x, y (4x4) that best takes points A onto B (2D Kabsch), and each of A_all's
    distances to B_all after it (z as measured: the object stands the same way up)."""
    ca, cb = A[:, :2].mean(0), B[:, :2].mean(0)
    H = (A[:, :2] - ca).T @ (B[:, :2] - cb)
    ang = np.arctan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    G = np.eye(4)
    G[:2, :2] = [[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]]
    G[:2, 3] = cb - G[:2, :2] @ ca
    return G, np.linalg.norm((A_all @ G[:3, :3].T + G[:3, 3]) - B_all, axis=1)


def _closest_on_ray(K: np.ndarray, T: np.ndarray, uv: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The point of the camera ray through uv closest to `point` (a depth guess for a keypoint seen once)."""
    d = T[:3, :3] @ np.linalg.inv(K) @ np.array([uv[0], uv[1], 1.0])
    d /= np.linalg.norm(d)
    C = T[:3, 3]
    return C + max(0.05, float((point - C) @ d)) * d


def _subpixel_peak(res: np.ndarray, x: int, y: int) -> tuple[float, float]:
    """Parabola vertex through the correlation peak and its neighbours, per axis (0 on the border)."""
    def vertex(a, b, c):
        d = a - 2 * b + c
        return float(np.clip(0.5 * (a - c) / d, -0.5, 0.5)) if d < 0 else 0.0

    h, w = res.shape
    dx = vertex(res[y, x - 1], res[y, x], res[y, x + 1]) if 0 < x < w - 1 else 0.0
    dy = vertex(res[y - 1, x], res[y, x], res[y + 1, x]) if 0 < y < h - 1 else 0.0
    return dx, dy


def object_frame(X: np.ndarray, table_z: float) -> np.ndarray:
    """Table-top object frame (base frame): origin on the table under the keypoints' centroid, z up, x towards the
    first keypoint's projection (the next one when the first lies above the centroid)."""
    c = X.mean(axis=0)
    origin = np.array([c[0], c[1], table_z])
    for p in X:
        x = np.array([p[0] - c[0], p[1] - c[1], 0.0])
        if np.linalg.norm(x) > 0.01:
            break
    else:
        raise RobotError("the keypoints lie on one vertical line: they cannot define the object's x axis")
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, 1.0])
    T = np.eye(4)
    T[:3, :3] = np.c_[x, np.cross(z, x), z]
    T[:3, 3] = origin
    return T


def parse_grasp(text: str | None, names: list[str], kp3: np.ndarray) -> tuple[np.ndarray, str]:
    """The suction grasp (TCP pose in the object frame, z into the object = down) from --grasp:
    'x,y,z' metres in the object frame; 'NAME' or 'NAME+NAME+...' straight down onto a keypoint or their centroid;
    None = straight down over all keypoints' centroid at the highest keypoint's height (assumes a flat top there)."""
    R = np.diag([1.0, -1.0, -1.0])  # z down: into the object from above
    if text is None or text.strip() == "":
        p = np.array([kp3[:, 0].mean(), kp3[:, 1].mean(), kp3[:, 2].max()])
        how = "over the keypoints' centroid at the highest keypoint"
    else:
        parts = [t.strip() for t in text.split(",")]
        try:
            vals = [float(t) for t in parts]
        except ValueError:
            vals = None
        if vals is not None:
            if len(vals) != 3 or not np.all(np.isfinite(vals)):
                raise RobotError(f"--grasp '{text}': give x,y,z in metres (object frame) or keypoint names joined by +")
            p, how = np.array(vals), "given position"
        else:
            sel = [t.strip() for t in text.split("+")]
            bad = [t for t in sel if t not in names]
            if bad:
                raise RobotError(f"--grasp: keypoint '{bad[0]}' is not one of {', '.join(names)}")
            p, how = kp3[[names.index(t) for t in sel]].mean(axis=0), f"straight down onto {text}"
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T, how


def card_size(kp3: np.ndarray) -> np.ndarray:
    """The card's size (m) from its keypoints (object frame): their extent plus 1 cm a side, at least 2 cm."""
    lo, hi = kp3.min(axis=0), kp3.max(axis=0)
    return np.maximum(0.02, np.array([hi[0] - lo[0] + 0.02, hi[1] - lo[1] + 0.02, hi[2]], float))


def card_dict(name: str, result: dict, grasp: np.ndarray, mass: float | None) -> dict:
    """The object card (DESIGN.md's fields, plus view_pose) for an onboarded object."""
    from scipy.spatial.transform import Rotation

    kp3 = result["keypoints_3d"]
    size = card_size(kp3).tolist()

    def pose(T):
        return {"position": np.round(T[:3, 3], 6).tolist(),
                "quaternion": np.round(Rotation.from_matrix(T[:3, :3]).as_quat(), 8).tolist()}

    card = {"name": name, "keypoint_names": list(result["names"]),
            "keypoints_3d": np.round(kp3, 6).tolist(), "grasp": pose(grasp), "approach_axis": [0.0, 0.0, -1.0],
            "size": [round(s, 4) for s in size], "prototypes": PROTOTYPES, "support_image": f"{VIEWS}/view_00.png",
            "support_keypoints": f"{VIEWS}/view_00.json", "view_pose": pose(result["view_pose"]),
            "frame": "onboarded table-top frame: origin on the table under the keypoints' centroid, z up, "
                     "x towards the first keypoint"}
    if mass is not None:
        card["mass"] = float(mass)
    return card


def write_outputs(out: Path, card: dict, result: dict, overwrite: bool = False) -> Path:
    """Write the whole folder in a hidden sibling, then rename it into place: never half-written."""
    import yaml

    from anyokp.fileio import atomic_write_image, swap_dir_into_place

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise RobotError(f"output folder '{out}' exists and is not empty: choose another --out or pass --overwrite")
    if not out.parent.is_dir():
        raise RobotError(f"the folder '{out.parent}' for --out does not exist: create it first")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        (tmp / VIEWS).mkdir()
        for i, (v, sv) in enumerate(zip(result["views"], result["support"])):
            atomic_write_image(tmp / VIEWS / f"view_{i:02d}.png", v.rgb)
            names = list(sv.names)
            (tmp / VIEWS / f"view_{i:02d}.json").write_text(json.dumps({
                "names": names, "keypoints": np.round(sv.keypoints, 3).tolist(),
                "unlabelled": np.round(sv.unlabelled, 3).tolist(), "source": v.source,
                "T_base_camera": np.round(v.T_base_camera, 6).tolist(), "joints": np.round(v.joints, 6).tolist(),
                "placement": v.placement,
                **({"ground_truth_sim_only": v.truth} if v.truth is not None else {})}, indent=1))
        result["prototypes"].save(tmp / PROTOTYPES)
        (tmp / CARD).write_text(yaml.safe_dump(card, sort_keys=False))
        (tmp / REPORT).write_text(json.dumps(report_dict(result), indent=1))
        swap_dir_into_place(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def report_dict(result: dict) -> dict:
    """report.json: per keypoint its depth fit, the views that saw it and the residual; per view its source and count."""
    rep = {"keypoints": result["report"], "views": [{"index": i, "source": v.source, "keypoints": len(v.keypoints)}
                                                    for i, v in enumerate(result["views"])],
           "views_without_detections": result["skipped_views"], "dropped_keypoints": result["dropped"],
           "refused_keypoints": result.get("refused", {}),
           "placements": result.get("placements", [])}
    for key in ("posability", "surface_grasps"):
        if key in result:
            rep[key] = result[key]
    if "truth" in result:
        rep["ground_truth"] = result["truth"]
    return rep


def rigid_alignment(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """4x4 T_true_est: the best rigid map (Kabsch, no scale) of the est points onto the true ones."""
    ce, ct = est.mean(0), true.mean(0)
    U, _, Vt = np.linalg.svd((est - ce).T @ (true - ct))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    T = np.eye(4)
    T[:3, :3] = Vt.T @ np.diag([1, 1, d]) @ U.T
    T[:3, 3] = ct - T[:3, :3] @ ce
    return T


def rigid_alignment_error(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Per-point distances after the best rigid alignment (Kabsch, no scale) of est onto true; (N,) metres."""
    T = rigid_alignment(est, true)
    return np.linalg.norm(est @ T[:3, :3].T + T[:3, 3] - true, axis=1)


def frame_consistent_error(T_base_est: np.ndarray, T_base_true: np.ndarray, T_true_card: np.ndarray,
                           grasp_card: np.ndarray) -> dict:
    """A pick's pose error in the object's true frame: the estimate of the card's frame (T_base_est) mapped to the
    true frame through T_true_card (the rigid alignment of the card's keypoints to the true ones), against the
    truth: position (mm) at the true frame's origin, rotation (deg), and the grasp point's error (mm): where the
    estimate puts the card's grasp against where it is on the object."""
    T_est_true = T_base_est @ np.linalg.inv(T_true_card)
    from scipy.spatial.transform import Rotation

    angle = float(np.degrees(Rotation.from_matrix(T_base_true[:3, :3].T @ T_est_true[:3, :3]).magnitude()))
    g = np.asarray(grasp_card, float)[:3]
    g_est = T_base_est[:3, :3] @ g + T_base_est[:3, 3]
    g_true = (T_base_true @ T_true_card)[:3, :3] @ g + (T_base_true @ T_true_card)[:3, 3]
    return {"position_mm": 1000 * float(np.linalg.norm(T_est_true[:3, 3] - T_base_true[:3, 3])), "rotation_deg": angle,
            "grasp_mm": 1000 * float(np.linalg.norm(g_est - g_true))}
