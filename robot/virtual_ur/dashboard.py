"""The Dashboard Server (port 29999): one text command per line, one reply line, in the controller's formats.

Replies follow UR's Dashboard Server manual (e-Series 5.x / CB3 3.x); CB3 does not know `is in remote control` or
`get robot model` ("could not understand"), as a real CB3 does not.
"""
from __future__ import annotations

import socket
import time
from collections.abc import Callable

from .state import (ROBOT_IDLE, ROBOT_MODES, ROBOT_POWER_OFF, ROBOT_RUNNING, RUNTIME_PLAYING, RUNTIME_STOPPED,
                    SAFETY_MODES, SAFETY_NORMAL, SAFETY_PROTECTIVE, ControllerState)
from .tcp import Listener

PORT = 29999
WELCOME = "Connected: Universal Robots Dashboard Server"
MAX_LINE = 4096


class DashboardServer:
    """Answer dashboard commands from `state`. `on_unlock()` runs after a protective stop is unlocked."""

    def __init__(self, host: str, state: ControllerState, polyscope: str, serial: str, model: str, e_series: bool,
                 protective_since: Callable[[], float | None], unlock_delay_s: float,
                 on_unlock: Callable[[], None], on_stop_program: Callable[[], None], port: int = PORT) -> None:
        self.state = state
        self.polyscope, self.serial, self.model, self.e_series = polyscope, serial, model, e_series
        self._protective_since = protective_since
        self.unlock_delay_s = unlock_delay_s
        self._on_unlock = on_unlock
        self._on_stop_program = on_stop_program
        self.listener = Listener(host, port, self._serve, "dashboard server")

    def _serve(self, conn: socket.socket, peer: tuple) -> None:
        conn.sendall((WELCOME + "\n").encode())
        f = conn.makefile("rb")
        while True:
            line = f.readline(MAX_LINE)
            if not line:
                return
            cmd = line.decode("utf-8", "replace").strip()
            if not cmd:
                continue
            reply = self.answer(cmd)
            conn.sendall((reply + "\n").encode())
            if cmd == "quit":
                return

    def answer(self, cmd: str) -> str:
        """The reply line to one command. What it changed is in the RTDE stream before the reply goes out, as on a
        controller (the stream would otherwise wait for the control loop's next period, late when a render stalls
        it)."""
        reply = self._answer(cmd)
        self.state.refresh()
        return reply

    def _answer(self, cmd: str) -> str:
        s = self.state
        low = cmd.lower()
        with s.lock:
            if cmd == "PolyscopeVersion":
                return self.polyscope
            if low == "robotmode":
                return f"Robotmode: {ROBOT_MODES.get(s.robot_mode, 'UNKNOWN')}"
            if low == "safetystatus":
                return f"Safetystatus: {SAFETY_MODES.get(s.safety_mode, 'UNKNOWN')}"
            if low == "safetymode":
                return f"Safetymode: {SAFETY_MODES.get(s.safety_mode, 'UNKNOWN')}"
            if low == "is in remote control" and self.e_series:
                return "true" if s.remote_control else "false"
            if low == "get serial number" and self.e_series:
                return self.serial
            if low == "get robot model" and self.e_series:
                return self.model.upper().rstrip("E")
            if low == "power on":
                if s.safety_mode != SAFETY_NORMAL:
                    return "Failed to execute: power on"
                if s.robot_mode == ROBOT_POWER_OFF:
                    s.robot_mode = ROBOT_IDLE
                return "Powering on"
            if low == "power off":
                s.robot_mode = ROBOT_POWER_OFF
                s.runtime_state = RUNTIME_STOPPED
                return "Powering off"
            if low == "brake release":
                if s.robot_mode in (ROBOT_IDLE, 4) and s.safety_mode == SAFETY_NORMAL:
                    s.robot_mode = ROBOT_RUNNING
                return "Brake releasing"
            if low == "unlock protective stop":
                if s.safety_mode != SAFETY_PROTECTIVE:
                    return "Protective stop releasing"
                since = self._protective_since()
                if since is not None and time.monotonic() - since < self.unlock_delay_s:
                    return ("Cannot unlock protective stop until 5s after occurrence. Always inspect cause of "
                            "protective stop before unlocking")
                s.safety_mode = SAFETY_NORMAL
                self._on_unlock()
                return "Protective stop releasing"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "close popup":
                return "closing popup"
            if low.startswith("popup "):
                return "showing popup"
            if low == "restart safety":
                s.safety_mode = SAFETY_NORMAL
                s.robot_mode = ROBOT_POWER_OFF
                return "Restarting safety"
            if low == "play":
                if s.runtime_state == RUNTIME_PLAYING or not s.movable():
                    return "Failed to execute: play"
                return "Failed to execute: play"  # no program loaded: the control script comes over port 30003
            if low == "stop":
                if s.runtime_state == RUNTIME_PLAYING:
                    self._on_stop_program()
                return "Stopped"
            if low == "pause":
                return "Failed to execute: pause" if s.runtime_state != RUNTIME_PLAYING else "Pausing program"
            if low == "programstate":
                name = s.program_name
                return f"{'PLAYING' if s.runtime_state == RUNTIME_PLAYING else 'STOPPED'} {name}"
            if low == "running":
                return f"Program running: {'true' if s.runtime_state == RUNTIME_PLAYING else 'false'}"
            if low == "get loaded program":
                return "No program loaded"
            if low == "isprogramsaved":
                return "true <unnamed>"
            if low == "get operational mode" and self.e_series:
                return "NONE"
            if low == "quit":
                return "Disconnected"
            if low.startswith("load "):
                return f"File not found: {cmd[5:].strip()}"
        return f"could not understand: '{cmd}'"

    def close(self) -> None:
        """Stop serving."""
        self.listener.close()
