"""The one interface `robot.pick` and `calib.handeye` use to drive a UR5, real or simulated."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


@dataclass
class CameraInfo:
    """Pinhole intrinsics in the OpenCV convention (x right, y down, z forward)."""

    width: int
    height: int
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (N,) OpenCV distortion coefficients

    def to_dict(self) -> dict:
        """The camera file of DESIGN.md."""
        return {"width": int(self.width), "height": int(self.height),
                "K": np.asarray(self.K, float).tolist(), "dist": np.asarray(self.dist, float).ravel().tolist()}


@dataclass
class GuardedLine:
    """A guarded straight line of tool0 that a chained move ends with: move_linear_guarded's target (4x4), speed
    (m/s), acceleration (m/s^2) and stop lag (m), and at most how much of it (m) may run before its guard is on (the
    line starts as the move before it brakes, where the backend blends)."""

    T_base_tool: np.ndarray
    speed: float
    accel: float
    stop_lag_m: float
    lead_m: float = 0.03


class RobotBackend(ABC):
    """A UR5 with a gripper and a wrist camera. Poses are 4x4 matrices of tool0 (flange) in the `base` frame."""

    #: UR joint order: shoulder_pan, shoulder_lift, elbow, wrist_1, wrist_2, wrist_3
    n_joints: int = 6

    @abstractmethod
    def joint_positions(self) -> np.ndarray:
        """Measured joint angles (6,) in radians."""

    @abstractmethod
    def tcp_pose(self) -> np.ndarray:
        """Measured pose of tool0 in the base frame (4x4)."""

    @abstractmethod
    def move_joints(self, q: np.ndarray, speed: float = 0.5, accel: float = 1.0) -> None:
        """Blocking joint-space move to q (rad) with joint speed (rad/s) and acceleration (rad/s^2) limits."""

    def move_joints_path(self, qs: list[np.ndarray], speed: float = 0.5, accel: float = 1.0,
                         blend_m: float = 0.02) -> None:
        """Blocking joint moves through the waypoints qs (each reached in joint space; rad/s, rad/s^2), not
        stopping at the ones between (blended within blend_m of them where the backend blends). This default, for
        a backend that cannot chain moves, stops at each."""
        for q in qs:
            self.move_joints(q, speed, accel)

    @abstractmethod
    def move_linear(self, T_base_tool: np.ndarray, speed: float = 0.1, accel: float = 0.5) -> None:
        """Blocking straight-line Cartesian move of tool0 to a pose (4x4), speed in m/s, accel in m/s^2."""

    def move_linear_into_path(self, T_base_tool: np.ndarray, speed: float, accel: float, qs: list[np.ndarray],
                              joint_speed: float, joint_accel: float, blend_m: float = 0.02,
                              then: GuardedLine | None = None) -> bool:
        """A straight line of tool0 to T_base_tool (m/s, m/s^2) going on into joint moves through qs (rad/s,
        rad/s^2) without a stop, started as the line has blend_m left where the backend blends; with `then` (a held
        object's way down to a place), on into that guarded line (as move_joints_into_guarded). True unless `then`
        stopped short or was not made. This default, for a backend that cannot blend, stops at the end of each and
        makes `then` only while the vacuum reads held there (over the place, as a place that crosses on its own)."""
        self.move_linear(T_base_tool, speed, accel)
        if len(qs):
            self.move_joints_path(qs, joint_speed, joint_accel, blend_m)
        if then is None:
            return True
        return self.gripper_grasped() and self.move_linear_guarded(then.T_base_tool, then.speed, then.accel,
                                                                   then.stop_lag_m)

    def move_joints_into_guarded(self, qs: list[np.ndarray], joint_speed: float, joint_accel: float,
                                 line: GuardedLine, blend_m: float = 0.02) -> bool:
        """Joint moves through qs (rad/s, rad/s^2) going on without a stop into the guarded line (as
        move_linear_guarded: stopped where tool0 lags its stop lag), the line started as the joint moves brake where
        the backend blends, at most line.lead_m of it run before its guard is on; True when the line arrived. This
        default, for a backend that cannot blend a joint move into a line, stops between them (one waypoint: a
        plain move_joints)."""
        if len(qs) == 1:
            self.move_joints(qs[0], joint_speed, joint_accel)
        elif len(qs):
            self.move_joints_path(qs, joint_speed, joint_accel, blend_m)
        return self.move_linear_guarded(line.T_base_tool, line.speed, line.accel, line.stop_lag_m)

    def move_linear_guarded(self, T_base_tool: np.ndarray, speed: float = 0.05, accel: float = 0.5,
                            stop_lag_m: float = 0.01) -> bool:
        """A straight-line move of tool0 that stops, and holds there, where the arm meets something (tool0 more
        than stop_lag_m behind where the motion has it); True when it arrived. This default, for a backend that
        cannot watch its lag, makes the whole move (the robot's own safety stops a collision) and reports arrival."""
        self.move_linear(T_base_tool, speed, accel)
        return float(np.linalg.norm(self.tcp_pose()[:3, 3] - np.asarray(T_base_tool, float)[:3, 3])) <= stop_lag_m

    @abstractmethod
    def servo_joints(self, q: np.ndarray, dt: float) -> None:
        """One step of streaming joint servoing toward q; returns after dt seconds (sim or real time)."""

    @abstractmethod
    def servo_stop(self) -> None:
        """Leave streaming servo mode, decelerating to rest."""

    @abstractmethod
    def gripper_open(self) -> None:
        """Release (suction off / jaws open) and wait until released."""

    @abstractmethod
    def gripper_close(self) -> None:
        """Grasp (suction on / jaws closed) and wait for the grasp to settle."""

    @abstractmethod
    def gripper_grasped(self) -> bool:
        """Whether an object is held (vacuum/contact or jaw-width sensing)."""

    @abstractmethod
    def camera_frame(self) -> np.ndarray:
        """The newest wrist-camera image, HxWx3 uint8 RGB."""

    @abstractmethod
    def camera_info(self) -> CameraInfo:
        """Intrinsics of the wrist camera in use."""

    @abstractmethod
    def time(self) -> float:
        """Seconds on this backend's clock (simulated time in sim, wall time on hardware)."""

    @abstractmethod
    def stop(self) -> None:
        """Stop all motion now and leave the robot safe (idempotent, never raises for an already stopped robot)."""

    def close(self) -> None:
        """Release connections and resources; calls `stop` first."""
        self.stop()

    def __enter__(self) -> "RobotBackend":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
