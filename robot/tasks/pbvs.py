"""Position-based visual servoing of a pick: view the target, re-detect and correct, approach, grasp, lift, verify.

Perception arrives as a callable returning the base-frame poses of the instances seen now, so this module drives
any `RobotBackend` without knowing the detector.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from robot.backends.base import GuardedLine, RobotBackend
from robot.errors import RobotError
from robot.geometry.footprint import crossing, may_cross, same_instance
from robot.geometry.frames import look_at, look_down_pose, rot4, rot_z
from robot.geometry.pose import lean_deg
from robot.io.cards import ObjectCard
from robot.motion.controller import Controller, interpolate_pose, pose_error
from robot.motion.trajectory import guard_lag_m, joint_path
from robot.perception.survey import unwrap_joints


class TargetLost(RobotError):
    """The target was not re-detected near its estimate (likely a false detection in the first look)."""


class WayBlocked(RobotError):
    """The guarded way down to a pose met something; the arm went back up without reaching it."""


def way_blocked(what: str) -> str:
    """The one line for a guarded way down to `what` that met something (the arm went back up)."""
    return f"{what}: the way down to it is blocked: something stands there (the arm stopped on it and went back up)"


Perceive = Callable[[], list[np.ndarray]]  # T_base_object (4x4) of every instance with a valid pose in view now


@dataclass
class PBVSConfig:
    """Tolerances, distances (m) and speeds of the pick."""

    fill: float = 0.55  # the object's largest extent over this fraction of the image's short side at the view pose
    min_view_m: float = 0.25
    max_view_m: float = 0.45
    pose_tol_m: float = 0.003
    pose_tol_deg: float = 2.0
    max_iters: int = 4
    match_radius_m: float = 0.08
    max_view_tries: int = 4
    canonical_q: tuple = (np.pi, -1.6, 1.6, -1.57, -1.57, 0.0)  # elbow up, tool down, over base +x (pan added)
    elbow_min_z: float = 0.30
    pregrasp_m: float = 0.12
    # The descent stops where the TCP falls stop_lag_m behind its motion: it met something (the sim's position
    # servo lags 2 mm at the approach speed in free motion). Stopped more than blocked_m short of the press pose
    # with nothing held, it met something else than the target (whose card knows no other object): it backs off.
    stop_lag_m: float = 0.006
    blocked_m: float = 0.02
    # Stopped there, the descent goes on once more and may nudge what it met, up to this lag (a bounded push: the
    # sim's servo force at 3 cm; a real UR's toolContact stops it again at once): a wrist grazing a neighbour still
    # gets down, an arm resting on a 22 cm extinguisher does not and backs off.
    nudge_lag_m: float = 0.03
    push_m: float = 0.004
    lift_m: float = 0.15
    hold_s: float = 0.3  # after the lift, before the vacuum is read: the object has stopped swinging (a lift with a
    # place after it reads the vacuum at once and again over the place, after the carry: no hold)
    free_yaw: bool = True  # suction: any rotation about the approach axis grasps equally
    T_object_view: np.ndarray | None = None  # camera pose in the object frame to servo to (the support view)
    # Views tried in order until one is reachable: (elevation in deg or None for the support view's, distance as a
    # multiple of the support view's, azimuth offset from the support view in deg). Detection is best at the
    # support view and degrades with the change of elevation and, faster, of azimuth.
    view_candidates: tuple = ((None, 1.0, 0), (60, 1.0, 0), (None, 1.0, 20), (None, 1.0, -20), (60, 1.0, 20),
                              (60, 1.0, -20), (70, 1.0, 0), (60, 1.0, 40), (60, 1.0, -40), (70, 1.0, 30),
                              (70, 1.0, -30), (80, 1.0, 0), (70, 1.3, 0), (80, 1.3, 0))
    side_view_elevations: tuple = (60.0, 75.0)  # then from the robot's side, at the support view's distance
    # Base-frame height the tool keeps on joint moves that would sweep it lower (set by the pick: the table top +
    # the tallest thing on it (the workspace's max_height, else 1.5 x the object's height) + 5 cm): such a move
    # rises straight up first, crosses at this height and comes straight down; None moves straight in joint space.
    clear_z: float | None = None
    # Where objects may stand, as a base-frame box (lo xyz, hi xyz): the workspace rectangle grown by half an
    # object's footprint, from the table to the tallest thing on it (set by the pick). Viewing poses (servo views,
    # re-looks) that keep the arm out of it (the upper arm's elbow half, the forearm, the wrists, camera and tool)
    # are tried first: a low pose near the base otherwise rests the upper arm, or puts the tool, on a tall object
    # standing there (extinguishers pushed 2-3 cm).
    keepout: tuple[np.ndarray, np.ndarray] | None = None
    upper_arm_radius: float = 0.07
    forearm_radius: float = 0.056
    tool_radius: float = 0.045  # around each of CLEAR_FRAMES (the tool, the camera, the wrists)
    # Joint moves keep the tool above everything on the table (`clear_z`, `move_joints_clear`): nothing is near, so
    # they run at a UR's working speed (its limit is 3.14 rad/s; URScript's moveJ default 1.05 rad/s, 1.4 rad/s^2).
    joint_speed: float = 2.0
    joint_accel: float = 4.0
    #: a chained joint move (the crossing round the base) blends within this of its waypoints (a real UR's moveJ
    #: path; they lie a few cm apart at the clearance height, where nothing is near)
    blend_m: float = 0.02
    linear_speed: float = 0.25  # straight moves away from the objects (rises, lifts): URScript's moveL default
    #: the lift of a held object straight up from its grasp: faster than linear_speed at the same linear_accel (a
    #: held object slips with the acceleration, not the speed)
    lift_speed: float = 0.5
    #: a lift with a place after it goes on into the carry as it has this much left to rise (the held object's
    #: bottom then at most this under the carry height, which keeps 5 cm over the tallest thing on the table)
    lift_blend_m: float = 0.04
    #: the rise after a release at a place: nothing held, the pad already off the object, nothing above it
    rise_speed: float = 0.5
    rise_accel: float = 2.5
    approach_speed: float = 0.05
    #: the guarded approach to a grasp runs at view_descent_speed down to this far above the grasp, then at
    #: approach_speed (both stop on contact)
    slow_zone_m: float = 0.015
    #: the servo stops once the grasp point moves less than pose_tol_m between two looks and the yaw less than this
    #: (a suction grasp's own yaw is free; the yaw matters for where the grasp point lies and for a place)
    grasp_tol_deg: float = 5.0
    #: ... or once the view the next step would move to stands within view_tol_m and view_tol_deg of the one that
    #: saw the target (the update moved the view by next to nothing: its look would repeat this one's, which
    #: TrackedTarget.fused already poses together with the survey's)
    view_tol_m: float = 0.01
    view_tol_deg: float = 3.0
    #: the guarded way down to a viewing pose (and a grasp's approach down to slow_zone_m above it): slower than
    #: linear_speed, faster than approach; its stop lag grows with the speed (robot.motion.trajectory.guard_lag_m:
    #: 8.8 mm here against a free-motion lag of 4.8 mm; a fixed 6 mm read as contact at 0.15 m/s in some re-looks)
    view_descent_speed: float = 0.15
    linear_accel: float = 1.2  # URScript's moveL default (m/s^2)
    #: joint moves holding an object: URScript's moveJ defaults (measured in sim, a held drill slid on the pad 16 mm
    #: at 2 rad/s, 4 rad/s^2; 9-11 mm at these; 8 mm at 0.8 rad/s, 0.8 rad/s^2, taking 1 s longer: it creeps in time)
    carry_joint_speed: float = 1.05
    carry_joint_accel: float = 1.4
    #: wrist 3 (the held object turned about the pad's axis: a sim place's own yaw turns it up to half a turn) may
    #: lead a carry this fast, the other joints kept at the carry's (robot.motion.trajectory.leading_speeds)
    carry_wrist_speed: float = 2.1
    carry_wrist_accel: float = 2.8
    #: and a free joint move chained after a release (Placer.rise_into), the others at joint_speed, joint_accel
    #: (a UR5's wrist 3 turns at up to 3.14 rad/s)
    wrist_speed: float = 3.0
    wrist_accel: float = 6.0
    #: the guarded way down to a place, to place_slow_zone_m above it (then approach_speed), and the lag that stops
    #: it there (15 mm at 0.25 m/s grown as guard_lag_m grows, 0.04 per m/s)
    place_descent_speed: float = 0.4
    place_stop_lag_m: float = 0.02
    #: the slow, guarded last part of a place's way down: the place's height is known (not estimated like a grasp's)
    place_slow_zone_m: float = 0.015
    #: a joint move going on into a guarded line (the pre-grasp move into the approach, the carry into the way down
    #: to the place) starts the line as the joint move brakes, at most this much of the line run before its guard
    #: is on: inside the clearance height's 5 cm margin (the line starts at or above the clearance height)
    guard_lead_m: float = 0.03


def link_axis(kin, q: np.ndarray, link: str, child: str, start: float, n: int = 8) -> np.ndarray:
    """(n, 3) base-frame points on a UR link's axis (its URDF frame's z axis) from `start` of its length to where the
    next joint (`child`'s origin) lies along it."""
    T = kin.fk(q, link)
    end = kin.fk(q, child)[:3, 3]
    length = float(T[:3, 2] @ (end - T[:3, 3]))
    return T[:3, 3] + np.linspace(start * length, length, n)[:, None] * T[:3, 2][None]


def upper_arm_axis(kin, q: np.ndarray, n: int = 8, start: float = 0.5) -> np.ndarray:
    """(n, 3) points on the upper arm's axis from `start` of its length to the elbow. The shoulder half is left
    out: it rises from the shoulder's own height whatever the pose, over the ring about the base that objects keep
    clear of; the elbow half is what comes down on them."""
    return link_axis(kin, q, "upper_arm_link", "forearm_link", start, n)


def mean_upright_pose(poses: list[np.ndarray]) -> np.ndarray:
    """The mean of upright poses: positions averaged, yaws by their circular mean."""
    yaws = np.array([np.arctan2(T[1, 0], T[0, 0]) for T in poses])
    T = rot_z(float(np.arctan2(np.sin(yaws).mean(), np.cos(yaws).mean())))
    T[:3, 3] = np.mean([P[:3, 3] for P in poses], axis=0)
    return T


def box_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Euclidean distance of each point to the axis-aligned box [lo, hi] (0 inside)."""
    return np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0.0), axis=1)


@dataclass
class ServoStep:
    """One correction of the target estimate: its change in position (m) and rotation (deg)."""

    iteration: int
    delta_m: float
    delta_deg: float
    T_base_object: np.ndarray


@dataclass
class Carry:
    """A held object's way from the top of the lift to a place: joint waypoints to over it at the carry height, the
    speed and acceleration of that joint move (its leading joint's), and the guarded way down from there (None: the
    place goes down on its own)."""

    qs: list[np.ndarray]
    speed: float
    accel: float
    down: GuardedLine | None = None


@dataclass
class PickOutcome:
    """What happened: success, the final target estimate, the servo corrections and the lift measured by the TCP."""

    success: bool
    reason: str
    T_base_object: np.ndarray | None
    steps: list[ServoStep] = field(default_factory=list)
    lifted_m: float = 0.0


class PBVSPicker:
    """Drives a backend through view -> refine -> approach -> grasp -> lift for one target instance."""

    def __init__(self, backend: RobotBackend, ctrl: Controller, card: ObjectCard, config: PBVSConfig | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        self.backend = backend
        self.ctrl = ctrl
        self.kin = ctrl.kin
        self.card = card
        self.cfg = config or PBVSConfig()
        from anyokp.cli_io import log as stderr_log

        self.log = log or stderr_log
        self.on_phase: Callable[[str, str], None] = lambda phase, detail="": None  # the live view's phase line
        self.T_base_tcp_grasp: np.ndarray | None = None  # the TCP when the suction went on (the last grasp)
        #: within one servo (refine): the index in view_poses of the view that saw the target last, and its pose
        self._view_used: int | None = None
        self._T_view_used: np.ndarray | None = None
        #: with a place after the pick: (the target's estimate, the joints at the top of the lift) -> the carry
        #: (robot.tasks.place.Placer.carry_waypoints: its joint waypoints on to over the place and the guarded way
        #: down there), which the lift goes on into without a stop (RobotBackend.move_linear_into_path); None: the
        #: lift stops at its top
        self.carry_plan: Callable[[np.ndarray, np.ndarray], Carry | None] | None = None

    # --- poses -------------------------------------------------------------------------------------------------
    def view_distance(self) -> float:
        """Camera-to-object distance at which the object fills `fill` of the image's short side."""
        cam = self.backend.camera_info()
        short_px, f = (cam.height, cam.K[1, 1]) if cam.height <= cam.width else (cam.width, cam.K[0, 0])
        d = float(np.max(self.card.size)) * f / (self.cfg.fill * short_px) + 0.5 * float(self.card.size[2])
        return float(np.clip(d, self.cfg.min_view_m, self.cfg.max_view_m))

    def view_poses(self, T_base_object: np.ndarray) -> list[np.ndarray]:
        """Camera poses (base frame) to view the target from, best first: the support view relative to the object,
        then steeper and swung variants (see `PBVSConfig.view_candidates`), then from the robot's side
        (`side_view_elevations`); or straight above the object when no support view is known."""
        centre = T_base_object[:3, :3] @ np.array([0.0, 0.0, 0.5 * self.card.size[2]]) + T_base_object[:3, 3]
        if self.cfg.T_object_view is None:
            x_now = self.kin.fk(self.backend.joint_positions(), "camera")[:3, 0]
            return [look_down_pose(centre, self.view_distance(), x_now)]
        p = self.cfg.T_object_view[:3, 3] - np.array([0.0, 0.0, 0.5 * self.card.size[2]])
        d0 = float(np.linalg.norm(p))
        el0 = float(np.arctan2(p[2], np.linalg.norm(p[:2])))
        a = T_base_object[:3, :3] @ np.array([p[0], p[1], 0.0])
        az0 = float(np.arctan2(a[1], a[0]))
        out = []
        for el, zoom, daz in self.cfg.view_candidates:
            e = el0 if el is None else max(el0, np.radians(el))
            az = az0 + np.radians(daz)
            eye = centre + zoom * d0 * np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)])
            out.append(look_at(eye, centre))
        # last, from the robot's side: an instance turned away from the robot may have every variant of its
        # support view out of reach (hammer clutter 51009: the one lying across, 17 cm right of the base axis)
        az = float(np.arctan2(-centre[1], -centre[0]))
        for el in self.cfg.side_view_elevations:
            e = np.radians(el)
            out.append(look_at(centre + d0 * np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)]),
                               centre))
        return out

    def grasp_tcp_pose(self, T_base_object: np.ndarray, grasp_pose: np.ndarray | None = None) -> np.ndarray:
        """TCP pose at grasp in the base frame (the card's grasp, or `grasp_pose` in the object frame); with
        free_yaw, rotated about the approach axis to the current yaw."""
        T = T_base_object @ (self.card.grasp_pose if grasp_pose is None else grasp_pose)
        if self.cfg.free_yaw:
            x_now = self.kin.fk(self.backend.joint_positions(), "tcp")[:3, 0]
            z = T[:3, 2]
            x = x_now - z * (x_now @ z)
            if np.linalg.norm(x) > 1e-3:
                x /= np.linalg.norm(x)
                T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
        return T

    def least_turn_yaw(self, T_grasp: np.ndarray) -> np.ndarray:
        """With free_yaw, the grasp turned about its approach axis to where the pre-grasp keeps wrist 3 as it is now
        (its axis is the approach axis: the joint move there then spares a 1-2 rad wrist swing); else T_grasp."""
        if not self.cfg.free_yaw:
            return T_grasp
        T_pre = T_grasp.copy()
        T_pre[:3, 3] -= T_grasp[:3, 2] * self.cfg.pregrasp_m
        res = self.ik(T_pre, "tcp")
        if not res.converged:
            return T_grasp
        q = np.asarray(res.q, float).copy()
        q[5] = self.backend.joint_positions()[5]
        T = self.kin.fk(q, "tcp")
        z = T_grasp[:3, 2]
        if float(T[:3, 2] @ z) < 1.0 - 1e-5 or np.linalg.norm(T[:3, 3] - T_pre[:3, 3]) > 1e-3:
            return T_grasp  # a TCP off wrist 3's axis: turning the wrist moves it
        x = T[:3, 0] - z * float(T[:3, 0] @ z)  # the approach axis exactly as asked
        x /= np.linalg.norm(x)
        out = T_grasp.copy()
        out[:3, :3] = np.column_stack([x, np.cross(z, x), z])
        return out

    # --- motions -----------------------------------------------------------------------------------------------
    def canonical_q(self, point: np.ndarray) -> np.ndarray:
        """An elbow-up configuration with the arm turned toward a base-frame point: IK seed and posture target."""
        q = np.asarray(self.cfg.canonical_q, float).copy()
        q[0] += float(np.arctan2(point[1], point[0]))
        return q

    def arm_clear(self, q: np.ndarray, keepout: bool = False) -> bool:
        """Whether the elbow stays high above the table (elbow-down solutions sweep the upper arm over objects) and,
        with `keepout`, the arm stays out of the objects' box (`PBVSConfig.keepout`): the upper arm's elbow half,
        the forearm and CLEAR_FRAMES, each with its radius (a viewing pose needs none of them down there)."""
        if self.kin.fk(q, "forearm_link")[2, 3] < self.cfg.elbow_min_z:
            return False
        if not keepout or self.cfg.keepout is None:
            return True
        lo, hi = (np.asarray(b, float) for b in self.cfg.keepout)
        cfg = self.cfg
        tool = np.array([self.kin.fk(q, f)[:3, 3] for f in self.CLEAR_FRAMES])
        return bool(box_distance(upper_arm_axis(self.kin, q), lo, hi).min() >= cfg.upper_arm_radius
                    and box_distance(link_axis(self.kin, q, "forearm_link", "wrist_1_link", 0.0), lo, hi).min()
                    >= cfg.forearm_radius
                    and box_distance(tool, lo, hi).min() >= cfg.tool_radius)

    def ik(self, T: np.ndarray, frame: str, keepout: bool = False):
        """IK of `frame` to T from the current joints, then from the canonical configuration, both pulled toward
        the canonical posture; the first converged solution that keeps the arm clear (`arm_clear`, with `keepout`
        also the upper arm), else one clear of the elbow rule only, else the closest failure."""
        q_can = self.canonical_q(T[:3, 3])
        best = elbow_only = None
        for q0 in (self.backend.joint_positions(), q_can):
            res = self.ctrl.solve_ik(q0, T, frame, q_posture=q_can, max_steps=600)
            if res.converged and self.arm_clear(res.q, keepout):
                return res
            if res.converged and elbow_only is None and self.arm_clear(res.q):
                elbow_only = res
            if not res.converged and (best is None or res.pos_err < best.pos_err):
                best = res
        return elbow_only or best or res

    #: What must stay above the objects on a joint move: the tool, the camera and the wrist.
    CLEAR_FRAMES = ("tcp", "tool0", "camera", "wrist_3_link", "wrist_2_link")

    def lowest(self, q: np.ndarray) -> float:
        """Height of the lowest of CLEAR_FRAMES at joints q (base frame)."""
        return float(min(self.kin.fk(q, f)[2, 3] for f in self.CLEAR_FRAMES))

    def path_min_z(self, q0: np.ndarray, q1: np.ndarray, n: int = 24) -> float:
        """Lowest height of CLEAR_FRAMES along the joint-space line from q0 to q1."""
        qs = np.asarray(q0, float)[None] + np.linspace(0.0, 1.0, n)[:, None] * (np.asarray(q1, float) - q0)[None]
        return min(self.lowest(q) for q in qs)

    def move_joints_clear(self, q: np.ndarray, speed: float | None = None, accel: float | None = None) -> bool:
        """Joint move to q that never sweeps the tool below `clear_z` through the objects: when the straight joint
        path would dip below it, rise straight up, cross over the goal at that height, and come straight down,
        guarded. False when that way down met something (a tall neighbour under a low viewing pose): the arm is
        back up at the crossing height and q was not reached; True otherwise."""
        speed = self.cfg.joint_speed if speed is None else speed
        accel = self.cfg.joint_accel if accel is None else accel
        q0 = self.backend.joint_positions()
        q = unwrap_joints(q, q0, self.kin.lower, self.kin.upper)  # the same pose by the shorter way round
        z = self.cfg.clear_z
        if z is None or self.path_min_z(q0, q) >= z:
            self.backend.move_joints(q, speed, accel)
            return True
        T_now, T_goal = self.kin.fk(q0, "tool0"), self.kin.fk(q, "tool0")
        low = self.lowest(q0)
        if low < z:
            T_up = T_now.copy()
            T_up[2, 3] += z - low
            self.backend.move_linear(T_up, self.cfg.linear_speed, self.cfg.linear_accel)
        goal_low = self.lowest(q)
        T_over = T_goal.copy()
        T_over[2, 3] += max(0.0, z - goal_low)
        res = self.ik(T_over, "tool0")
        if res.converged and self.arm_clear(res.q):
            self._cross(res.q, T_over, z, speed, accel)
            if goal_low < z and not self.backend.move_linear_guarded(
                    T_goal, self.cfg.view_descent_speed, self.cfg.linear_accel,
                    guard_lag_m(self.cfg.view_descent_speed, self.cfg.stop_lag_m)):
                dz = self.kin.fk(self.backend.joint_positions(), "tool0")[2, 3] - T_goal[2, 3]
                self.log(f"the way down met something {100 * dz:.1f} cm above the goal: back up, that pose is skipped")
                self.backend.move_linear(T_over, self.cfg.linear_speed, self.cfg.linear_accel)
                return False
            return True
        self.log(f"no pose {100 * (z - goal_low):.0f} cm above the goal is reachable: joint move from up here")
        self.backend.move_joints(q, speed, accel)
        return True

    def arc_waypoints(self, T0: np.ndarray, T1: np.ndarray, step_deg: float = 15.0, step_m: float = 0.05
                      ) -> list[np.ndarray]:
        """tool0 poses from T0 to T1 around the base's z axis: azimuth, radius and height interpolated (cylindrical
        coordinates, so the tool keeps out of the singular column over the base), the orientation carried round
        with the azimuth and turned geodesically between the two; at most step_deg of azimuth, twice that of
        turn and step_m of travel apart. Excludes T0, ends at T1."""
        a0, a1 = np.arctan2(T0[1, 3], T0[0, 3]), np.arctan2(T1[1, 3], T1[0, 3])
        da = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
        r0, r1 = np.hypot(T0[0, 3], T0[1, 3]), np.hypot(T1[0, 3], T1[1, 3])
        R1_local = rot_z(-da)[:3, :3] @ T1[:3, :3]  # T1's orientation as if at T0's azimuth
        dp, dr = pose_error(T0, T1)
        n = max(1, int(np.ceil(max(abs(np.degrees(da)) / step_deg, np.degrees(dr) / (2 * step_deg), dp / step_m))))
        out = []
        for k in range(1, n + 1):
            t = k / n
            a, r = a0 + t * da, (1 - t) * r0 + t * r1
            T = np.eye(4)
            T[:3, 3] = [r * np.cos(a), r * np.sin(a), (1 - t) * T0[2, 3] + t * T1[2, 3]]
            T[:3, :3] = rot_z(t * da)[:3, :3] @ interpolate_pose(rot4(T0[:3, :3]), rot4(R1_local), t)[:3, :3]
            out.append(T)
        out[-1] = T1.copy()
        return out

    def cross_waypoints(self, q0: np.ndarray, q_over: np.ndarray, T_over: np.ndarray, z: float,
                        speed: float | None = None, accel: float | None = None) -> list[np.ndarray] | None:
        """The joint waypoints of the crossing from q0 to q_over (tool0 at T_over) at the clearance height z: q_over
        alone where the joints' straight path stays up there; else (the joints' straight path can swing the tool far
        down between two high poses: 13 cm, onto a 22 cm extinguisher, between two survey views either side of the
        base) the quicker, at speed and accel, of two ways that stay up: one waypoint raised over the dip
        (`raised_via`), or IK of `arc_waypoints`, each checked; None when neither does."""
        if self.path_min_z(q0, q_over) >= z - 0.005:
            return [q_over]
        speed = self.cfg.joint_speed if speed is None else speed
        accel = self.cfg.joint_accel if accel is None else accel
        via = self.raised_via(q0, q_over, z)
        ways = [w for w in ([via, q_over] if via is not None else None, self._arc_joints(q0, T_over, z)) if w]
        return min(ways, key=lambda w: joint_path(q0, w, speed, accel).duration) if ways else None

    def _arc_joints(self, q0: np.ndarray, T_over: np.ndarray, z: float) -> list[np.ndarray] | None:
        """Joints through `arc_waypoints` from q0 to T_over, each reached and each straight step staying above z;
        None where one does not."""
        qs, q = [], q0
        for T in self.arc_waypoints(self.kin.fk(q0, "tool0"), T_over):
            res = self.ctrl.solve_ik(q, T, "tool0", q_posture=q, max_steps=400)
            if not (res.converged and self.arm_clear(res.q) and self.path_min_z(q, res.q, 8) >= z - 0.005):
                return None
            qs.append(res.q)
            q = res.q
        return qs

    def _cross(self, q_over: np.ndarray, T_over: np.ndarray, z: float, speed: float, accel: float) -> None:
        """The crossing between two poses at the clearance height z (`cross_waypoints`): a joint move, or one
        chained joint move through the raised waypoint or the arc's waypoints (RobotBackend.move_joints_path); where
        no way over the dip or round the base keeps the tool up, the direct joint move."""
        qs = self.cross_waypoints(self.backend.joint_positions(), q_over, T_over, z, speed, accel)
        if qs is None:
            self.log("the crossing at the clearance height swings the tool low and no way over the dip or round the "
                     "base keeps it up: direct joint move")
        if qs is None or len(qs) == 1:
            self.backend.move_joints(q_over, speed, accel)
        else:
            self.backend.move_joints_path(qs, speed, accel, self.cfg.blend_m)  # one motion, not a stop at each

    def raised_via(self, q0: np.ndarray, q1: np.ndarray, z: float, margin: float = 0.02, tries: int = 3
                   ) -> np.ndarray | None:
        """A waypoint for a joint move from q0 to q1 whose straight path dips below z (two high poses either side of
        the base swing the wrist down between them): the path's joint-space midpoint with tool0 raised until the
        lowest frame there stands `margin` over z, kept when both straight halves stay above z; None otherwise."""
        q_mid = 0.5 * (np.asarray(q0, float) + np.asarray(q1, float))
        T = self.kin.fk(q_mid, "tool0")
        q_seed, raise_m = q_mid, max(0.0, z + margin - self.lowest(q_mid))
        for _ in range(tries):
            T_up = T.copy()
            T_up[2, 3] += raise_m
            res = self.ctrl.solve_ik(q_seed, T_up, "tool0", q_posture=q_mid, max_steps=400)
            if not (res.converged and self.arm_clear(res.q)):
                return None
            dip = z - min(self.path_min_z(q0, res.q, 12), self.path_min_z(res.q, q1, 12))
            if dip <= 0.005:
                return res.q
            q_seed, raise_m = res.q, raise_m + dip + margin
        return None

    def move_frame(self, T_base_frame: np.ndarray | list[np.ndarray], frame: str, what: str) -> np.ndarray:
        """Joint-space move putting `frame` at the first reachable pose (see `ik`); returns it.

        RobotError when none is reachable."""
        poses = T_base_frame if isinstance(T_base_frame, list) else [T_base_frame]
        best, blocked = None, 0
        for T in poses:
            res = self.ik(T, frame)
            if res.converged and self.arm_clear(res.q):
                if self.move_joints_clear(res.q):
                    return T
                blocked += 1
                continue
            best = res if best is None or res.pos_err < best.pos_err else best
        if blocked:
            raise WayBlocked(way_blocked(what))
        raise RobotError(f"{what} is unreachable ({1000 * best.pos_err:.0f} mm, {np.degrees(best.rot_err):.0f} deg "
                         "from the closest reachable pose, or only with the elbow down): move the object closer to "
                         "the robot")

    def move_tcp_linear(self, T_base_tcp: np.ndarray, speed: float, accel: float | None = None) -> None:
        """Straight-line move of the TCP (the backend moves tool0), at `accel` (default `linear_accel`)."""
        T_tool0 = T_base_tcp @ np.linalg.inv(self.kin.frame_offset("tcp"))
        self.backend.move_linear(T_tool0, speed, self.cfg.linear_accel if accel is None else accel)

    def move_tcp_guarded(self, T_base_tcp: np.ndarray, speed: float, stop_lag_m: float | None = None) -> bool:
        """Straight-line move of the TCP that stops where the arm meets something (`PBVSConfig.stop_lag_m`, grown
        with the speed by robot.motion.trajectory.guard_lag_m, unless `stop_lag_m` is given)."""
        T_tool0 = T_base_tcp @ np.linalg.inv(self.kin.frame_offset("tcp"))
        lag = guard_lag_m(speed, self.cfg.stop_lag_m) if stop_lag_m is None else stop_lag_m
        return self.backend.move_linear_guarded(T_tool0, speed, self.cfg.linear_accel, lag)

    def hold(self, seconds: float, dt: float = 0.02) -> None:
        """Keep the current joints for a while (servo in place for seconds / dt steps of dt each)."""
        q = self.backend.joint_positions()
        for _ in range(max(1, int(round(seconds / dt)))):
            self.backend.servo_joints(q, dt)
        self.backend.servo_stop()

    # --- the loop ----------------------------------------------------------------------------------------------
    def _match(self, seen: list[np.ndarray], T_prev: np.ndarray) -> np.ndarray | None:
        """The pose in view nearest the estimate, when it is the same object by the survey's rule
        (robot.geometry.footprint.same_instance) and within `match_radius_m`: a touching neighbour is not the target."""
        if not seen:
            return None
        crossable = may_cross(self.card)
        if crossable:  # one lying across the target may stand nearer than the target's own pose
            seen = [T for T in seen if not crossing(T, T_prev)] or seen
        d = [np.linalg.norm(T[:3, 3] - T_prev[:3, 3]) for T in seen]
        i = int(np.argmin(d))
        if d[i] > self.cfg.match_radius_m:
            return None
        if not same_instance(seen[i], T_prev, self.card.size, may_cross=crossable):
            self.log(f"  the pose in view stands {100 * d[i]:.1f} cm from the target's estimate, its footprint "
                     "beside the target's: a neighbour, not the target")
            return None
        return seen[i]

    def first_view_joints(self, T_est: np.ndarray) -> np.ndarray | None:
        """The joints of the view of the estimate that `_look` moves to first (IK from the current joints): the
        first reachable one keeping the arm out of the objects' box, else the first reachable; None when none is."""
        later = None
        for T_view in self.view_poses(T_est):
            res = self.ik(T_view, "camera", keepout=True)
            if not (res.converged and self.arm_clear(res.q)):
                continue
            if self.arm_clear(res.q, keepout=True):
                return res.q
            later = res.q if later is None else later
        return later

    def _look(self, T_est: np.ndarray, perceive: Perceive) -> np.ndarray:
        """Move to the best reachable view of the estimate and re-detect it there; when it is not seen, try the next
        views (up to `max_view_tries`). Views that keep the upper arm out of the objects' box come first, the others
        (reachable with the elbow up) after them; within a servo the variant that saw the target last time comes
        first of all (`_view_used`: a support view that did not pose it then rarely does 5 mm on). TargetLost if
        never seen, RobotError if no view is reachable."""
        tried, best, later = 0, None, []
        around = getattr(perceive, "around", None)  # a tracked target (robot.perception.target_track) sees only itself
        poses = list(enumerate(self.view_poses(T_est)))
        if self._view_used is not None and self._view_used < len(poses):
            poses.insert(0, poses.pop(self._view_used))

        def look_from(i: int, T_view: np.ndarray, q: np.ndarray) -> np.ndarray | None:
            if not self.move_joints_clear(q):
                return None
            T_new = self._match(around(T_est) if around is not None else perceive(), T_est)
            if T_new is not None:
                self._view_used, self._T_view_used = i, T_view
            return T_new

        for i, T_view in poses:
            res = self.ik(T_view, "camera", keepout=True)
            if not (res.converged and self.arm_clear(res.q)):
                best = res if best is None or res.pos_err < best.pos_err else best
                continue
            if not self.arm_clear(res.q, keepout=True):
                later.append((i, T_view, res.q))
                continue
            T_new = look_from(i, T_view, res.q)
            if T_new is not None:
                return T_new
            tried += 1
            if tried >= self.cfg.max_view_tries:
                break
        for i, T_view, q in later[:max(0, self.cfg.max_view_tries - tried)]:
            T_new = look_from(i, T_view, q)
            if T_new is not None:
                return T_new
            tried += 1
        if tried == 0:
            raise RobotError(f"no view of the target is reachable ({1000 * best.pos_err:.0f} mm from the closest): "
                             "move the object closer to the robot")
        raise TargetLost(f"the target was not seen again from {tried} view(s) while servoing: nothing picked")

    def next_view_moves(self, T_new: np.ndarray) -> tuple[float, float]:
        """How far (m, deg) the view that saw the target last would move for the estimate T_new: next to nothing
        means the next step would look again from where this one looked."""
        if self._view_used is None or self._T_view_used is None:
            return float("inf"), float("inf")
        poses = self.view_poses(T_new)
        if self._view_used >= len(poses):
            return float("inf"), float("inf")
        dm, dr = pose_error(self._T_view_used, poses[self._view_used])
        return float(dm), float(np.degrees(dr))

    def refine(self, T_base_object: np.ndarray, perceive: Perceive) -> tuple[np.ndarray, list[ServoStep]]:
        """Move the camera to a view of the estimate, re-detect, correct; stop once the update is below tolerance,
        or once the next view would stand where this one stood (`view_tol_m`, `view_tol_deg`: another look would
        repeat this one; the looks are fused instead), or when the target, already confirmed from close, is not seen
        again (the last estimate then stands)."""
        steps: list[ServoStep] = []
        T_est = T_base_object
        self._view_used, self._T_view_used = None, None
        for it in range(1, self.cfg.max_iters + 1):
            self.on_phase("servo", f"step {it}/{self.cfg.max_iters}")
            try:
                T_new = self._look(T_est, perceive)
            except TargetLost:
                if not steps:
                    raise
                self.log(f"servo step {it}: target not seen again; grasping with the estimate of step {it - 1}")
                break
            dm, dr = pose_error(T_est, T_new)
            steps.append(ServoStep(it, dm, float(np.degrees(dr)), T_new))
            moved = float(np.linalg.norm((T_new @ self.card.grasp_pose)[:3, 3] - (T_est @ self.card.grasp_pose)[:3, 3]))
            vm, vr = self.next_view_moves(T_new)
            self.log(f"servo step {it}: pose update {1000 * dm:.1f} mm, {np.degrees(dr):.1f} deg (grasp point "
                     f"{1000 * moved:.1f} mm, next view {1000 * vm:.0f} mm, {vr:.1f} deg away)")
            T_est = T_new
            if dm <= self.cfg.pose_tol_m and np.degrees(dr) <= self.cfg.pose_tol_deg:
                break
            if moved <= self.cfg.pose_tol_m and np.degrees(dr) <= self.cfg.grasp_tol_deg:
                self.log(f"  the grasp point moved {1000 * moved:.1f} mm: close enough")
                break
            if vm <= self.cfg.view_tol_m and vr <= self.cfg.view_tol_deg:
                self.log("  the next view would stand where this one stood: the looks are fused instead")
                break
        fused = getattr(perceive, "fused", None)  # a tracked target (robot.perception.target_track): every look's
        T_all = fused(T_est) if fused is not None and steps else None  # keypoints (and the survey's) posed together
        if T_all is not None:
            T_est = T_all
        elif len(steps) >= 2 and all(lean_deg(st.T_base_object) < 1.0 for st in steps):
            T_est = mean_upright_pose([st.T_base_object for st in steps])  # the close looks' noise (a few deg of
            # yaw each) averaged out
        return T_est, steps

    def grasp_and_lift(self, T_base_object: np.ndarray, lift_to_z: float | None = None) -> tuple[bool, float, str]:
        """Approach along the grasp axis, grasp, lift straight up, hold; returns (held, lift in m, reason). The
        descent stops where the arm meets something (`PBVSConfig.stop_lag_m`), goes on once with a bounded push
        (`nudge_lag_m`), and still more than `blocked_m` short of the grasp with the suction holding nothing, backs
        off rather than push what it rests on aside, then tries the card's grasp alternatives (farthest from the
        base first: what stops the arm stands under its forearm, between the base and the grasp)."""
        grasps = [self.card.grasp_pose] + sorted(
            getattr(self.card, "grasp_alternatives", []) or [],
            key=lambda G: -float(np.linalg.norm((T_base_object @ G)[:2, 3])))
        for i, G in enumerate(grasps):
            if i:
                d = np.linalg.norm(G[:3, 3] - self.card.grasp_pose[:3, 3])
                self.log(f"trying the card's grasp alternative {i} of {len(grasps) - 1}, {100 * d:.1f} cm from the "
                         "grasp on the same face")
            T_press, blocked = self._descend(T_base_object, G, push=i == 0)
            if blocked is None:
                break
            if i == len(grasps) - 1:
                return False, 0.0, blocked
        z0 = self.kin.fk(self.backend.joint_positions(), "tcp")[2, 3]
        T_up = T_press.copy()  # straight up from the commanded press pose (also meaningful in a dry run)
        T_up[2, 3] += self.cfg.lift_m
        if lift_to_z is not None:  # straight on up to the carry height of a place that follows
            T_up[2, 3] = max(T_up[2, 3], lift_to_z)
        self.on_phase("lift", f"{100 * (T_up[2, 3] - T_press[2, 3]):.0f} cm")
        carry = None
        # the vacuum read before the lift goes on into the carry (and down to the place): what is not held is not
        # carried; it is read again over the place (Placer.place)
        if lift_to_z is not None and self.carry_plan is not None and self.backend.gripper_grasped():
            q = self.backend.joint_positions()  # the line's end as the backend's line reaches it: IK from here
            res = self.ctrl.solve_ik(q, T_up, "tcp", q_posture=q, max_steps=400)
            carry = self.carry_plan(T_base_object, res.q) if res.converged else None
        lifted = None
        if carry:
            self.log("the lift goes on into the carry to the place without a stop"
                     + (" and on into the guarded way down there" if carry.down is not None else ""))
            T_tool0 = T_up @ np.linalg.inv(self.kin.frame_offset("tcp"))
            self.backend.move_linear_into_path(T_tool0, self.cfg.lift_speed, self.cfg.linear_accel, carry.qs,
                                               carry.speed, carry.accel, self.cfg.lift_blend_m, carry.down)
            if carry.down is not None:  # on the way down to the place now: the lift was the line's, to T_up
                lifted = float(T_up[2, 3] - T_press[2, 3])
        else:
            self.move_tcp_linear(T_up, self.cfg.lift_speed)
        if lift_to_z is None:  # with a place after it the vacuum is read again over the place (Placer.place)
            self.hold(self.cfg.hold_s)
        if lifted is None:
            lifted = float(self.kin.fk(self.backend.joint_positions(), "tcp")[2, 3] - z0)
        held = self.backend.gripper_grasped()
        if not held:
            return False, lifted, "the object was not held after the lift"
        if lifted < 0.1:
            return False, lifted, f"the lift reached only {100 * lifted:.1f} cm"
        return True, lifted, ""

    def _descend(self, T_base_object: np.ndarray, grasp_pose: np.ndarray, push: bool = True
                 ) -> tuple[np.ndarray, str | None]:
        """Down to one grasp pose (object frame) through its pre-grasp, guarded, suction on: (the commanded press
        pose, None) when it got there or the suction holds, else (it, why) after backing off to the pre-grasp.
        `push`: after a first stop, go on once with the bounded push (an alternative does not: what stopped the
        first descent was pushed once already)."""
        T_grasp = self.least_turn_yaw(self.grasp_tcp_pose(T_base_object, grasp_pose))
        approach = T_grasp[:3, 2]
        T_pre = T_grasp.copy()
        T_pre[:3, 3] -= approach * self.cfg.pregrasp_m
        T_press = T_grasp.copy()
        T_press[:3, 3] += approach * self.cfg.push_m
        self.backend.gripper_open()
        self.on_phase("grasp", "approach")
        T_slow = T_grasp.copy()
        T_slow[:3, 3] -= approach * self.cfg.slow_zone_m
        chained = self._chained_approach(T_pre, T_slow) if self.cfg.slow_zone_m < self.cfg.pregrasp_m else None
        if isinstance(chained, str):
            return T_press, chained
        if chained is None:
            try:
                self.move_frame(T_pre, "tcp", "the pre-grasp pose")
            except WayBlocked as e:
                return T_press, str(e)

        def short_of_press() -> float:
            return float(np.linalg.norm(self.kin.fk(self.backend.joint_positions(), "tcp")[:3, 3] - T_press[:3, 3]))

        if chained is None:
            met = (self.cfg.slow_zone_m < self.cfg.pregrasp_m
                   and not self.move_tcp_guarded(T_slow, self.cfg.view_descent_speed))
        else:
            met = not chained
        if ((met or not self.move_tcp_guarded(T_press, self.cfg.approach_speed)) and short_of_press() > self.cfg.blocked_m
                and push):
            self.log(f"the approach met something {100 * short_of_press():.1f} cm short of the grasp: going on with "
                     "a bounded push")
            self.move_tcp_guarded(T_press, self.cfg.approach_speed, self.cfg.nudge_lag_m)
        short = short_of_press()
        self.backend.gripper_close()
        self.T_base_tcp_grasp = self.kin.fk(self.backend.joint_positions(), "tcp")  # where the pad holds it (a place)
        if push and self.cfg.push_m < short <= self.cfg.blocked_m and not self.backend.gripper_grasped():
            # stopped a little short, nothing held: the sim's servos lag past stop_lag_m on some tilted approaches
            # (hammer clutter 51002: 1.0 cm above the face of one lying across another, no contact)
            self.log(f"the approach stopped {100 * short:.1f} cm short of the grasp with nothing held: going on with "
                     "a bounded push, suction on")
            self.move_tcp_guarded(T_press, self.cfg.approach_speed, self.cfg.nudge_lag_m)
            short = short_of_press()
        if short > self.cfg.blocked_m and not self.backend.gripper_grasped():
            self.backend.gripper_open()
            self.log(f"the approach stopped {100 * short:.1f} cm short of the grasp with nothing held: the arm rests "
                     "on something there; backing off without pushing it")
            self.move_tcp_linear(T_pre, self.cfg.approach_speed)
            return T_press, (f"the approach was blocked {100 * short:.1f} cm short of the grasp: something stands "
                             "where the arm must go (the arm stopped on it and backed off)")
        return T_press, None

    def _chained_approach(self, T_pre: np.ndarray, T_slow: np.ndarray) -> bool | str | None:
        """The joint move to the pre-grasp (or, where that stands under the clearance height, to straight above it
        there) going on without a stop into the guarded line down to T_slow (RobotBackend.move_joints_into_guarded:
        the guard on before the line has run `guard_lead_m`, inside the clearance margin). Only where the
        approach is vertical (the line over the pre-grasp then is the approach's own) and the arm starts up at the
        clearance height. True / False: the line arrived / stopped at or under the pre-grasp (met something there);
        a string: it stopped above the pre-grasp (the way down to it is blocked; the arm went back up); None:
        nothing moved (the pre-grasp move and the approach go as two moves)."""
        cfg, z = self.cfg, self.cfg.clear_z
        q0 = self.backend.joint_positions()
        if z is None or T_pre[2, 2] > -np.cos(np.radians(1.0)) or self.lowest(q0) < z:
            return None
        res = self.ik(T_pre, "tcp")
        if not (res.converged and self.arm_clear(res.q)):
            return None
        T_top, q_top = T_pre.copy(), res.q
        rise = z - self.lowest(res.q)
        if rise > 0:  # the pre-grasp stands under the clearance height: the line starts straight above it there
            T_top[2, 3] += rise
            res = self.ik(T_top, "tcp")
            if not (res.converged and self.arm_clear(res.q)):
                return None
            q_top = res.q
        q_top = unwrap_joints(q_top, q0, self.kin.lower, self.kin.upper)
        off = np.linalg.inv(self.kin.frame_offset("tcp"))
        qs = self.cross_waypoints(q0, q_top, T_top @ off, z)
        if qs is None:
            return None
        arrived = self.backend.move_joints_into_guarded(
            qs, cfg.joint_speed, cfg.joint_accel, GuardedLine(T_slow @ off, cfg.view_descent_speed, cfg.linear_accel,
                                                              guard_lag_m(cfg.view_descent_speed, cfg.stop_lag_m),
                                                              cfg.guard_lead_m), cfg.blend_m)
        dz = float(self.kin.fk(self.backend.joint_positions(), "tcp")[2, 3] - T_pre[2, 3])
        if arrived or dz <= 0.005:
            return bool(arrived)
        self.log(f"the way down to the pre-grasp pose met something {100 * dz:.1f} cm above it: back up")
        self.move_tcp_linear(T_top, cfg.linear_speed)
        return way_blocked("the pre-grasp pose")

    def pick(self, T_base_object: np.ndarray, perceive: Perceive, carry: bool = False) -> PickOutcome:
        """Refine the estimate by servoing, then grasp and lift (with `carry`, on up to the carry height over
        everything: a place follows); RobotError for unreachable or lost targets."""
        T_est, steps = self.refine(T_base_object, perceive)
        lift_to = None
        if carry and self.cfg.clear_z is not None:
            T_g = self.grasp_tcp_pose(T_est)
            lift_to = self.cfg.clear_z + float(T_g[2, 3] - T_est[2, 3])  # the object's bottom at the clearance height
        ok, lifted, reason = self.grasp_and_lift(T_est, lift_to)
        return PickOutcome(ok, reason, T_est, steps, lifted)
