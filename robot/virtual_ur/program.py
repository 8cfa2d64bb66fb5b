"""The running control script: ur_rtde's command protocol over the RTDE registers, carried out on the arm.

Each control period `cycle()` does what the script's main loop does once per `sync()`: read the command register;
a realtime command is processed and `signal_ready` written; command 0 clears the executing flag and signals ready;
any other command is processed once and signals done. movej/movel with async=1 run as the script's move thread and
report through the async progress word; with async=0 the command is done when the move has settled.
"""
from __future__ import annotations

import logging
from collections.abc import Callable

from robot.errors import RobotError
from .sim_arm import SimArm
from .state import RUNTIME_PLAYING, RUNTIME_STOPPED, ControllerState
from .urscript import ControlScript, progress_word

log = logging.getLogger(__name__)


class Program:
    """One uploaded control script running on `arm`; `on_move(name)` is told of every motion command (faults)."""

    def __init__(self, script: ControlScript, state: ControllerState, arm: SimArm,
                 on_move: Callable[[str], None] | None = None) -> None:
        self.script, self.state, self.arm = script, state, arm
        self.ids = script.by_id()
        self.on_move = on_move
        self.executing = False
        self.pending_done = False  # a synchronous move runs: done is signalled when it settles
        self.async_running = False
        self.wr_count = self.op_id = 0
        self.running = True
        self._write_int(*script.ready)
        self._progress(-1)

    # -- registers (the script's read_/write_ helpers add the offsets) ------------------------------------------
    def _in_int(self, r: int) -> int:
        return int(self.state.input_int[r + self.script.int_offset])

    def _in_float(self, r: int) -> float:
        return float(self.state.input_double[r + self.script.float_offset])

    def _write_int(self, r: int, v: int) -> None:
        self.state.output_int[r + self.script.int_offset] = int(v)

    def _write_float(self, r: int, v: float) -> None:
        self.state.output_double[r + self.script.float_offset] = float(v)

    def _args(self, name: str) -> list:
        out: list = []
        for kind, r in self.script.commands[name].args:
            if kind in "qp":
                out.append([self._in_float(r + k) for k in range(6)])
            elif kind == "f":
                out.append(self._in_float(r))
            else:
                out.append(self._in_int(r))
        return out

    def _progress(self, value: int) -> None:
        """write_async_progress_register: count the write, a new op id on 0 (started), finished below 0."""
        self.wr_count = 0 if self.wr_count >= 127 else self.wr_count + 1
        if value == 0:
            self.op_id = 0 if self.op_id >= 127 else self.op_id + 1
        self._write_int(self.script.progress_register, progress_word(self.wr_count, self.op_id, value))

    # -- the main loop ---------------------------------------------------------------------------------------------
    def cycle(self, settled: bool) -> None:
        """One pass of the script's main loop, after the arm's period (`settled`: a motion ended in it)."""
        if not self.running:
            return
        with self.state.lock:
            if settled:
                if self.async_running:
                    self.async_running = False
                    self._progress(-1)
                if self.pending_done:
                    self.pending_done = False
                    self._write_int(*self.script.done)
            if self.pending_done:
                return
            cmd = self._in_int(self.script.cmd_register)
            if cmd in self.script.realtime_ids:
                self._process(cmd)
                self._write_int(*self.script.ready)
            elif cmd == 0:
                self.executing = False
                self._write_int(*self.script.ready)
            elif not self.executing:
                self.executing = True
                if self._process(cmd) and not self.pending_done and self.running:
                    self._write_int(*self.script.done)

    def _process(self, cmd: int) -> bool:
        """process_cmd: carry out one command; False when the script ended. A command the arm cannot carry out
        stops the script, as a runtime error stops a real program."""
        c = self.ids.get(cmd)
        name = c.name if c is not None else None
        try:
            return self._do(name, cmd)
        except (RobotError, ValueError, IndexError) as e:
            log.warning("control script stopped by command %d (%s): %s", cmd, name, e)
            self.stop_program()
            return False

    def _move(self, kind: str, start: Callable[[], None], asynchronous: int) -> None:
        """A motion command as the script runs one: told to on_move, nothing while the arm may not move, a running
        async move stopped first, then started; async=1 reports through the progress word, else done on settling."""
        if self.on_move is not None:
            self.on_move(kind)
        if not self.state.movable():
            return
        if self.async_running:  # stop_async_move
            self.async_running = False
            self._progress(-1)
        start()
        if asynchronous == 1:
            self.async_running = True
            self._progress(0)
        else:
            self.pending_done = True

    def _do(self, name: str | None, cmd: int) -> bool:
        a = self.arm
        if name in ("movej", "movel"):
            target, speed, accel, asynchronous = self._args(name)
            self._move(name, lambda: (a.movej if name == "movej" else a.movel)(target, speed, accel), asynchronous)
        elif name == "move_path":
            asynchronous = self._args(name)[0]
            moves = self.script.move_path
            if not moves or any(m.kind != "movej" for m in moves):
                raise ValueError("move_path: the injected path is empty or holds movel moves (only movej paths are "
                                 "carried out)")
            self._move("movej", lambda: a.movej_path([m.target for m in moves], min(m.v for m in moves),
                                                     min(m.a for m in moves)), asynchronous)
        elif name == "servoj":
            q = self._args(name)[0]
            if self.state.movable():
                a.servoj(q)
        elif name in ("servo_stop", "speed_stop"):
            a.stop()
        elif name in ("stopj", "stopl"):
            a.stop()
            if self.async_running:
                self.async_running = False
                self._progress(-1)
        elif name == "set_tcp":
            a.set_tcp(self._args(name)[0])
        elif name == "set_payload":
            self.state.payload = float(self._args(name)[0])
        elif name == "tool_contact":
            for kind, r in self.script.commands[name].results[:1]:
                self._write_int(r, a.contact_cycles)
        elif name == "get_steptime":  # the CB3 variant of the script writes nothing (CB3 has no get_steptime())
            for kind, r in self.script.commands[name].results[:1]:
                self._write_float(r, a.step_time)
        elif name == "joint_history":
            steps = self._args(name)[0]
            q = a.joint_history(steps)
            for k in range(6):
                self._write_float(k, float(q[k]))
        elif name == "protective_stop":
            from .state import SAFETY_PROTECTIVE

            self.state.safety_mode = SAFETY_PROTECTIVE
            a.stop()
            self.stop_program()
        elif name == "stop_script":
            a.stop()
            self.stop_program()
            return False
        else:  # done would tell the client it happened: stop instead, as a runtime error stops a real program
            raise ValueError(f"command {cmd} is not carried out by the virtual controller")
        return True

    def stop_program(self) -> None:
        """The script ends (stop, a fault, or a runtime error): runtime state STOPPED, the arm holds."""
        with self.state.lock:
            self.running = False
            self.arm.stop()
            self.arm.set_tcp([0.0] * 6)  # the program's set_tcp ends with it: the installation's TCP (tool0) again
            self.state.runtime_state = RUNTIME_STOPPED

    def start(self) -> None:
        """Report the program as playing."""
        with self.state.lock:
            self.state.runtime_state = RUNTIME_PLAYING
            self.state.program_name = "<unnamed>"

