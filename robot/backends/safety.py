"""Safety for any backend: workspace box, joint and speed limits, a dry run that never moves, and a stop on Ctrl-C.

Speed and acceleration requests above the limits are CLAMPED (with one warning line per kind of command);
targets outside the workspace box or the joint limits are REFUSED with a `SafetyError`, and nothing is sent.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from anyokp.cli_io import log as stderr_log  # dry-run lines are progress for people: stderr
from robot.backends.base import CameraInfo, GuardedLine, RobotBackend
from robot.errors import RobotError, SafetyError

log = logging.getLogger(__name__)

Fk = Callable[[np.ndarray], np.ndarray]

_FLOAT_KEYS = ("margin", "max_tcp_speed", "max_tcp_accel", "max_joint_speed", "max_joint_accel")
_VEC_KEYS = ("workspace_min", "workspace_max", "joint_min", "joint_max")


def _vec(value, n: int, what: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise SafetyError(f"{what} must be a list of {n} numbers, got {value!r}") from None
    if a.shape != (n,) or not np.isfinite(a).all():
        raise SafetyError(f"{what} must be {n} finite numbers, got {value!r}")
    return a


def rigid_pose(T: np.ndarray, what: str = "pose") -> np.ndarray:
    """Return T as a float 4x4 rigid transform, or raise SafetyError naming what is wrong with it."""
    a = np.asarray(T, dtype=float)
    if a.shape != (4, 4) or not np.isfinite(a).all():
        raise SafetyError(f"refused: {what} must be a finite 4x4 matrix, got shape {a.shape}")
    R = a[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or abs(np.linalg.det(R) - 1.0) > 1e-5
            or np.abs(a[3] - [0, 0, 0, 1]).max() > 1e-9):
        raise SafetyError(f"refused: {what} is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return a


@dataclass
class SafetyLimits:
    """TCP workspace box in the base frame (metres), speed limits and joint limits enforced on every command."""

    workspace_min: np.ndarray
    workspace_max: np.ndarray
    joint_min: np.ndarray
    joint_max: np.ndarray
    margin: float = 0.01             # the box shrinks by this much on every side
    max_tcp_speed: float = 0.25      # m/s
    max_tcp_accel: float = 1.0       # m/s^2
    max_joint_speed: float = 1.0     # rad/s
    max_joint_accel: float = 1.5     # rad/s^2
    T_tool0_tcp: np.ndarray = field(default_factory=lambda: np.eye(4))  # the tool tip, also kept inside the box

    def __post_init__(self) -> None:
        self.workspace_min = _vec(self.workspace_min, 3, "workspace_min")
        self.workspace_max = _vec(self.workspace_max, 3, "workspace_max")
        self.joint_min = _vec(self.joint_min, 6, "joint_min")
        self.joint_max = _vec(self.joint_max, 6, "joint_max")
        self.T_tool0_tcp = rigid_pose(self.T_tool0_tcp, "T_tool0_tcp")
        for k in _FLOAT_KEYS:
            v = getattr(self, k)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (v == 0 and k != "margin"):
                raise SafetyError(f"{k} must be a positive number, got {v!r}")
            setattr(self, k, float(v))
        if np.any(self.workspace_max - self.workspace_min <= 2 * self.margin):
            raise SafetyError("workspace_max must exceed workspace_min by more than twice the margin on every axis")
        if np.any(self.joint_max <= self.joint_min):
            raise SafetyError("joint_max must exceed joint_min for every joint")

    @property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """The usable box (workspace shrunk by the margin)."""
        return self.workspace_min + self.margin, self.workspace_max - self.margin

    @classmethod
    def default_ur5(cls) -> "SafetyLimits":
        """Limits for the sim table scene: reach of a UR5 above the table (z = 0), URDF joint limits, slow speeds."""
        return cls.for_model("ur5")

    @classmethod
    def for_model(cls, robot_model: str, table_z: float = 0.0) -> "SafetyLimits":
        """Starting limits for a UR model (robot.arms.ur_models): a box of its reach above the table (at base-frame
        height `table_z`: 0 for an arm standing on it, below 0 for one on a pedestal), its joint limits, slow
        speeds. Shrink the box to your cell before use on a robot."""
        from robot.arms.ur_models import get_model

        arm = get_model(robot_model)
        r = arm.reach
        return cls(workspace_min=np.array([-r, -r, table_z]), workspace_max=np.array([r, r, r + 0.15]),
                   joint_min=arm.lower, joint_max=arm.upper)

    @classmethod
    def from_dict(cls, d: dict, where: str = "safety limits") -> "SafetyLimits":
        """Build from a mapping; workspace_min/max are required, everything else defaults to `default_ur5`."""
        if not isinstance(d, dict):
            raise SafetyError(f"{where}: expected a mapping of limit names to values")
        known = set(_FLOAT_KEYS) | set(_VEC_KEYS) | {"tcp_offset"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SafetyError(f"{where}: unknown key(s) {unknown}: the known ones are {sorted(known)}")
        missing = [k for k in ("workspace_min", "workspace_max") if k not in d]
        if missing:
            raise SafetyError(f"{where}: {missing} missing: give the TCP box in the robot base frame, metres")
        base = cls.default_ur5()
        kw = {k: d.get(k, getattr(base, k)) for k in _FLOAT_KEYS + _VEC_KEYS}
        if d.get("tcp_offset") is not None:
            kw["T_tool0_tcp"] = _pose_from_file(d["tcp_offset"], f"{where}: tcp_offset")
        return cls(**kw)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> "SafetyLimits":
        """Load a limits file (YAML, keys as the dataclass fields; `tcp_offset: {position, quaternion}` optional)."""
        import yaml

        p = Path(path)
        if not p.is_file():
            raise SafetyError(f"safety limits file '{p}' not found: write one (see docs/real_robot.md)")
        try:
            d = yaml.safe_load(p.read_bytes().decode("utf-8"))
        except (yaml.YAMLError, UnicodeDecodeError, RecursionError) as e:
            raise SafetyError(f"safety limits file '{p}' is not valid YAML: {str(e).splitlines()[0]}") from None
        return cls.from_dict(d, f"'{p}'")

    def to_dict(self) -> dict:
        """The YAML form read back by `from_dict`."""
        from scipy.spatial.transform import Rotation

        d = {k: np.asarray(getattr(self, k)).tolist() for k in _VEC_KEYS}
        d.update({k: getattr(self, k) for k in _FLOAT_KEYS})
        d["tcp_offset"] = {"position": self.T_tool0_tcp[:3, 3].tolist(),
                           "quaternion": Rotation.from_matrix(self.T_tool0_tcp[:3, :3]).as_quat().tolist()}
        return d


def _pose_from_file(d, what: str) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    if not isinstance(d, dict) or set(d) != {"position", "quaternion"}:
        raise SafetyError(f"{what} must be {{position: [x, y, z], quaternion: [x, y, z, w]}}")
    q = _vec(d["quaternion"], 4, f"{what} quaternion")
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise SafetyError(f"{what} quaternion must have unit norm, got norm {np.linalg.norm(q):.4f}")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = _vec(d["position"], 3, f"{what} position")
    return T


def check_pose(T_base_tool: np.ndarray, limits: SafetyLimits) -> None:
    """Refuse a tool0 pose whose flange or tool tip leaves the workspace box (SafetyError, one line)."""
    T = rigid_pose(T_base_tool, "target pose")
    lo, hi = limits.box
    for name, p in (("tool0", T[:3, 3]), ("tcp", (T @ limits.T_tool0_tcp)[:3, 3])):
        bad = (p < lo - 1e-9) | (p > hi + 1e-9)
        if bad.any():
            axis = "xyz"[int(np.flatnonzero(bad)[0])]
            raise SafetyError(f"refused: {name} at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m is outside the workspace box "
                              f"on {axis} (allowed {np.round(lo, 3).tolist()} .. {np.round(hi, 3).tolist()} m, "
                              f"margin included): nothing was sent")


def check_joints(q: np.ndarray, limits: SafetyLimits) -> np.ndarray:
    """Refuse joint angles outside the joint limits; returns q as a float (6,) array."""
    a = np.asarray(q, dtype=float).reshape(-1)
    if a.shape != (6,) or not np.isfinite(a).all():
        raise SafetyError(f"refused: joint target must be 6 finite angles in radians, got shape {a.shape}")
    bad = (a < limits.joint_min) | (a > limits.joint_max)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise SafetyError(f"refused: joint {j} target {a[j]:.3f} rad is outside its limits "
                          f"[{limits.joint_min[j]:.3f}, {limits.joint_max[j]:.3f}]: nothing was sent")
    return a


def check_joint_path(q_from: np.ndarray, q_to: np.ndarray, limits: SafetyLimits, fk: Fk, samples: int = 20) -> None:
    """Refuse a joint-linear move (as moveJ makes) whose tool passes outside the workspace box anywhere on the way."""
    q0, q1 = np.asarray(q_from, float), np.asarray(q_to, float)
    for s in np.linspace(0.0, 1.0, max(2, samples)):
        try:
            check_pose(fk(q0 + s * (q1 - q0)), limits)
        except SafetyError as e:
            raise SafetyError(f"{e} (at {s:.0%} of the joint move)") from None


def _clamp(value: float, limit: float, what: str, warned: set) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise SafetyError(f"refused: {what} must be a positive number, got {value!r}")
    if v > limit:
        if what not in warned:
            log.warning("%s %.3f clamped to the safety limit %.3f", what, v, limit)
            warned.add(what)
        return limit
    return v


class SafeBackend(RobotBackend):
    """Wraps any backend and enforces SafetyLimits on every command: clamps speeds, refuses targets outside limits.

    With `fk` (q -> 4x4 tool0 pose, e.g. `UR5Kinematics().fk`) joint moves are checked along their whole
    joint-linear path and servo steps are also held to the workspace box and the TCP speed limit.
    """

    def __init__(self, inner: RobotBackend, limits: SafetyLimits | None = None, fk: Fk | None = None,
                 path_samples: int = 20, max_servo_dt: float = 0.1) -> None:
        self.inner = inner
        self.limits = limits or SafetyLimits.default_ur5()
        self.fk = fk
        self.path_samples = path_samples
        self.max_servo_dt = max_servo_dt
        self._servo_q: np.ndarray | None = None
        self._warned: set = set()

    def joint_positions(self) -> np.ndarray:
        return self.inner.joint_positions()

    def tcp_pose(self) -> np.ndarray:
        return self.inner.tcp_pose()

    def _joints(self, qs: list[np.ndarray], speed: float, accel: float) -> tuple[list[np.ndarray], float, float]:
        """The joint-limit check of every waypoint and, with fk, the box check along each joint-space leg from
        here; the speeds clamped to the limits."""
        qs = [check_joints(q, self.limits) for q in qs]
        speed = _clamp(speed, self.limits.max_joint_speed, "joint speed (rad/s)", self._warned)
        accel = _clamp(accel, self.limits.max_joint_accel, "joint acceleration (rad/s^2)", self._warned)
        if self.fk is not None:
            prev = self.inner.joint_positions()
            for q in qs:
                check_joint_path(prev, q, self.limits, self.fk, self.path_samples)
                prev = q
        self._servo_q = None
        return qs, speed, accel

    def move_joints(self, q: np.ndarray, speed: float = 0.5, accel: float = 1.0) -> None:
        """Joint move after the joint-limit (and, with fk, path-in-box) checks, speeds clamped (`_joints`)."""
        (q,), speed, accel = self._joints([q], speed, accel)
        self.inner.move_joints(q, speed, accel)

    def move_joints_path(self, qs: list[np.ndarray], speed: float = 0.5, accel: float = 1.0,
                         blend_m: float = 0.02) -> None:
        """A chained joint move after move_joints' checks of every waypoint and of each leg between them (the blend
        cuts a corner by at most blend_m, inside the legs' hull), speeds clamped; one motion, no stop at each."""
        if len(qs):
            qs, speed, accel = self._joints(list(qs), speed, accel)
            self.inner.move_joints_path(qs, speed, accel, blend_m)

    def _line(self, T_base_tool: np.ndarray, speed: float, accel: float) -> tuple[float, float]:
        """The box check of a straight line's target (the box is convex, so the line stays inside) and its speeds
        clamped to the limits."""
        check_pose(T_base_tool, self.limits)
        speed = _clamp(speed, self.limits.max_tcp_speed, "TCP speed (m/s)", self._warned)
        accel = _clamp(accel, self.limits.max_tcp_accel, "TCP acceleration (m/s^2)", self._warned)
        self._servo_q = None
        return speed, accel

    def move_linear(self, T_base_tool: np.ndarray, speed: float = 0.1, accel: float = 0.5) -> None:
        """Straight-line move after the box check of the target and the speed limits (`_line`)."""
        self.inner.move_linear(np.asarray(T_base_tool, float), *self._line(T_base_tool, speed, accel))

    def move_linear_into_path(self, T_base_tool: np.ndarray, speed: float, accel: float, qs: list[np.ndarray],
                              joint_speed: float, joint_accel: float, blend_m: float = 0.02,
                              then: GuardedLine | None = None) -> bool:
        """The line into the joint path (and `then`'s guarded line) after move_linear's and move_joints_path's
        checks (the legs checked from here: the line's end has no joints here; each leg's box check holds for the
        blended corner's hull)."""
        speed, accel = self._line(T_base_tool, speed, accel)
        qs, joint_speed, joint_accel = self._joints(list(qs), joint_speed, joint_accel) if len(qs) else ([], 0.0, 0.0)
        return bool(self.inner.move_linear_into_path(np.asarray(T_base_tool, float), speed, accel, qs, joint_speed,
                                                     joint_accel, blend_m,
                                                     None if then is None else self._guarded_line(then)))

    def _guarded_line(self, line: GuardedLine) -> GuardedLine:
        """A chained move's guarded line after move_linear's checks (its target in the box, its speeds clamped)."""
        speed, accel = self._line(line.T_base_tool, line.speed, line.accel)
        return GuardedLine(np.asarray(line.T_base_tool, float), speed, accel, line.stop_lag_m, line.lead_m)

    def move_joints_into_guarded(self, qs: list[np.ndarray], joint_speed: float, joint_accel: float,
                                 line: GuardedLine, blend_m: float = 0.02) -> bool:
        """The joint moves into the guarded line after move_joints_path's checks (each leg from here) and
        move_linear's (the line's target; the blended corner lies in the hull of the last leg and the line)."""
        qs, joint_speed, joint_accel = self._joints(list(qs), joint_speed, joint_accel) if len(qs) else ([], 0.0, 0.0)
        return bool(self.inner.move_joints_into_guarded(qs, joint_speed, joint_accel, self._guarded_line(line),
                                                        blend_m))

    def move_linear_guarded(self, T_base_tool: np.ndarray, speed: float = 0.05, accel: float = 0.5,
                            stop_lag_m: float = 0.01) -> bool:
        """The guarded straight-line move after the same checks as move_linear."""
        speed, accel = self._line(T_base_tool, speed, accel)
        return bool(self.inner.move_linear_guarded(np.asarray(T_base_tool, float), speed, accel, stop_lag_m))

    def servo_joints(self, q: np.ndarray, dt: float) -> None:
        """One servo step; the step is shortened so joint (and, with fk, TCP) speed stays within the limits."""
        q = check_joints(q, self.limits)
        if not (isinstance(dt, (int, float)) and 0 < dt <= self.max_servo_dt):
            raise SafetyError(f"refused: servo period dt must be in (0, {self.max_servo_dt}] s, got {dt!r}")
        prev = self.inner.joint_positions() if self._servo_q is None else self._servo_q
        dq = q - prev
        scale = min(1.0, self.limits.max_joint_speed * dt / max(float(np.abs(dq).max()), 1e-12))
        if self.fk is not None:
            p0 = self.fk(prev)[:3, 3]
            step = float(np.linalg.norm(self.fk(prev + scale * dq)[:3, 3] - p0))
            if step > self.limits.max_tcp_speed * dt:
                scale *= self.limits.max_tcp_speed * dt / step
        if scale < 1.0 and "servo" not in self._warned:
            log.warning("servo step shortened to %.0f%% to respect the speed limits", 100 * scale)
            self._warned.add("servo")
        q_cmd = prev + scale * dq
        if self.fk is not None:
            check_pose(self.fk(q_cmd), self.limits)
        self.inner.servo_joints(q_cmd, dt)
        self._servo_q = q_cmd

    def servo_stop(self) -> None:
        self._servo_q = None
        self.inner.servo_stop()

    def gripper_open(self) -> None:
        self.inner.gripper_open()

    def gripper_close(self) -> None:
        self.inner.gripper_close()

    def gripper_grasped(self) -> bool:
        return self.inner.gripper_grasped()

    def camera_frame(self) -> np.ndarray:
        return self.inner.camera_frame()

    def camera_info(self) -> CameraInfo:
        return self.inner.camera_info()

    def time(self) -> float:
        return self.inner.time()

    def stop(self) -> None:
        self._servo_q = None
        self.inner.stop()

    def close(self) -> None:
        self.inner.close()


@dataclass
class DryRunCommand:
    """One command a dry run received instead of sending it."""

    kind: str                       # move_joints, move_linear, servo_joints, servo_stop, gripper_open, gripper_close
    target: np.ndarray | None = None
    speed: float | None = None
    accel: float | None = None
    dt: float | None = None

    def describe(self) -> str:
        """One line for the terminal."""
        parts = [f"DRY RUN {self.kind}"]
        if self.target is not None:
            t = np.asarray(self.target)
            if t.shape == (4, 4):
                from scipy.spatial.transform import Rotation

                rv = Rotation.from_matrix(t[:3, :3]).as_rotvec()
                parts.append(f"tool0 xyz={np.round(t[:3, 3], 4).tolist()} m rotvec={np.round(rv, 4).tolist()}")
            else:
                parts.append(f"q={np.round(t, 4).tolist()} rad")
        units = {"move_joints": ("rad/s", "rad/s^2"), "move_linear": ("m/s", "m/s^2")}.get(self.kind, ("", ""))
        if self.speed is not None:
            parts.append(f"speed={self.speed:.3f} {units[0]} accel={self.accel:.3f} {units[1]}")
        if self.dt is not None:
            parts.append(f"dt={self.dt:.4f} s")
        return " ".join(parts)


class DryRunBackend(RobotBackend):
    """Plans without moving: records and prints every motion and gripper command, sends none of them.

    With `inner` (e.g. a read-only RTDE connection) the state and camera are the real ones; without it, or with
    `simulate_motion` (starting from the inner backend's joints), the state is simulated: joint moves and servo steps
    jump to their targets, the TCP pose follows from `fk` (default: the UR5 model) or the last linear target, and
    the clock advances by each move's nominal duration. The gripper always reports a grasp after a close.
    """

    def __init__(self, inner: RobotBackend | None = None, fk: Fk | None = None, q0: np.ndarray | None = None,
                 camera=None, camera_info: CameraInfo | None = None,
                 printer: Callable[[str], None] | None = stderr_log,
                 limits: SafetyLimits | None = None, simulate_motion: bool = False) -> None:
        self.inner = inner
        self._sim = inner is None or simulate_motion
        self.fk = fk
        self.camera = camera
        self._camera_info = camera_info
        self.printer = printer
        self.limits = limits
        self.commands: list[DryRunCommand] = []
        if q0 is not None:
            self._q = np.asarray(q0, float).copy()
        elif inner is not None:
            self._q = inner.joint_positions()
        else:
            self._q = np.array([np.pi, -1.2, 1.6, -1.97, -1.57, 0.0])
        self._T: np.ndarray | None = None
        self._grasped = False
        self._clock = 0.0
        self._servo_steps = 0

    def _record(self, cmd: DryRunCommand, show: bool = True) -> None:
        self.commands.append(cmd)
        if show and self.printer is not None:
            self.printer(cmd.describe())

    def _fk(self, q: np.ndarray) -> np.ndarray:
        if self.fk is None:  # the inner backend's own model (e.g. the sim's arm), else the UR5
            kin = getattr(self.inner, "kin", None)
            if kin is None:
                from robot.motion.kinematics import URKinematics

                kin = URKinematics()
            self.fk = kin.fk
        return self.fk(q)

    def joint_positions(self) -> np.ndarray:
        return self._q.copy() if self._sim else self.inner.joint_positions()

    def tcp_pose(self) -> np.ndarray:
        if not self._sim:
            return self.inner.tcp_pose()
        return self._T.copy() if self._T is not None else self._fk(self._q)

    def move_joints(self, q: np.ndarray, speed: float = 0.5, accel: float = 1.0) -> None:
        q = np.asarray(q, float).copy()
        self._record(DryRunCommand("move_joints", q, float(speed), float(accel)))
        if self._sim:
            self._clock += float(np.abs(q - self._q).max()) / max(float(speed), 1e-9)
            self._q, self._T = q, None

    def move_linear(self, T_base_tool: np.ndarray, speed: float = 0.1, accel: float = 0.5) -> None:
        T = np.asarray(T_base_tool, float).copy()
        self._record(DryRunCommand("move_linear", T, float(speed), float(accel)))
        if self._sim:
            self._clock += float(np.linalg.norm(T[:3, 3] - self.tcp_pose()[:3, 3])) / max(float(speed), 1e-9)
            self._T = T

    def move_linear_guarded(self, T_base_tool: np.ndarray, speed: float = 0.05, accel: float = 0.5,
                            stop_lag_m: float = 0.01) -> bool:
        """Recorded and printed as a straight-line move; a plan assumes it arrives."""
        self.move_linear(T_base_tool, speed, accel)
        return True

    def servo_joints(self, q: np.ndarray, dt: float) -> None:
        q = np.asarray(q, float).copy()
        self._record(DryRunCommand("servo_joints", q, dt=float(dt)), show=self._servo_steps == 0)
        self._servo_steps += 1
        self._servo_last = q
        if self._sim:
            self._clock += float(dt)
            self._q, self._T = q, None

    def servo_stop(self) -> None:
        if self._servo_steps and self.printer is not None:
            self.printer(f"DRY RUN servo: {self._servo_steps} steps, last q={np.round(self._servo_last, 4).tolist()}")
        self._servo_steps = 0
        self._record(DryRunCommand("servo_stop"))

    def gripper_open(self) -> None:
        self._record(DryRunCommand("gripper_open"))
        self._grasped = False

    def gripper_close(self) -> None:
        self._record(DryRunCommand("gripper_close"))
        self._grasped = True

    def gripper_grasped(self) -> bool:
        return self._grasped

    def camera_frame(self) -> np.ndarray:
        if self.camera is not None:
            return self.camera.read()
        if self.inner is not None:
            return self.inner.camera_frame()
        raise RobotError("dry run has no camera: pass --camera SOURCE (or run with a backend that has one)")

    def camera_info(self) -> CameraInfo:
        if self._camera_info is not None:
            return self._camera_info
        if self.inner is not None:
            return self.inner.camera_info()
        raise RobotError("dry run has no camera intrinsics: pass --camera-file camera.yaml")

    def time(self) -> float:
        return self._clock if self._sim else self.inner.time()

    def stop(self) -> None:
        if self.inner is not None:
            self.inner.stop()

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()
            self.camera = None
        if self.inner is not None:
            self.inner.close()


@contextlib.contextmanager
def install_signal_handlers(backend: RobotBackend) -> Iterator[RobotBackend]:
    """Within the block, SIGINT/SIGTERM stop the robot then raise KeyboardInterrupt/SystemExit; any exception stops it.

    Previous handlers are restored on exit. Outside the main thread (where Python cannot install handlers) only the
    stop-on-exception part applies.
    """
    def handler(signum, frame):
        backend.stop()
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)

    installed = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            installed[sig] = signal.signal(sig, handler)
    try:
        yield backend
    except BaseException:
        try:
            backend.stop()
        except Exception as e:  # the original error matters more than a failed stop
            print(f"warning: stopping the robot after an error failed too: {e}", file=sys.stderr)
        raise
    finally:
        for sig, old in installed.items():
            signal.signal(sig, old)


def main(argv: list[str] | None = None) -> int:
    """`python -m robot.safety template limits.yaml` writes the default limits to edit; `check limits.yaml` prints them."""
    import argparse

    from anyokp.cli_io import add_json_argument, check_json_argument, emit_result, run_cli
    from anyokp.fileio import atomic_write_yaml
    from robot.arms.ur_models import MODELS

    ap = argparse.ArgumentParser(prog="python -m robot.safety", description="Write or check a safety limits file.")
    ap.add_argument("action", choices=["template", "check"])
    ap.add_argument("path")
    ap.add_argument("--robot-model", choices=list(MODELS), default="ur5",
                    help="template: the arm whose reach and joint limits to start from (default ur5)")
    add_json_argument(ap)
    args = ap.parse_args(argv)

    def body() -> int:
        check_json_argument(args)
        if args.action == "template":
            atomic_write_yaml(args.path, SafetyLimits.for_model(args.robot_model).to_dict(), overwrite=False)
            stderr_log(f"wrote {args.path} ({args.robot_model}): edit workspace_min/max to your cell before using it "
                       "on a robot")
            emit_result({"wrote": str(args.path)}, args.json)
        else:
            lim = SafetyLimits.from_yaml(args.path)
            lo, hi = lim.box
            stderr_log(f"{args.path}: usable TCP box {np.round(lo, 3).tolist()} .. {np.round(hi, 3).tolist()} m; "
                       f"TCP <= {lim.max_tcp_speed} m/s, joints <= {lim.max_joint_speed} rad/s")
            emit_result({"path": str(args.path), "usable_box_min": np.round(lo, 4), "usable_box_max": np.round(hi, 4),
                         **lim.to_dict()}, args.json)
        return 0

    return run_cli(body, (RobotError,))

