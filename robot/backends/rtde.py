"""A real UR arm (`RTDEConfig.robot_model`, default ur5) through ur-rtde: monitored moveJ/moveL, paced servoJ, suction on digital IO, and a stop on any fault.

Every command first checks the connection and the safety status (protective stop, emergency stop, safety mode,
control script running) and raises RobotError with one line. Moves are sent asynchronously and watched, so a
protective stop, a lost connection or Ctrl-C mid-move stops the arm (stopJ/stopL) and raises. `stop()` sends
servoStop/stopJ/stopL as needed and stopScript; `close()` also disconnects; both are idempotent.
The UR's TCP is set to `T_tool0_tcp` (`setTcp`) and converted back, so `tcp_pose()` is always tool0 (the flange).
Robotiq grippers are not in ur-rtde 1.6.5's Python package: grasping is a digital output (suction) only.
"""
from __future__ import annotations

import logging
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field, fields

import cv2
import numpy as np

from robot.backends.base import CameraInfo, RobotBackend
from robot.errors import RobotError, RobotFault

log = logging.getLogger(__name__)

#: UR safety modes in which motion is allowed (1 NORMAL, 2 REDUCED); the others are stops, faults or violations.
SAFETY_MODES = {1: "normal", 2: "reduced", 3: "protective stop", 4: "recovery", 5: "safeguard stop",
                6: "system emergency stop", 7: "robot emergency stop", 8: "violation", 9: "fault",
                10: "validate joint id", 11: "undefined", 12: "automatic mode safeguard stop",
                13: "three-position enabling stop"}
_MOVABLE_SAFETY_MODES = (1, 2)
UR_FLAG_UPLOAD_SCRIPT, UR_FLAG_UPPER_RANGE_REGISTERS = 1, 8  # ur_rtde 1.6.5 RTDEControlInterface.Flags

#: ur_rtde's connect errors (a substring of its message) -> what happened and what to do, one line
CONNECT_ERRORS = {
    "registers are already in use": "input registers 0-23 are in use by a fieldbus adapter or URCap (EtherNet/IP, "
                                    "PROFINET, MODBUS): rerun with --rtde-upper-registers (or upper_registers: true "
                                    "in the robot config)",
    "enable remote control": "the robot is not in Remote Control mode: switch it to Remote Control on the pendant "
                             "(enable it under Settings > System > Remote Control first), then rerun",
    "Failed to start control script": "the control script did not start within 5 s: the robot is in Local mode, or a "
                                      "program or popup holds it: switch to Remote Control, stop the program and "
                                      "close popups on the pendant, then rerun",
}


class RobotConnectError(RobotFault):
    """The robot could not be connected to or refused the connection (a fault of the cell, not of the input)."""


def pose_to_ur(T: np.ndarray) -> list[float]:
    """4x4 pose -> UR's [x, y, z, rx, ry, rz] (rotation vector, axis * angle)."""
    T = np.asarray(T, dtype=float)
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    return [float(v) for v in T[:3, 3]] + [float(v) for v in rvec.ravel()]


def ur_to_pose(p) -> np.ndarray:
    """UR's [x, y, z, rx, ry, rz] -> 4x4 pose."""
    a = np.asarray(p, dtype=float).ravel()
    if a.shape != (6,) or not np.isfinite(a).all():
        raise RobotError(f"the robot reported a malformed pose {list(a)}: expected [x, y, z, rx, ry, rz]")
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(a[3:].reshape(3, 1))[0]
    T[:3, 3] = a[:3]
    return T


def check_field_types(obj, where: str) -> None:
    """Refuse dataclass fields whose value does not have the annotated plain type (float, int, bool, str, each
    optionally `| None`), so a hand-written config fails with one line naming the key, not deep inside a move."""
    kinds = {"float": (int, float), "int": (int,), "bool": (bool,), "str": (str,)}
    for f in fields(obj):
        parts = [t.strip() for t in str(f.type).split("|")]
        base = [t for t in parts if t != "None"]
        if len(base) != 1 or base[0] not in kinds:
            continue
        v = getattr(obj, f.name)
        if v is None and "None" in parts:
            continue
        ok = isinstance(v, kinds[base[0]]) and (base[0] == "bool" or not isinstance(v, bool))
        if ok and base[0] == "float" and not np.isfinite(v):
            ok = False
        if not ok:
            want = {"float": "a finite number", "int": "an integer", "bool": "true or false",
                    "str": "a string"}[base[0]]
            raise RobotError(f"{where}: '{f.name}' must be {want}{' or null' if 'None' in parts else ''}, got {v!r}")


@dataclass
class SuctionIO:
    """Suction gripper on UR digital IO. `vacuum_input` indexes the digital input bits: 0-7 standard, 8-15
    configurable, 16-17 tool; None means no sensor (then `gripper_grasped` raises)."""

    output: int = 0
    output_kind: str = "standard"        # standard | configurable | tool
    active_high: bool = True
    vacuum_input: int | None = None
    vacuum_active_high: bool = True
    blowoff_output: int | None = None     # same kind as `output`; pulsed on release when given
    grasp_timeout_s: float = 1.0          # wait this long for the vacuum sensor after switching suction on
    settle_s: float = 0.3                 # wait after switching on (no sensor) and after release

    def __post_init__(self) -> None:
        check_field_types(self, "robot config: gripper")
        top = {"standard": 7, "configurable": 7, "tool": 1}
        if self.output_kind not in top:
            raise RobotError(f"gripper output_kind '{self.output_kind}' unknown: use standard, configurable or tool")
        for name in ("output", "blowoff_output"):
            v = getattr(self, name)
            if v is not None and not (0 <= v <= top[self.output_kind]):
                raise RobotError(f"gripper {name} {v} out of range 0..{top[self.output_kind]} for {self.output_kind} outputs")
        if self.vacuum_input is not None and not (0 <= self.vacuum_input <= 17):
            raise RobotError(f"gripper vacuum_input {self.vacuum_input} out of range 0..17")


@dataclass
class RTDEConfig:
    """How to talk to the robot; see docs/real_robot.md."""

    robot_ip: str
    frequency: float | None = None        # RTDE rate; None: the robot's own (500 Hz e-Series, 125 Hz CB3)
    servo_lookahead_time: float = 0.1     # servoJ lookahead, s, ur-rtde range [0.03, 0.2]
    servo_gain: float = 300.0             # servoJ proportional gain, range [100, 2000]
    T_tool0_tcp: np.ndarray = field(default_factory=lambda: np.eye(4))
    gripper: SuctionIO = field(default_factory=SuctionIO)
    reconnect_attempts: int = 2           # before a command, a lost connection is retried this often (never mid-move)
    reconnect_delay_s: float = 0.5
    poll_s: float = 0.01                  # how often a running move is checked
    move_start_timeout_s: float = 1.0     # a move must show as started within this
    script_start_timeout_s: float = 5.0   # a re-uploaded control script must be running within this
    move_timeout_s: float = 60.0          # and end within this
    joint_tolerance: float = 0.005        # rad: a finished moveJ must be this close to its target
    position_tolerance: float = 0.002     # m:   a finished moveL must be this close to its target
    stop_joint_accel: float = 2.0         # rad/s^2 for stopJ / servoStop
    stop_linear_accel: float = 1.0        # m/s^2 for stopL
    contact_grace_s: float = 0.1          # a guarded moveL ignores toolContact this long after its start
    camera_latency_s: float = 0.1         # a frame arriving sooner than this after a move ended may show it moving
    fk_check_tolerance: float = 0.01      # m: the model's FK must match the robot's flange pose at connect
    fk_settle_s: float = 0.5              # ... after the reported pose has had this long to follow setTcp
    robot_model: str | None = None        # ur3 | ur3e | ur5 | ur5e | ur10 | ur10e (robot.arms.ur_models); None: ur5
    tool: list | None = None              # the tool's solids on tool0 (tool_geometry); None: guessed from the TCP
    upper_registers: bool = False         # use input registers 24-47 (0-23 owned by a fieldbus adapter or URCap)

    def __post_init__(self) -> None:
        from robot.arms.ur_models import get_model

        check_field_types(self, "robot config")
        self.robot_model_given = self.robot_model is not None
        self.robot_model = get_model(self.robot_model).name
        if not isinstance(self.robot_ip, str) or not self.robot_ip.strip():
            raise RobotError("robot_ip is empty: pass --robot-ip with the robot's address")
        if not 0.03 <= self.servo_lookahead_time <= 0.2:
            raise RobotError(f"servo_lookahead_time {self.servo_lookahead_time} outside ur-rtde's range [0.03, 0.2] s")
        if not 100 <= self.servo_gain <= 2000:
            raise RobotError(f"servo_gain {self.servo_gain} outside ur-rtde's range [100, 2000]")
        if self.frequency is not None and not 1 <= self.frequency <= 500:
            raise RobotError(f"frequency {self.frequency} Hz outside 1..500 (500 on e-Series, 125 on CB3)")
        T = np.asarray(self.T_tool0_tcp, dtype=float)
        if T.shape != (4, 4):
            raise RobotError(f"T_tool0_tcp must be 4x4, got shape {T.shape}")
        self.T_tool0_tcp = T
        self.tool_parts()

    def tool_parts(self) -> list[tuple[str, np.ndarray, tuple[float, float, float]]]:
        """The `tool` solids as (kind, position on tool0, dims): {kind: cylinder|box, position: [x, y, z], dims:
        [radius, half length, 0] or box half extents} each; [] when none are given."""
        if self.tool is None:
            return []
        if not isinstance(self.tool, list):
            raise RobotError("robot config: 'tool' must be a list of {kind, position, dims} parts")
        parts = []
        for i, p in enumerate(self.tool):
            try:
                kind, pos, dims = p["kind"], np.asarray(p["position"], float), tuple(float(v) for v in p["dims"])
                if kind not in ("cylinder", "box") or pos.shape != (3,) or len(dims) != 3 or \
                        not np.isfinite([*pos, *dims]).all() or min(dims[:2]) <= 0:
                    raise ValueError(kind)
            except (KeyError, TypeError, ValueError):
                raise RobotError(f"robot config: tool part {i} must be {{kind: cylinder|box, position: [x, y, z], "
                                 "dims: [3 positive sizes, m]}} (tool0 frame)") from None
            parts.append((kind, pos, dims))
        return parts

    def apply_robot_model(self, cli: str | None) -> str:
        """Take --robot-model into account: RobotError when it contradicts the file's robot_model; returns the model."""
        from robot.arms.ur_models import resolve_robot_model

        self.robot_model = resolve_robot_model(cli, self.robot_model if self.robot_model_given else None)
        self.robot_model_given = self.robot_model_given or cli is not None
        return self.robot_model

    @classmethod
    def from_dict(cls, d: dict, robot_ip: str | None = None) -> "RTDEConfig":
        """From a YAML mapping (`gripper:` a sub-mapping, `tcp_offset: {position, quaternion}`); unknown keys refused."""
        from scipy.spatial.transform import Rotation

        d = dict(d or {})
        if robot_ip is not None:
            d["robot_ip"] = robot_ip
        known = {f.name for f in fields(cls)} - {"T_tool0_tcp"} | {"tcp_offset"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise RobotError(f"robot config: unknown key(s) {unknown}: known are {sorted(known)}")
        if "gripper" in d:
            g = d["gripper"] or {}
            if not isinstance(g, dict):
                raise RobotError("robot config: 'gripper' must be a mapping (output, output_kind, vacuum_input, ...)")
            bad = sorted(set(g) - {f.name for f in fields(SuctionIO)})
            if bad:
                raise RobotError(f"robot config: unknown gripper key(s) {bad}")
            d["gripper"] = SuctionIO(**g)
        if d.get("tcp_offset") is not None:
            t = d.pop("tcp_offset")
            try:
                q, pos = np.asarray(t["quaternion"], float), np.asarray(t["position"], float)
                if q.shape != (4,) or pos.shape != (3,) or not (np.isfinite(q).all() and np.isfinite(pos).all()):
                    raise ValueError("shape")
                T = np.eye(4)
                T[:3, :3] = Rotation.from_quat(q).as_matrix()
                T[:3, 3] = pos
            except (KeyError, TypeError, ValueError, IndexError):
                raise RobotError("robot config: tcp_offset must be {position: [x, y, z], quaternion: [x, y, z, w]} "
                                 "(metres, tool0 frame)") from None
            d["T_tool0_tcp"] = T
        d.pop("tcp_offset", None)
        if "robot_ip" not in d:
            raise RobotError("robot config: robot_ip missing: pass --robot-ip")
        return cls(**d)

    @classmethod
    def from_yaml(cls, path, robot_ip: str | None = None) -> "RTDEConfig":
        """Load a robot config YAML (keys as `from_dict`); `robot_ip` (e.g. from --robot-ip) overrides the file's."""
        from pathlib import Path

        import yaml

        p = Path(path)
        if not p.is_file():
            raise RobotError(f"robot config '{p}' not found: see docs/real_robot.md for an example")
        try:
            d = yaml.safe_load(p.read_bytes().decode("utf-8")) or {}
        except (yaml.YAMLError, UnicodeDecodeError, RecursionError) as e:
            raise RobotError(f"robot config '{p}' is not valid YAML: {str(e).splitlines()[0]}") from None
        if not isinstance(d, dict):
            raise RobotError(f"robot config '{p}' must be a mapping of settings")
        return cls.from_dict(d, robot_ip)


@dataclass
class RTDEInterfaces:
    """The three ur-rtde classes; tests swap in a recording fake."""

    control: Callable
    receive: Callable
    io: Callable

    @classmethod
    def ur_rtde(cls) -> "RTDEInterfaces":
        """The real ur-rtde classes."""
        try:
            import rtde_control
            import rtde_io
            import rtde_receive
        except ImportError:
            raise RobotError("ur-rtde is not installed: pip install ur-rtde") from None
        return cls(rtde_control.RTDEControlInterface, rtde_receive.RTDEReceiveInterface, rtde_io.RTDEIOInterface)


class RTDEBackend(RobotBackend):
    """A UR arm over RTDE. `read_only=True` opens only the receive interface (no script upload, cannot move)."""

    def __init__(self, config: RTDEConfig, camera=None, camera_info: CameraInfo | None = None,
                 interfaces: RTDEInterfaces | None = None, read_only: bool = False,
                 fk: Callable[[np.ndarray], np.ndarray] | None = None,
                 sleep: Callable[[float], None] = _time.sleep, clock: Callable[[], float] = _time.monotonic) -> None:
        self.config = config
        self.camera = camera
        self._camera_info = camera_info
        self.read_only = read_only
        self.fk = fk
        self._sleep, self._clock = sleep, clock
        self._ifs = interfaces or RTDEInterfaces.ur_rtde()
        self._T_tcp_tool0 = np.linalg.inv(config.T_tool0_tcp)
        self.rtde_c = self.rtde_r = self.rtde_io = None
        self._servoing = False
        self._moving: str | None = None     # "moveJ" / "moveL" while one runs
        self._stopped_at: float | None = None  # time.monotonic() when the last motion ended (camera_frame waits)
        self._script_stopped = False
        self._closed = False
        self._servo_next: float | None = None
        self._period: float | None = None   # the RTDE control period, which waitPeriod paces to
        self._connect()

    # -- connection and status -------------------------------------------------------------------------------
    def _connect(self) -> None:
        ip = self.config.robot_ip
        hint = ("check the cable/IP (ping it), that the robot is powered on, brakes released, and in Remote Control "
                "mode (e-Series)")
        try:
            freq = -1.0 if self.config.frequency is None else float(self.config.frequency)
            self.rtde_r = self._ifs.receive(ip, freq)
            self._check_safety("connect")
            if not self.read_only:
                if self.config.upper_registers:
                    self.rtde_c = self._ifs.control(ip, freq, UR_FLAG_UPLOAD_SCRIPT | UR_FLAG_UPPER_RANGE_REGISTERS)
                else:
                    self.rtde_c = self._ifs.control(ip, freq)
                self._period = 1.0 / freq if freq > 0 else (float(self.rtde_c.getStepTime()) or None)
                self.rtde_io = self._ifs.io(ip, False, True) if self.config.upper_registers else self._ifs.io(ip)
                if not self.rtde_c.setTcp(pose_to_ur(self.config.T_tool0_tcp)):
                    raise RobotError("the robot refused setTcp: check the TCP offset in the robot config")
            self._check_fk()
        except RobotError:
            self._disconnect()
            raise
        except RuntimeError as e:
            self._disconnect()
            known = next((v for k, v in CONNECT_ERRORS.items() if k in str(e)), None)
            if known is not None:
                raise RobotConnectError(f"cannot connect to the UR at {ip}: {known}") from None
            raise RobotConnectError(f"cannot connect to the UR at {ip} ({str(e).splitlines()[0] if str(e) else 'no reply'}): "
                             f"{hint}") from None

    def _check_fk(self) -> None:
        """The reported flange pose must match the chosen model's FK; when another model fits, say which. Within the
        tolerance, a model that fits at least twice as well as the chosen one (off by more than half the tolerance)
        also counts as the better fit: a UR3 and a UR3e are only 8.5 mm apart at some poses.

        Read-only (dry run) the robot's TCP stays the pendant's, so the flange is taken as the reported TCP pose
        undone by `T_tool0_tcp`: a mismatch that another model explains is refused, any other is only a warning."""
        if self.fk is None:
            return
        tol = self.config.fk_check_tolerance
        # the receive interface's stream may still carry the pose from before setTcp for a few periods: a
        # mismatch counts only once it has lasted fk_settle_s
        for _ in range(int(self.config.fk_settle_s / self.config.poll_s) + 1):
            q = self.joint_positions()
            if self.rtde_c is not None:
                p_robot = self.tcp_pose()[:3, 3]
            else:
                p_robot = (ur_to_pose(self.rtde_r.getActualTCPPose()) @ self._T_tcp_tool0)[:3, 3]
            err = float(np.linalg.norm(self.fk(q)[:3, 3] - p_robot))
            if err <= tol / 2:
                return
            self._sleep(self.config.poll_s)
        from robot.arms.ur_models import MODELS, dh_fk

        chosen = self.config.robot_model
        fits = {n: float(np.linalg.norm(dh_fk(n, q)[:3, 3] - p_robot)) for n in MODELS if n != chosen}
        best = min(fits, key=fits.get)
        if err <= tol and fits[best] > err / 2:
            return
        if fits[best] <= tol:
            raise RobotError(f"this robot matches {best}, not {chosen} (its flange is {1000 * err:.0f} mm from the "
                             f"{chosen} model's, {1000 * fits[best]:.0f} mm from the {best}'s): use --robot-model "
                             f"{best} (or robot_model: {best} in robot.yaml)")
        if self.rtde_c is None:
            log.warning("dry run: the robot model cannot be checked: the reported TCP is %.0f mm from the %s model's "
                        "with tcp_offset (is the pendant's TCP another one?); the real run checks it", 1000 * err,
                        chosen)
            return
        raise RobotError(f"the robot's flange pose differs from the {chosen} model's by {1000 * err:.0f} mm and "
                         f"matches no other UR model: check --robot-model and the TCP offset in the config")

    def _connected(self) -> bool:
        ifs = [self.rtde_r] + ([] if self.read_only else [self.rtde_c, self.rtde_io])
        return all(i is not None and i.isConnected() for i in ifs)

    def _ensure_connected(self, what: str, allow_reconnect: bool) -> None:
        if self._closed:
            raise RobotFault(f"{what}: the robot connection is closed")
        if self._connected():
            return
        if allow_reconnect:
            for _ in range(self.config.reconnect_attempts):
                self._sleep(self.config.reconnect_delay_s)
                for i in (self.rtde_r, self.rtde_c, self.rtde_io):
                    if i is not None and not i.isConnected():
                        try:
                            i.reconnect()
                        except RuntimeError:
                            pass
                if self._connected():
                    log.warning("reconnected to the robot at %s", self.config.robot_ip)
                    return
        raise RobotFault(f"{what}: lost the connection to the robot at {self.config.robot_ip}: check the network "
                         f"and the robot, then rerun")

    def _check_safety(self, what: str) -> None:
        r = self.rtde_r
        if r.isEmergencyStopped():
            raise RobotFault(f"{what}: the robot is emergency-stopped: release the E-stop, re-enable it on the "
                             f"pendant, then rerun")
        if r.isProtectiveStopped():
            raise RobotFault(f"{what}: the robot is protective-stopped: find the cause, unlock it on the pendant, "
                             f"then rerun")
        mode = int(r.getSafetyMode())
        if mode not in _MOVABLE_SAFETY_MODES:
            raise RobotFault(f"{what}: the robot's safety mode is '{SAFETY_MODES.get(mode, mode)}': clear it on the "
                             f"pendant, then rerun")

    def _restore_tcp(self, what: str) -> None:
        """A TCP set by a program ends with it: set it again for the control script that runs now."""
        if not self.rtde_c.setTcp(pose_to_ur(self.config.T_tool0_tcp)):
            raise RobotFault(f"{what}: the robot refused setTcp after the control script restarted")

    def _ready(self, what: str, moving: bool = False) -> None:
        """Connection (reconnect only when not moving), safety status, and a running control script."""
        if self.read_only:
            raise RobotError(f"{what}: this connection is read-only (dry run): nothing is sent to the robot")
        self._ensure_connected(what, allow_reconnect=not moving)
        self._check_safety(what)
        if not moving and (self._script_stopped or not self.rtde_c.isProgramRunning()):
            if not self.rtde_c.reuploadScript():
                raise RobotFault(f"{what}: the control script is not running and could not be restarted: "
                                 f"check Remote Control mode on the pendant")
            # ur_rtde sends the script and returns: the controller reports it running a few periods later
            for _ in range(int(self.config.script_start_timeout_s / self.config.poll_s) + 1):
                if self.rtde_c.isProgramRunning():
                    break
                self._sleep(self.config.poll_s)
            else:
                raise RobotFault(f"{what}: the re-uploaded control script did not start within "
                                 f"{self.config.script_start_timeout_s:.0f} s: check Remote Control mode and popups "
                                 "on the pendant")
            self._script_stopped = False
            self._restore_tcp(what)
        elif moving and not self.rtde_c.isProgramRunning():
            # a protective or emergency stop also ends the script; the receive stream may show it a period later
            for _ in range(max(1, int(0.1 / self.config.poll_s))):
                self._sleep(self.config.poll_s)
                self._check_safety(what)
            raise RobotFault(f"{what}: the robot's control script stopped during the motion")

    # -- state ---------------------------------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        self._ensure_connected("joint_positions", allow_reconnect=True)
        q = np.asarray(self.rtde_r.getActualQ(), dtype=float)
        if q.shape != (6,) or not np.isfinite(q).all():
            raise RobotError(f"the robot reported malformed joint angles {q.tolist()}")
        return q

    def tcp_pose(self) -> np.ndarray:
        """tool0 in base: the UR TCP pose (TCP set to T_tool0_tcp) times its inverse; FK of q when read-only."""
        self._ensure_connected("tcp_pose", allow_reconnect=True)
        if self.read_only:
            if self.fk is None:
                raise RobotError("a read-only connection needs the UR5 model (fk) to give the flange pose")
            return self.fk(self.joint_positions())
        return ur_to_pose(self.rtde_r.getActualTCPPose()) @ self._T_tcp_tool0

    def time(self) -> float:
        return self._clock()

    # -- motion --------------------------------------------------------------------------------------------------
    def _leave_servo(self) -> None:
        if self._servoing:
            self.servo_stop()

    def _motion_ended(self) -> None:
        """No motion runs now; the camera's next frame must arrive after this (camera_frame)."""
        self._moving = None
        self._stopped_at = _time.monotonic()

    def _watch_move(self, kind: str, send: Callable[[], bool], error: Callable[[], float], tol: float,
                    stop_when: Callable[[], bool] | None = None, short_ok: bool = False) -> bool:
        """Send an asynchronous move and watch it to its end; any fault stops the arm and raises. With
        `stop_when` (checked after `contact_grace_s`), stopL where it turns true and return True (stopped short).
        `short_ok` (a guarded move): ending farther than `tol` from the target means it rests on something (True),
        not an error."""
        c = self.rtde_c
        before = c.getAsyncOperationProgressEx().operationId()
        self._moving = kind
        try:
            if not send():
                raise RobotFault(f"{kind}: the robot refused the move (unreachable or outside its safety limits)")
            t0 = self._clock()
            seen = False
            while True:
                self._ready(kind, moving=True)
                if stop_when is not None and self._clock() - t0 >= self.config.contact_grace_s and stop_when():
                    c.stopL(self.config.stop_linear_accel, False)
                    self._ready(kind, moving=True)
                    self._motion_ended()
                    return True
                st = c.getAsyncOperationProgressEx()
                seen = seen or st.isAsyncOperationRunning() or st.operationId() != before
                if seen and not st.isAsyncOperationRunning():
                    break
                elapsed = self._clock() - t0
                if not seen and elapsed > self.config.move_start_timeout_s:
                    if error() <= tol:
                        break  # too short to be seen running, and already there
                    raise RobotFault(f"{kind}: the move never started on the robot within "
                                     f"{self.config.move_start_timeout_s:.1f} s")
                if elapsed > self.config.move_timeout_s:
                    raise RobotFault(f"{kind}: the move did not finish within {self.config.move_timeout_s:.0f} s")
                self._sleep(self.config.poll_s)
            self._ready(kind, moving=True)  # a protective stop also ends the operation: it is no arrival
            err = error()
            if err > tol and short_ok:
                self._motion_ended()
                return True
            if err > tol:
                raise RobotFault(f"{kind}: the move ended {err:.4f} away from its target (tolerance {tol}): "
                                 f"check for a collision or a safety limit on the pendant")
        except BaseException:
            self.stop()
            raise
        self._motion_ended()
        return False

    def move_joints(self, q: np.ndarray, speed: float = 0.5, accel: float = 1.0) -> None:
        """Blocking moveJ (joint-linear), watched to its end."""
        q = np.asarray(q, dtype=float).ravel()
        if q.shape != (6,) or not np.isfinite(q).all():
            raise RobotError(f"moveJ: target must be 6 finite joint angles, got shape {q.shape}")
        self._leave_servo()
        self._ready("moveJ")
        target = [float(v) for v in q]
        self._watch_move("moveJ", lambda: self.rtde_c.moveJ(target, float(speed), float(accel), True),
                         lambda: float(np.abs(self.joint_positions() - q).max()), self.config.joint_tolerance)

    def move_joints_path(self, qs: list[np.ndarray], speed: float = 0.5, accel: float = 1.0,
                         blend_m: float = 0.02) -> None:
        """Blocking moveJ through the waypoints (ur_rtde's moveJ(path): each [q, speed, accel, blend]), blended
        within blend_m of each one but the last, watched to its end."""
        path = [np.asarray(q, dtype=float).ravel() for q in qs]
        if not path:
            return
        if any(q.shape != (6,) or not np.isfinite(q).all() for q in path):
            raise RobotError("moveJ path: every waypoint must be 6 finite joint angles")
        self._leave_servo()
        self._ready("moveJ")
        rows = [[float(v) for v in q] + [float(speed), float(accel), float(blend_m) if i < len(path) - 1 else 0.0]
                for i, q in enumerate(path)]
        q_end = path[-1]
        self._watch_move("moveJ path", lambda: self.rtde_c.moveJ(rows, True),
                         lambda: float(np.abs(self.joint_positions() - q_end).max()), self.config.joint_tolerance)
        # ur_rtde runs a path by stopping its control script and uploading it again with the path injected
        self._restore_tcp("moveJ path")
        self._check_fk()

    def _move_l(self, T_base_tool: np.ndarray, speed: float, accel: float, guarded: bool,
                arrive_m: float | None = None) -> bool:
        """moveL of the TCP to T_base_tool @ T_tool0_tcp, watched to its end; `guarded`: stopped (True) where the
        controller's toolContact reports a contact, or where it ends more than `arrive_m` from the target."""
        T = np.asarray(T_base_tool, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise RobotError(f"moveL: target must be a finite 4x4 pose, got shape {T.shape}")
        self._leave_servo()
        self._ready("moveL")
        target = pose_to_ur(T @ self.config.T_tool0_tcp)
        return self._watch_move("moveL", lambda: self.rtde_c.moveL(target, float(speed), float(accel), True),
                                lambda: float(np.linalg.norm(self.tcp_pose()[:3, 3] - T[:3, 3])),
                                max(self.config.position_tolerance, arrive_m or 0.0) if guarded
                                else self.config.position_tolerance,
                                stop_when=(lambda: self.rtde_c.toolContact([0.0] * 6) > 0) if guarded else None,
                                short_ok=guarded)

    def move_linear(self, T_base_tool: np.ndarray, speed: float = 0.1, accel: float = 0.5) -> None:
        """Blocking moveL of the TCP to T_base_tool @ T_tool0_tcp, watched to its end."""
        self._move_l(T_base_tool, speed, accel, guarded=False)

    def move_linear_guarded(self, T_base_tool: np.ndarray, speed: float = 0.05, accel: float = 0.5,
                            stop_lag_m: float = 0.01) -> bool:
        """moveL watched for a contact (the controller's toolContact, from any direction, judged from its joint
        currents): on one, stopL and hold there (False). Without one it arrived (True) when it ends within
        stop_lag_m of the target, as the sim backend judges it; farther, it rests on something (False)."""
        return not self._move_l(T_base_tool, speed, accel, guarded=True, arrive_m=stop_lag_m)

    def servo_joints(self, q: np.ndarray, dt: float) -> None:
        """One servoJ step (configured lookahead and gain), then wait out the period: waitPeriod when dt is the
        RTDE period (getStepTime), else sleep to a deadline carried across calls so the loop does not drift."""
        q = np.asarray(q, dtype=float).ravel()
        if q.shape != (6,) or not np.isfinite(q).all():
            raise RobotError(f"servoJ: target must be 6 finite joint angles, got shape {q.shape}")
        if not dt > 0:
            raise RobotError(f"servoJ: dt must be positive, got {dt}")
        try:
            self._ready("servoJ", moving=self._servoing)
            c = self.rtde_c
            t_start = c.initPeriod()
            ok = c.servoJ([float(v) for v in q], 0.0, 0.0, float(dt), self.config.servo_lookahead_time,
                          self.config.servo_gain)
            self._servoing = True
            if not ok:
                raise RobotError("servoJ: the robot refused the servo target")
        except BaseException:
            if self._servoing:
                self.stop()
            raise
        if self._period is not None and abs(dt - self._period) < 1e-6:
            c.waitPeriod(t_start)
            return
        now = self._clock()
        if self._servo_next is None or now - self._servo_next > dt:
            self._servo_next = now  # first step, or fell behind by more than a period: restart the schedule
        self._servo_next += dt
        left = self._servo_next - now
        if left > 0:
            self._sleep(left)

    def servo_stop(self) -> None:
        """servoStop (decelerate) and leave servo mode."""
        self._servo_next = None
        if not self._servoing:
            return
        self._servoing = False
        self._ensure_connected("servoStop", allow_reconnect=False)
        self.rtde_c.servoStop(self.config.stop_joint_accel)
        self._stopped_at = _time.monotonic()

    # -- gripper -------------------------------------------------------------------------------------------------
    def _set_output(self, pin: int, on: bool) -> None:
        g = self.config.gripper
        setter = {"standard": self.rtde_io.setStandardDigitalOut, "configurable": self.rtde_io.setConfigurableDigitalOut,
                  "tool": self.rtde_io.setToolDigitalOut}[g.output_kind]
        if not setter(pin, bool(on) == g.active_high):
            raise RobotError(f"the robot refused to set {g.output_kind} digital output {pin}")

    def _vacuum(self) -> bool:
        g = self.config.gripper
        if g.vacuum_input is None:
            raise RobotError("no vacuum sensor configured: set gripper.vacuum_input in the robot config to sense a grasp")
        self._ensure_connected("gripper_grasped", allow_reconnect=True)
        return bool(self.rtde_r.getDigitalInState(g.vacuum_input)) == g.vacuum_active_high

    def gripper_close(self) -> None:
        """Suction on; wait for the vacuum sensor (up to grasp_timeout_s), or settle_s without a sensor."""
        self._ready("gripper_close", moving=self._servoing)
        g = self.config.gripper
        self._set_output(g.output, True)
        if g.vacuum_input is None:
            self._sleep(g.settle_s)
            return
        t0 = self._clock()
        while not self._vacuum() and self._clock() - t0 < g.grasp_timeout_s:
            self._sleep(self.config.poll_s)

    def gripper_open(self) -> None:
        """Suction off (a blow-off pulse when configured) and wait settle_s."""
        self._ready("gripper_open", moving=self._servoing)
        g = self.config.gripper
        self._set_output(g.output, False)
        if g.blowoff_output is not None:
            self._set_output(g.blowoff_output, True)
            self._sleep(g.settle_s)
            self._set_output(g.blowoff_output, False)
        self._sleep(g.settle_s)

    def gripper_grasped(self) -> bool:
        return self._vacuum()

    # -- camera --------------------------------------------------------------------------------------------------
    def camera_frame(self) -> np.ndarray:
        if self.camera is None:
            raise RobotError("no camera: pass --camera SOURCE")
        read_after = getattr(self.camera, "read_after", None)  # robot.io.camera.CameraSource
        if read_after is not None and self._stopped_at is not None:
            img = read_after(self._stopped_at + self.config.camera_latency_s)
        else:
            img = self.camera.read()
        info = self._camera_info
        if info is not None and img.shape[:2] != (info.height, info.width):
            raise RobotError(f"the camera gives {img.shape[1]}x{img.shape[0]} frames but the camera file is for "
                             f"{info.width}x{info.height}: recalibrate or set the camera resolution")
        return img

    def camera_info(self) -> CameraInfo:
        if self._camera_info is None:
            raise RobotError("no camera intrinsics: pass --camera-file camera.yaml")
        return self._camera_info

    # -- stopping ------------------------------------------------------------------------------------------------
    def stop(self) -> None:
        """servoStop / stopJ / stopL as needed, then stopScript; never raises (best effort on a lost link)."""
        c = self.rtde_c
        servoing, moving = self._servoing, self._moving
        self._servoing, self._moving, self._servo_next = False, None, None
        if c is None or self._script_stopped:
            return
        steps = []
        if servoing:
            steps.append(lambda: c.servoStop(self.config.stop_joint_accel))
        if moving == "moveJ":
            steps.append(lambda: c.stopJ(self.config.stop_joint_accel, False))
        elif moving == "moveL":
            steps.append(lambda: c.stopL(self.config.stop_linear_accel, False))
        steps.append(c.stopScript)
        for step in steps:
            try:
                step()
            except Exception as e:  # keep going: the script stop matters most
                log.warning("while stopping the robot: %s", e)
        self._script_stopped = True

    def close(self) -> None:
        """stop(), disconnect, release the camera (idempotent). Suction stays as it is: a held object is not dropped."""
        if self._closed:
            return
        self.stop()
        self._disconnect()
        if self.camera is not None:
            try:
                self.camera.close()
            finally:
                self.camera = None
        self._closed = True

    def _disconnect(self) -> None:
        for name in ("rtde_io", "rtde_c", "rtde_r"):
            i = getattr(self, name)
            if i is not None:
                try:
                    if name == "rtde_c" and not self._script_stopped and i.isConnected():
                        i.stopScript()  # ur_rtde 1.6.5 aborts the process disconnecting with its script running
                        self._script_stopped = True
                    i.disconnect()
                except Exception as e:
                    log.warning("while disconnecting %s: %s", name, e)
                setattr(self, name, None)


def open_rtde_backend(config: RTDEConfig, limits=None, dry_run: bool = False, camera=None,
                      camera_info: CameraInfo | None = None, fk=None,
                      interfaces: RTDEInterfaces | None = None) -> RobotBackend:
    """The backend `robot.pick --backend rtde` uses: always behind SafeBackend; `dry_run` connects read-only
    (no control script, nothing can move) and prints every command instead of sending it."""
    from robot.backends.safety import DryRunBackend, SafeBackend, SafetyLimits

    if fk is None:
        from robot.motion.kinematics import build_kinematics

        fk = build_kinematics(config.robot_model).fk
    limits = limits or SafetyLimits.for_model(config.robot_model)
    if dry_run:
        inner = RTDEBackend(config, camera=None, camera_info=camera_info, interfaces=interfaces, read_only=True, fk=fk)
        return SafeBackend(DryRunBackend(inner, fk=fk, camera=camera, camera_info=camera_info, limits=limits),
                           limits, fk)
    return SafeBackend(RTDEBackend(config, camera, camera_info, interfaces, fk=fk), limits, fk)
