"""Putting a held object down: where (`--place X,Y,Z[,YAW]` or a name from a places file), whether the arm can get
there (checked before anything moves), and the motion: up to the carry height, across, down under the guard,
released, back up.

A place is where the object's frame origin (the bottom centre of a sim object or an onboarded one) comes to rest, in
the base frame, with the object upright; its yaw is the place's (degrees) or, when it names none, the one the object
stood at. A place with an `area` takes several objects (a clear-the-table run) side by side in a grid.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from robot.backends.base import GuardedLine
from robot.errors import RobotError
from robot.geometry.frames import rot_z
from robot.io.cards import read_mapping
from robot.motion.controller import pose_error
from robot.motion.trajectory import leading_speeds
from robot.perception.survey import unwrap_joints
from robot.tasks.pbvs import Carry

#: Gap between two objects set down side by side at one place (m).
PLACE_GAP_M = 0.03
#: The object is let go this far above the place (m): released, it drops that far.
RELEASE_ABOVE_M = 0.002


@dataclass
class Place:
    """Where a held object is put: base-frame position of its frame origin at rest, its yaw (deg; None: as it
    stood), and optionally the area (along the place's x, along its y; m) that several objects share."""

    name: str
    position: np.ndarray
    yaw_deg: float | None = None
    area: tuple[float, float] | None = None
    more: tuple["Place", ...] = ()  # taken in turn once this one is full (`--place bin+shelf`)

    def describe(self) -> str:
        p = self.position
        return (f"'{self.name}' ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m"
                + (f", yaw {self.yaw_deg:.0f} deg" if self.yaw_deg is not None else "")
                + "".join(f", then {m.describe()}" for m in self.more))

    def spots(self, size: np.ndarray) -> list[tuple["Place", np.ndarray]]:
        """(place, slot offset) of every spot for objects of footprint size[:2]: this place's `slots`, then those of
        each place in `more`."""
        return [(pl, s) for pl in (self,) + tuple(self.more) for s in pl.slots(size)]

    def slots(self, size: np.ndarray) -> list[np.ndarray]:
        """Base-frame offsets from `position` of the spots for successive objects of footprint size[:2]: with an
        area, a grid (rows along the place's x, columns along its y) centred on the position, as many as fit; without
        one, the position only."""
        if self.area is None:
            return [np.zeros(3)]
        px, py = float(size[0]) + PLACE_GAP_M, float(size[1]) + PLACE_GAP_M
        rows = max(1, int((self.area[0] + PLACE_GAP_M) // px))
        cols = max(1, int((self.area[1] + PLACE_GAP_M) // py))
        R = rot_z(math.radians(self.yaw_deg or 0.0))[:3, :3]
        out = []
        for r in range(rows):
            for c in range(cols):
                local = np.array([(r - (rows - 1) / 2) * px, (c - (cols - 1) / 2) * py, 0.0])
                out.append(R @ local)
        return out

    def pose(self, yaw_rad: float, slot: np.ndarray | None = None) -> np.ndarray:
        """The object's pose at rest there (upright), at `yaw_rad` unless the place names its own yaw."""
        T = rot_z(math.radians(self.yaw_deg) if self.yaw_deg is not None else yaw_rad)
        T[:3, 3] = self.position + (np.zeros(3) if slot is None else slot)
        return T


def _vector(v, n: int, what: str) -> np.ndarray:
    try:
        a = np.asarray(v, float).ravel()
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (n,) or not np.isfinite(a).all():
        raise RobotError(f"{what}: give {n} finite numbers")
    return a


def load_places(path: str | Path) -> dict[str, Place]:
    """A places file: `places: {NAME: {position: [x, y, z], yaw_deg: Y, area: [ax, ay]}}` (base frame, metres and
    degrees; yaw_deg and area optional); a malformed one is a one-line RobotError naming the field."""
    data = read_mapping(Path(path), "places file")
    places = data.get("places")
    if not isinstance(places, dict) or not places:
        raise RobotError(f"places file '{path}': needs a mapping 'places' of NAME: {{position: [x, y, z]}}")
    out = {}
    for name, d in places.items():
        where = f"places file '{path}', place '{name}'"
        if not isinstance(d, dict) or "position" not in d:
            raise RobotError(f"{where}: needs position: [x, y, z] (base frame, metres)")
        unknown = set(d) - {"position", "yaw_deg", "area"}
        if unknown:
            raise RobotError(f"{where}: unknown key(s) {sorted(unknown)}: use position, yaw_deg, area")
        yaw = d.get("yaw_deg")
        if yaw is not None:
            yaw = float(_vector([yaw], 1, f"{where} yaw_deg")[0])
        area = d.get("area")
        if area is not None:
            area = tuple(float(a) for a in _vector(area, 2, f"{where} area"))
            if min(area) <= 0:
                raise RobotError(f"{where} area: both extents must be positive metres")
        out[str(name)] = Place(str(name), _vector(d["position"], 3, f"{where} position"), yaw, area)
    return out


def parse_place(text: str, places: dict[str, Place]) -> Place:
    """'X,Y,Z[,YAW]' (base frame, metres, degrees), the name of a known place, or names joined by '+' (filled in
    that order: 'bin+shelf') -> Place; else a one-line RobotError."""
    if text in places:
        return places[text]
    names = text.split("+")
    if len(names) > 1 and all(n in places for n in names):
        first = places[names[0]]
        return Place(first.name, first.position, first.yaw_deg, first.area,
                     tuple(places[n] for n in names[1:]))
    parts = text.split(",")
    try:
        v = [float(t) for t in parts]
    except ValueError:
        v = []
    if len(v) not in (3, 4) or not np.isfinite(v).all():
        known = (f" or one of the places {', '.join(sorted(places))} (several joined by '+', filled in turn)"
                 if places else " (or a name with --places FILE)")
        raise RobotError(f"--place '{text}': give X,Y,Z[,YAW] in the base frame (metres, degrees){known}")
    return Place("pose", np.array(v[:3]), v[3] if len(v) == 4 else None)


@dataclass
class PlaceResult:
    """What the place did: whether the object was let go at the place, the object pose asked for, why not."""

    placed: bool
    T_place_object: np.ndarray
    reason: str = ""
    released: bool = False  # the suction was switched off (at the place or where the way down stopped)
    dropped: bool = False  # the vacuum read nothing held (before the carry or over the place): nothing went down
    chained_s: float = 0.0  # robot seconds of the rise chained into the next target's first view (`rise_into`)


def yaw_of(T: np.ndarray) -> float:
    """Yaw (rad) of a pose's x axis about base z."""
    return float(math.atan2(T[1, 0], T[0, 0]))


class Placer:
    """The place motion on a PBVSPicker's primitives (its IK, clearance crossing and guarded lines): carry, cross,
    lower under the guard, release, rise. `clear_z` is the pick's clearance height (PBVSConfig.clear_z)."""

    def __init__(self, picker, log: Callable[[str], None] = lambda s: None) -> None:
        self.p = picker
        self.cfg = picker.cfg
        self.kin = picker.kin
        self.log = log

    def carry_z(self, T_tcp_object: np.ndarray) -> float:
        """TCP height at which the held object's bottom keeps the clearance height: clear_z plus how far the object
        hangs below the TCP."""
        hang = float(T_tcp_object[2, 3])  # the object's origin (its bottom) along the TCP's z, which points down
        return float(self.cfg.clear_z or 0.0) + max(0.0, hang)

    def tcp_goal(self, T_place_object: np.ndarray, T_tcp_object: np.ndarray) -> np.ndarray:
        """The TCP pose that puts the held object at T_place_object (RELEASE_ABOVE_M above it)."""
        T = T_place_object @ np.linalg.inv(T_tcp_object)
        T[2, 3] += RELEASE_ABOVE_M
        return T

    def reachable(self, T_tcp: np.ndarray, q_seed: np.ndarray | None = None) -> np.ndarray | None:
        """Joints putting the TCP at T_tcp with the arm clear (the elbow rule), or None."""
        q0 = self.p.canonical_q(T_tcp[:3, 3]) if q_seed is None else q_seed
        res = self.p.ctrl.solve_ik(q0, T_tcp, "tcp", q_posture=self.p.canonical_q(T_tcp[:3, 3]), max_steps=400)
        return res.q if res.converged and self.p.arm_clear(res.q) else None

    def _reach(self, T_place_object: np.ndarray, T_tcp_object: np.ndarray):
        """(T_goal, T_over, q_over): the TCP at the place and at the carry height over it, and the joints over it;
        None where the arm reaches either not with the object as it is held (nothing moves)."""
        T_goal = self.tcp_goal(T_place_object, T_tcp_object)
        T_over = T_goal.copy()
        T_over[2, 3] = max(self.carry_z(T_tcp_object), float(T_goal[2, 3]) + self.cfg.pregrasp_m)
        q_over = self.reachable(T_over)
        if q_over is None or self.reachable(T_goal, q_over) is None:
            return None
        return T_goal, T_over, q_over

    def can_place(self, T_place_object: np.ndarray, T_tcp_object: np.ndarray) -> bool:
        """Whether the arm reaches T_place_object with the object as it is held, at the place and at the carry
        height over it (`place`'s own check, nothing moves)."""
        return self._reach(T_place_object, T_tcp_object) is not None

    def _over(self, T_over: np.ndarray, q_over: np.ndarray, q_from: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The joints over the place as reached from q_from (the nearer IK solution from there, when it converges,
        else q_over) and tool0's pose there."""
        q_near = self.reachable(T_over, q_from)
        return (q_over if q_near is None else q_near), T_over @ np.linalg.inv(self.kin.frame_offset("tcp"))

    def carry_waypoints(self, T_place_object: np.ndarray, T_tcp_object: np.ndarray, q_top: np.ndarray
                        ) -> Carry | None:
        """The carry from q_top (the top of the lift, at the carry height) to over T_place_object: its joint
        waypoints, as `place` would cross (PBVSPicker.cross_waypoints), and the guarded way down to the place's slow
        zone that it goes on into (`place` then starts there); None where the place is not reached, q_top is below
        the carry height, or no crossing keeps the tool up (`place` then carries as it does after a plain lift)."""
        reach = self._reach(T_place_object, T_tcp_object)
        if reach is None:
            return None
        T_goal, T_over, q_over = reach
        z_carry = float(T_over[2, 3])
        if self.kin.fk(q_top, "tcp")[2, 3] < z_carry - 0.005:
            return None
        q_over, T_over_tool0 = self._over(T_over, q_over, q_top)
        q_over = unwrap_joints(q_over, q_top, self.kin.lower, self.kin.upper)
        qs = self.p.cross_waypoints(q_top, q_over, T_over_tool0, z_carry, self.p.cfg.carry_joint_speed,
                                    self.p.cfg.carry_joint_accel)
        if qs is None:
            return None
        T_slow = self._slow(T_goal)
        cfg = self.cfg
        down = (GuardedLine(T_slow @ np.linalg.inv(self.kin.frame_offset("tcp")), cfg.place_descent_speed,
                            cfg.linear_accel, cfg.place_stop_lag_m, cfg.guard_lead_m)
                if T_over[2, 3] > T_slow[2, 3] else None)
        return Carry(qs, *leading_speeds(q_top, qs, cfg.carry_joint_speed, cfg.carry_joint_accel,
                                         cfg.carry_wrist_speed, cfg.carry_wrist_accel), down)

    def _slow(self, T_goal: np.ndarray) -> np.ndarray:
        """Where the place's way down goes slow: place_slow_zone_m over the TCP's goal."""
        T = T_goal.copy()
        T[2, 3] += self.cfg.place_slow_zone_m
        return T

    def place(self, T_place_object: np.ndarray, T_tcp_object: np.ndarray, then_view: np.ndarray | None = None
              ) -> PlaceResult:
        """Carry the held object over T_place_object, lower it under the guard, release it, rise; with `then_view`
        (the next target's estimate) the rise goes on into that target's first servo view without a stop
        (`rise_into`)."""
        b, cfg = self.p.backend, self.cfg
        reach = self._reach(T_place_object, T_tcp_object)
        if reach is None:
            return PlaceResult(False, T_place_object, "the place is out of the arm's reach with the object as it is "
                                                      "held")
        T_goal, T_over, q_over = reach
        if not b.gripper_grasped():
            return PlaceResult(False, T_place_object, "nothing is held (the vacuum reads no object): nothing to place",
                               dropped=True)
        z_carry = float(T_over[2, 3])
        T_slow = self._slow(T_goal)
        T_now = self.kin.fk(b.joint_positions(), "tcp")
        # on the way down over the place already (the lift went on into the carry and down: Carry.down): at the slow
        # zone, or stopped above it on the vertical line
        lowered = (np.linalg.norm(T_now[:2, 3] - T_goal[:2, 3]) < 0.005 and T_now[2, 3] < z_carry - 0.005
                   and pose_error(T_now, T_goal)[1] < np.radians(1.0))
        if T_now[2, 3] < z_carry - 0.005 and not lowered:  # straight up first: the held object hangs below the
            # tool (the lift ends at the carry height, a few mm under it with the load: no second move for those)
            T_up = T_now.copy()
            T_up[2, 3] = z_carry
            self.p.move_tcp_linear(T_up, cfg.linear_speed)
        dp, dr = pose_error(T_now, T_over)
        if not lowered and (dp > 0.005 or dr > np.radians(1.0)):  # (over the place already: the lift went on into
            # the carry)
            q_over, T_over_tool0 = self._over(T_over, q_over, b.joint_positions())
            self.p._cross(q_over, T_over_tool0, z_carry, cfg.carry_joint_speed, cfg.carry_joint_accel)
        if not b.gripper_grasped():  # the vacuum read after the carry (the lift had no hold): nothing goes down
            return PlaceResult(False, T_place_object, "the object was not held after the carry: dropped on the "
                                                      "way to the place", dropped=True)
        if lowered:
            arrived = bool(np.linalg.norm(T_now[:3, 3] - T_slow[:3, 3]) <= 0.003)
        else:
            arrived = (self.p.move_tcp_guarded(T_slow, cfg.place_descent_speed, cfg.place_stop_lag_m)
                       if T_over[2, 3] > T_slow[2, 3] else True)
        if arrived:
            self.p.move_tcp_guarded(T_goal, cfg.approach_speed)
        short = float(self.kin.fk(b.joint_positions(), "tcp")[2, 3] - T_goal[2, 3])
        if short > cfg.blocked_m:
            self.log(f"the way down to the place met something {100 * short:.1f} cm above it: back up, still holding")
            self.p.move_tcp_linear(T_over, cfg.linear_speed)
            return PlaceResult(False, T_place_object, f"the way down to the place is blocked {100 * short:.1f} cm "
                                                      "above it: something stands there")
        b.gripper_open()
        T_up = self.kin.fk(b.joint_positions(), "tcp")
        T_up[2, 3] += cfg.pregrasp_m
        chained = None if then_view is None else self.rise_into(T_up, then_view)
        if chained is None:
            self.p.move_tcp_linear(T_up, cfg.rise_speed, cfg.rise_accel)
        return PlaceResult(True, T_place_object, released=True, chained_s=chained or 0.0)

    def rise_top(self, T_up: np.ndarray) -> np.ndarray:
        """T_up (TCP), raised straight up where the arm there would have a frame of PBVSPicker.CLEAR_FRAMES under the
        clearance height (a low object's release: 12 cm over a bin's floor is under it): the top of a rise that a
        joint move may go on from."""
        z = self.cfg.clear_z
        q = self.p.backend.joint_positions()
        res = self.p.ctrl.solve_ik(q, T_up, "tcp", q_posture=q, max_steps=400)
        if z is None or not res.converged:
            return T_up
        out = T_up.copy()
        out[2, 3] += max(0.0, z + 0.005 - self.p.lowest(res.q))
        return out

    def rise_into(self, T_up: np.ndarray, T_next: np.ndarray, step_m: float = 0.03) -> float | None:
        """The rise to T_up (TCP; on up to the clearance height where it is under it: `rise_top`) and the joint move
        on to the first servo view of the next target (estimated at T_next) as one chained joint motion
        (RobotBackend.move_joints_path): the rise through IK waypoints step_m apart on the vertical line, the move on
        only where its joint path stays above the clearance height. Its
        robot seconds; None (nothing moved) where the rise's waypoints or the view are not reached, or the move on
        would dip lower."""
        p, b, z = self.p, self.p.backend, self.cfg.clear_z
        q_view = p.first_view_joints(T_next)
        if q_view is None or z is None:
            return None
        T_now = self.kin.fk(b.joint_positions(), "tcp")
        T_up = self.rise_top(T_up)
        n = max(1, int(np.ceil((T_up[2, 3] - T_now[2, 3]) / step_m)))
        qs, q = [], b.joint_positions()
        for k in range(1, n + 1):
            T = T_now.copy()
            T[2, 3] += (T_up[2, 3] - T_now[2, 3]) * k / n
            res = p.ctrl.solve_ik(q, T, "tcp", q_posture=q, max_steps=400)
            if not (res.converged and p.arm_clear(res.q)):
                return None
            qs.append(res.q)
            q = res.q
        q_view = unwrap_joints(q_view, q, self.kin.lower, self.kin.upper)
        if p.path_min_z(q, q_view) < z:
            return None
        self.log("the rise after the release goes on into the next target's first view")
        t0 = b.time()
        cfg = self.cfg
        speed, accel = leading_speeds(b.joint_positions(), qs + [q_view], cfg.joint_speed, cfg.joint_accel,
                                      cfg.wrist_speed, cfg.wrist_accel)
        b.move_joints_path(qs + [q_view], speed, accel, cfg.blend_m)
        return b.time() - t0


def check_place(picker, place: Place, card, slots: int = 1) -> None:
    """Refuse (RobotError, before anything moves) a place the arm cannot put this object at: none of a place's spots
    (or fewer than `slots` of them all) reachable with the TCP at the card's grasp, for some grasp yaw (suction: free
    about the approach axis), at the spot and at the carry height above it. A spot out of reach is passed over at
    the place itself (the drill does not reach the sim bin's far corner)."""
    placer = Placer(picker)
    T_grasp = np.asarray(card.grasp_pose, float)
    size = np.asarray(card.size, float)
    spots = place.spots(size)
    if len(spots) < slots:
        raise RobotError(f"the place {place.describe()} holds {len(spots)} object(s) of this size, not {slots}: give a "
                         "larger area or another place")

    def reachable(pl: Place, slot: np.ndarray) -> bool:
        for yaw in [0.0] if pl.yaw_deg is not None else [k * math.pi / 4 for k in range(8)]:
            for phi in np.radians(np.arange(0, 360, 45)):
                if placer.can_place(pl.pose(yaw, slot), np.linalg.inv(T_grasp @ rot_z(phi))):
                    return True
        return False

    n_ok = 0
    for pl in (place,) + tuple(place.more):
        mine = [slot for p, slot in spots if p is pl]
        n = 0
        for slot in mine:  # enough once this place has one spot in reach and all places together `slots`
            n += reachable(pl, slot)
            if n and n_ok + n >= slots:
                break
        if not n:
            p = pl.position
            raise RobotError(f"the place {pl.describe()} is out of the arm's reach for this object"
                             + (f" (none of its {len(mine)} spots, around ({p[0]:.3f}, {p[1]:.3f}) m)"
                                if len(mine) > 1 else "") + ": choose a place nearer the robot")
        n_ok += n
    if n_ok < slots:
        raise RobotError(f"the place {place.describe()} has {n_ok} spot(s) in the arm's reach for this object, not "
                         f"{slots}: give a larger area or another place")
