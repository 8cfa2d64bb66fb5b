"""Time-parameterised joint trajectories: trapezoidal speed profiles for joint moves and joint waypoint paths.

Backends that stream joint targets (the sim) sample these at their control rate.
"""
from __future__ import annotations

import numpy as np

from robot.errors import RobotError


def trapezoid_duration(distance: float, vmax: float, amax: float) -> float:
    """Time to cover `distance` from rest to rest under speed vmax and acceleration amax."""
    if vmax <= 0 or amax <= 0:
        raise RobotError(f"speed {vmax} and acceleration {amax} must be positive")
    d = abs(float(distance))
    if d * amax <= vmax * vmax:  # triangular profile: never reaches vmax
        return 2.0 * np.sqrt(d / amax)
    return d / vmax + vmax / amax


def trapezoid_progress(t: np.ndarray, distance: float, vmax: float, amax: float) -> np.ndarray:
    """Fraction s(t) in [0, 1] of the distance covered at times t along the trapezoidal profile."""
    d = abs(float(distance))
    t = np.asarray(t, float)
    if d == 0:
        return np.ones_like(t)
    T = trapezoid_duration(d, vmax, amax)
    ta = min(vmax / amax, T / 2)
    v = amax * ta
    t = np.clip(t, 0.0, T)
    s = np.where(t < ta, 0.5 * amax * t ** 2,
                 np.where(t <= T - ta, 0.5 * amax * ta ** 2 + v * (t - ta), d - 0.5 * amax * (T - t) ** 2))
    return np.clip(s / d, 0.0, 1.0)


class JointTrajectory:
    """Joint waypoints equally spaced along a path of `path_length`, timed by a trapezoidal profile on that path.

    With joint_vmax the profile's cruise speed is capped where a joint would exceed its speed limit on the steepest
    segment; the acceleration stays amax.
    """

    def __init__(self, waypoints: np.ndarray, path_length: float, vmax: float, amax: float,
                 joint_vmax: np.ndarray | None = None) -> None:
        self.q = np.atleast_2d(np.asarray(waypoints, float))
        if len(self.q) < 2:
            raise RobotError("a trajectory needs a start and at least one more waypoint")
        self.length = max(float(path_length), 1e-9)
        self.vmax, self.amax = float(vmax), float(amax)
        if joint_vmax is not None:
            n_seg = len(self.q) - 1
            dq_ds = (np.abs(np.diff(self.q, axis=0)) * n_seg / self.length).max(axis=0)  # rad per path metre
            per_speed = float((dq_ds / np.asarray(joint_vmax, float)).max())  # the worst joint's share per m/s
            if per_speed > 0:
                self.vmax = min(self.vmax, 1.0 / per_speed)
        self.duration = trapezoid_duration(self.length, self.vmax, self.amax)

    def sample(self, t: np.ndarray | float) -> np.ndarray:
        """Joint targets at time(s) t (clamped to [0, duration])."""
        s = trapezoid_progress(np.atleast_1d(t), self.length, self.vmax, self.amax) * (len(self.q) - 1)
        idx = np.arange(len(self.q))
        out = np.column_stack([np.interp(s, idx, self.q[:, j]) for j in range(self.q.shape[1])])
        return out[0] if np.ndim(t) == 0 else out


def trapezoid_time_at(s: float, distance: float, vmax: float, amax: float) -> float:
    """The time at which the trapezoidal profile has covered s of `distance` (the inverse of trapezoid_progress)."""
    d = abs(float(distance))
    s = min(max(float(s), 0.0), d)
    T = trapezoid_duration(d, vmax, amax)
    ta = min(vmax / amax, T / 2)
    da = 0.5 * amax * ta ** 2
    if s <= da:
        return float(np.sqrt(2.0 * s / amax))
    if s <= d - da:
        return float(ta + (s - da) / (amax * ta))
    return float(T - np.sqrt(2.0 * max(d - s, 0.0) / amax))


class OverlappedTrajectory:
    """Two trajectories run one after the other, the second started `start` s in (before the first ends): their
    joint changes add, so the speed passes from the one to the other without a step (a blended corner) and the
    acceleration stays within the sum of the two profiles' (the first's braking against the second's speeding up).
    """

    def __init__(self, first: JointTrajectory, second: JointTrajectory, start: float) -> None:
        if np.abs(first.q[-1] - second.q[0]).max() > 1e-9:
            raise RobotError("an overlapped trajectory's second part must start where its first ends")
        self.first, self.second = first, second
        self.start = min(max(float(start), 0.0), first.duration)
        self.duration = max(first.duration, self.start + second.duration)
        self.q = np.vstack([first.q[0], second.q[-1]])

    def sample(self, t: np.ndarray | float) -> np.ndarray:
        """Joint targets at time(s) t (clamped to [0, duration])."""
        t = np.asarray(t, float)
        return self.first.sample(t) + self.second.sample(t - self.start) - self.second.q[0]


def blend_start(first: JointTrajectory, second: JointTrajectory, blend: float) -> float:
    """When `second` starts in an OverlappedTrajectory after `first`: as `first` has `blend` (its path units) left,
    but not before `first` brakes nor longer before its end than `second` takes to reach its cruise speed (each
    joint then sees at most one profile's braking and the other's speeding up)."""
    t_left = trapezoid_time_at(first.length - blend, first.length, first.vmax, first.amax)
    t_brake = first.duration - min(first.vmax / first.amax, first.duration / 2)
    t_speed_up = min(second.vmax / second.amax, second.duration / 2)
    return max(t_left, t_brake, first.duration - t_speed_up)


def lead_start(first: JointTrajectory, line: JointTrajectory, lead: float, guard_delay: float = 0.0) -> float:
    """When a straight line (path units: metres) starts in an OverlappedTrajectory after `first`: as early as
    blend_start allows, but late enough that the line has covered at most `lead` by guard_delay after the end of
    `first` (a guard that comes on then watches all but `lead` of the line)."""
    t_lead = trapezoid_time_at(min(max(float(lead), 0.0), line.length), line.length, line.vmax, line.amax)
    return max(blend_start(first, line, first.length), first.duration + float(guard_delay) - t_lead)


def joint_path(q0: np.ndarray, qs: list[np.ndarray], speed: float, accel: float, per_segment: int = 16
               ) -> JointTrajectory:
    """Through joint waypoints without stopping at them: the polyline q0 -> qs[0] -> ... resampled equally spaced
    along its length (the largest joint change of each segment, summed), timed by one trapezoidal profile on it, so
    that no joint exceeds speed and accel (rad/s, rad/s^2) along it."""
    Q = np.vstack([np.asarray(q0, float)] + [np.asarray(q, float) for q in qs])
    seg = np.abs(np.diff(Q, axis=0)).max(axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    Q, seg = Q[keep], seg[seg > 1e-9]
    if not len(seg):
        return JointTrajectory(np.vstack([Q[0], Q[0]]), 0.0, speed, accel)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    su = np.linspace(0.0, s[-1], per_segment * len(seg) + 1)
    W = np.column_stack([np.interp(su, s, Q[:, j]) for j in range(Q.shape[1])])
    return JointTrajectory(W, float(s[-1]), speed, accel)


def leading_speeds(q0: np.ndarray, qs: list[np.ndarray], speed: float, accel: float, wrist_speed: float,
                   wrist_accel: float, wrist: tuple[int, ...] = (5,)) -> tuple[float, float]:
    """The speed and acceleration (rad/s, rad/s^2) to give joint_path (its profile's: the leading joint's) through
    qs from q0 so that the joints but `wrist` (default: wrist 3, which turns the tool about its own axis) keep
    within speed and accel and those within wrist_speed and wrist_accel: (speed, accel) unless a wrist leads."""
    Q = np.vstack([np.asarray(q0, float)] + [np.asarray(q, float) for q in qs])
    D = np.abs(np.diff(Q, axis=0))
    seg = D.max(axis=1)
    if not (seg > 1e-9).any():
        return float(speed), float(accel)
    share = D[seg > 1e-9] / seg[seg > 1e-9, None]  # each joint's speed per unit of the profile's, per segment
    mask = np.zeros(Q.shape[1], bool)
    mask[list(wrist)] = True
    arm, wr = max(float(share[:, ~mask].max()), 1e-9), max(float(share[:, mask].max()), 1e-9)
    return min(speed / arm, wrist_speed / wr), min(accel / arm, wrist_accel / wr)


def joint_move(q0: np.ndarray, q1: np.ndarray, speed: float, accel: float) -> JointTrajectory:
    """Straight joint-space move timed so that the joint moving furthest obeys speed and accel (rad/s, rad/s^2)."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    return JointTrajectory(np.vstack([q0, q1]), float(np.abs(q1 - q0).max()), speed, accel)


#: Free-motion lag of the sim's position servos on a straight tool line grows with the speed (measured on vertical
#: descents over the UR5 workspace, accel 0.5-1.2 m/s^2: 2.7 mm at 0.08 m/s, 4.8 at 0.15, 6.0 at 0.2, 7.2 at 0.25).
GUARD_LAG_PER_M_S = 0.04
GUARD_BASE_SPEED = 0.08


def guard_lag_m(speed: float, lag_at_base: float) -> float:
    """The lag (m) that stops a guarded line at `speed` (m/s): `lag_at_base` up to GUARD_BASE_SPEED, then growing by
    GUARD_LAG_PER_M_S per m/s, so a faster line keeps the same margin over its free-motion lag."""
    return float(lag_at_base + GUARD_LAG_PER_M_S * max(0.0, float(speed) - GUARD_BASE_SPEED))
