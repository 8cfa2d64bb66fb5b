"""The virtual UR controller: the sim world's arm stepped in real time, behind the dashboard, RTDE and script
servers, the wrist camera as MJPEG, and the fault switches. Runs its control loop in the calling thread."""
from __future__ import annotations

import json
import logging
import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robot.errors import RobotError
from .control import ControlServer
from .dashboard import DashboardServer
from .faults import Faults
from .program import Program
from .rtde_server import RTDEServer
from .script_server import ScriptServer
from .sim_arm import SimArm
from .state import (ROBOT_POWER_OFF, RUNTIME_STOPPED, SAFETY_ESTOP, SAFETY_NORMAL, SAFETY_PROTECTIVE,
                    ControllerState)
from .urscript import ScriptError, parse_control_script

log = logging.getLogger(__name__)

SERIAL = "20185500571"
TICK_S = 0.008  # the control loop's period: the arm, the script's loop and the state RTDE streams advance this often
SETTLED_FRAME_LEAD_S = 0.25  # a settled move's frame is published this long before the move reports finished
IDLE_FRAME_S, REPUBLISH_S = 2.0, 0.2  # idle: a fresh render every 2 s, the last one republished every 0.2 s


@dataclass
class Firmware:
    """The controller software the virtual controller answers as."""

    version: tuple[int, int, int, int]
    polyscope: str

    @property
    def e_series(self) -> bool:
        """5.x and later: 500 Hz, remote control, serial number."""
        return self.version[0] > 3

    @classmethod
    def parse(cls, text: str) -> "Firmware":
        """'5.12' / '3.15' / '5.12.0.1101534' -> Firmware; RobotError otherwise."""
        known = {3: (3, 15, 7, 106331, "Oct 12 2021"), 5: (5, 12, 0, 1101534, "Jun 10 2022")}
        try:
            parts = [int(p) for p in text.split(".")]
        except ValueError:
            parts = []
        if not 2 <= len(parts) <= 4 or parts[0] not in known:
            raise RobotError(f"--firmware '{text}': give a CB3 3.x or an e-Series 5.x version such as 3.15 or 5.12")
        base = known[parts[0]]
        v = tuple(parts + list(base[len(parts):4]))
        return cls(v, f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} ({base[4]})")


@dataclass
class Options:
    """What the controller serves."""

    host: str = "127.0.0.1"
    robot_model: str = "ur5"
    object: str = "drill"
    instances: int = 3
    seed: int = 0
    distractors: int = 0
    clutter: bool = False
    firmware: Firmware = field(default_factory=lambda: Firmware.parse("5.12"))
    faults: Faults = field(default_factory=Faults)
    out: Path = Path(".")
    card: bool = False
    backbone: str = "effnet_lite0"
    unlock_delay_s: float = 5.0
    jpeg_quality: int | str = "lossless"  # the wrist camera's stream: lossless JPEG, or a quality 1-100
    control_port: int = 0
    board: str | None = None  # a calibration board on the table instead of the objects (calib.handeye)
    onboard: bool = False  # the object alone, shown to the arm's first view (robot.onboard)


class VirtualController:
    """Build the world and every server; `run(stop)` steps it until `stop` is set; `close()` releases it all."""

    def __init__(self, opts: Options) -> None:
        from anyokp.mjpeg import MJPEGServer

        from robot.tasks.sim_setup import SimWorld
        from .files import write_camera_files, write_card_file
        from .tcp import check_loopback

        self.opts = opts
        check_loopback(opts.host)
        self.faults = opts.faults
        opts.out.mkdir(parents=True, exist_ok=True)
        # the card first, as the sim pick learns before it builds its world (the support renders' GL contexts)
        if opts.board is not None:
            from .board import board_world

            if opts.card:
                raise RobotError("--card needs the objects on the table: leave it out with --board")
            card = None
            self.world = board_world(opts.board, opts.seed, opts.robot_model)
            self.start_q = self.world.backend.joint_positions()  # above the board, as a user jogs it for hand-eye
        else:
            # the card first, as the sim pick learns before it builds its world (the support renders' GL contexts)
            card = write_card_file(opts.object, opts.out, opts.backbone) if opts.card else None
            from robot.tasks.sim_setup import object_model

            model = object_model(opts.object)
            if opts.onboard:
                from robot.tasks.onboard_setups import show_alone

                self.world = SimWorld(opts.object, 1, opts.seed, 0, robot_model=opts.robot_model)
                self.start_q, _ = show_alone(self.world, model)  # as robot.onboard's sim: alone, turned to the view
            else:
                self.world = SimWorld(opts.object, opts.instances, opts.seed, opts.distractors, clutter=opts.clutter,
                                      robot_model=opts.robot_model)
                self.start_q = self.world.observation_joints(float(model.size[2]))[0]
                self.world.backend.reset_arm(self.start_q)  # as the sim pick: the episode starts at the observation
        self.state = ControllerState(t0=time.monotonic(), remote_control=not self.faults.remote_control_off)
        fw = opts.firmware
        self.period = 1.0 / (500.0 if fw.e_series else 125.0)
        self.tick_s = max(TICK_S, self.period)
        self.arm = SimArm(self.world, self.state, self.tick_s)
        self.arm.step_time = self.period
        self.program: Program | None = None
        self._pending: str | None = None
        self._lock = threading.Lock()
        self._timed: list[tuple[float, str]] = []
        self._in_loop: queue.Queue = queue.Queue()  # (fn, Future): work that must run on the loop's GL thread
        self._protective_since: float | None = None
        self._report_at: float | None = None  # wall time at which a settled move reports finished
        self.servers: list = []
        self.files: dict[str, str | None] = {}
        self.files.update(write_camera_files(self.world, opts.out))
        self.files["card"] = card
        try:
            self.camera = MJPEGServer(0, opts.host, title=f"virtual UR {opts.robot_model} wrist camera",
                                      quality=opts.jpeg_quality, full_chroma=True)
            self.servers.append(self.camera)
            self.dashboard = DashboardServer(opts.host, self.state, fw.polyscope, SERIAL, opts.robot_model,
                                             fw.e_series, lambda: self._protective_since, opts.unlock_delay_s,
                                             self._unlocked, self._stop_program)
            self.servers.append(self.dashboard)
            self.rtde = RTDEServer(opts.host, self.state, fw.version, self.faults.reserved_inputs)
            self.servers.append(self.rtde)
            self.script = ScriptServer(opts.host, self._program_received)
            self.servers.append(self.script)
            self.control = ControlServer(opts.host, self._control, opts.control_port)
            self.servers.append(self.control)
        except BaseException:
            self.close()
            raise
        self._frame = None
        self._render()

    # -- ready line ----------------------------------------------------------------------------------------------
    def ready_info(self) -> dict:
        """What a client needs: address, ports, camera URL, the files written, the scene's workspace."""
        from robot.tasks.pick import SIM_TALLEST_M

        lay = self.world.layout
        ws = [*lay.workspace_x, *lay.workspace_y, lay.table_z, SIM_TALLEST_M]
        return {"ready": True, "host": self.opts.host,
                "ports": {"dashboard": self.dashboard.listener.port, "rtde": self.rtde.listener.port,
                          "script": self.script.listener.port, "control": self.control.port},
                "camera_url": f"http://{self.opts.host}:{self.camera.port}/stream.mjpg", **self.files,
                "robot_model": self.opts.robot_model, "board": self.opts.board, "firmware": ".".join(map(str, self.opts.firmware.version)),
                "rate_hz": round(1.0 / self.period), "object": None if self.opts.board else self.opts.object,
                "instances": 0 if self.opts.board else 1 if self.opts.onboard else self.opts.instances,
                "onboard": self.opts.onboard,
                "seed": self.opts.seed, "workspace": ",".join(f"{v:.4f}" for v in ws),
                "faults": {"at_move": self.faults.at_move, "script_never_starts": self.faults.script_never_starts,
                           "fieldbus_registers": self.faults.fieldbus,
                           "remote_control_off": self.faults.remote_control_off}}

    # -- callbacks from the server threads -----------------------------------------------------------------------
    def _program_received(self, text: str) -> None:
        with self._lock:
            self._pending = text

    def _unlocked(self) -> None:
        self._protective_since = None

    def _stop_program(self) -> None:
        if self.program is not None:
            self.program.stop_program()

    def _control(self, cmd: str) -> dict:
        s = self.state
        if cmd == "state":
            with s.lock:
                return {"robot_mode": s.robot_mode, "safety_mode": s.safety_mode, "runtime_state": s.runtime_state,
                        "q": [float(v) for v in s.q], "digital_out": s.digital_out, "moving": self.arm.moving,
                        "time": self.arm.time, "input_int": s.input_int[:3], "output_int": s.output_int[:3],
                        "output_double_0": s.output_double[0], "motions": self.faults.moves,
                        "program": None if self.program is None else {"running": self.program.running,
                                                                      "executing": self.program.executing}}
        if cmd == "truth":
            with s.lock:
                w = self.world
                poses = w.backend.gt_instance_poses()
                out = {"time": self.arm.time, "held": sorted(int(i) for i in w.backend.held_instances()),
                       "instances": [{"T_base": np.round(T, 6).tolist(), "is_target": bool(inst.is_target)}
                                     for T, inst in zip(poses, w.scene.instances)]}
                if getattr(w, "T_base_board", None) is not None:
                    out["board"] = {"spec": w.spec, "T_base": np.round(w.T_base_board, 6).tolist()}
                return out
        if cmd == "clicks":
            if self.opts.board:
                return {"error": "no object on the table (--board)"}
            return self._on_loop(self._clicks)
        if cmd in ("protective-stop", "estop"):
            with self._lock:
                self._timed.append((0.0, cmd))
            return {"ok": True}
        if cmd == "release-estop":
            with s.lock:
                if s.safety_mode == SAFETY_ESTOP:
                    s.safety_mode = SAFETY_NORMAL
                s.refresh()
            return {"ok": True}
        if cmd == "drop-sockets":
            return {"ok": True, "dropped": self._drop()}
        for name in ("fieldbus", "remote-control", "script-never-starts"):
            if cmd in (f"{name} on", f"{name} off"):
                on = cmd.endswith(" on")
                if name == "fieldbus":
                    self.faults.fieldbus = on
                elif name == "script-never-starts":
                    self.faults.script_never_starts = on
                else:
                    with s.lock:
                        s.remote_control = on
                    self.faults.remote_control_off = not on
                return {"ok": True}
        return {"ok": False, "error": f"unknown command '{cmd}'"}

    def _drop(self) -> int:
        return self.rtde.listener.drop_all()  # the RTDE link (dashboard and script sockets stay)

    def _on_move(self, name: str) -> None:
        for fault in self.faults.on_move():
            self._timed.append((self.arm.time + self.faults.delay_s, fault))

    # -- the control loop ----------------------------------------------------------------------------------------
    def _start_pending(self) -> None:
        with self._lock:
            text, self._pending = self._pending, None
        if text is None:
            return
        s = self.state
        if self.faults.script_never_starts or not s.remote_control:
            log.warning("control script received but not started (%s)",
                        "fault script-never-starts" if s.remote_control else "remote control is off")
            return
        if not s.movable():
            log.warning("control script received but the robot is not running (robot mode %d, safety mode %d)",
                        s.robot_mode, s.safety_mode)
            return
        try:
            script = parse_control_script(text)
        except ScriptError as e:
            log.error("control script refused: %s", e)
            return
        if self.program is not None:
            self.program.stop_program()
        self.program = Program(script, s, self.arm, on_move=self._on_move)
        self.program.start()

    def _fire(self) -> None:
        s = self.state
        with self._lock:
            due = [f for f in self._timed if f[0] <= self.arm.time]
            self._timed = [f for f in self._timed if f[0] > self.arm.time]
        for _, fault in due:
            if fault == "drop-socket":
                log.warning("fault: dropping every client connection")
                self._drop()
                continue
            with s.lock:
                if fault == "protective-stop":
                    s.safety_mode = SAFETY_PROTECTIVE
                    self._protective_since = time.monotonic()
                else:
                    s.safety_mode = SAFETY_ESTOP
                    s.robot_mode = ROBOT_POWER_OFF
                self.arm.stop()
                if self.program is not None:
                    self.program.stop_program()
                s.runtime_state = RUNTIME_STOPPED
            log.warning("fault: %s", fault)

    def _render(self) -> None:
        self._frame = self.arm.render()
        self._last_render = self._last_publish = time.monotonic()
        self.camera.publish(self._frame)

    def _run_in_loop(self) -> None:
        while not self._in_loop.empty():
            fn, fut = self._in_loop.get_nowait()
            try:
                fut.set_result(fn())
            except Exception as e:  # answered to the caller, the loop goes on
                fut.set_exception(e)

    def _on_loop(self, fn, timeout_s: float = 10.0):
        """Run `fn` on the control loop's thread (which owns the renderer's GL context) and return its result."""
        fut: Future = Future()
        self._in_loop.put((fn, fut))
        return fut.result(timeout=timeout_s)

    def _clicks(self) -> dict:
        """The stand-in user's clicks on the wrist camera's current view: the keypoints on their own visible
        surface (robot.onboard's sim rule), as a support.json holds them."""
        from robot.tasks.onboard_setups import clickable_keypoints
        from robot.tasks.sim_setup import object_model

        uv, ok, _ = clickable_keypoints(self.world)
        names = list(object_model(self.opts.object).keypoint_names)
        return {"names": [n for n, v in zip(names, ok) if v], "keypoints": np.round(uv[ok], 2).tolist()}

    def tick(self) -> None:
        """One control period: start an uploaded script, fire due faults, step the arm, run the script's loop, and
        keep the camera stream fresh."""
        self._start_pending()
        self._run_in_loop()
        self._fire()
        settled = self.arm.cycle()
        now = time.monotonic()
        if settled:
            self._render()  # the frame of the arrived arm goes out before the move reports finished
            self._report_at = time.monotonic() + SETTLED_FRAME_LEAD_S  # wall time, not ticks: a loop catching up
            # must not shorten it
        elif self.arm.moving:
            pass  # no frame while moving: a reader must never get a frame of where the arm was
        elif now - self._last_render > IDLE_FRAME_S:
            self._render()
        elif now - self._last_publish > REPUBLISH_S:
            self._last_publish = now
            self.camera.republish()
        report = False
        if self._report_at is not None and now >= self._report_at:
            self._report_at = None
            report = True
        if self.program is not None:
            self.program.cycle(report)
        self.state.refresh()

    def run(self, stop) -> None:
        """Step in real time until `stop.is_set()` (simulated time follows the wall clock; after a stall it catches up,
        at most 0.5 s)."""
        next_t = time.monotonic()
        while not stop.is_set():
            self.tick()
            next_t += self.tick_s
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5:
                next_t = time.monotonic()

    def close(self) -> None:
        """Stop every server and free the renderer."""
        for srv in reversed(self.servers):
            try:
                srv.close()
            except Exception as e:  # keep closing the others
                log.warning("while closing: %s", e)
        self.servers = []
        self.world.backend.close()


def ready_line(info: dict) -> str:
    """The one JSON line printed once every port listens."""
    return json.dumps(info, sort_keys=True)
