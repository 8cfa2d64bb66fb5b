"""The control endpoint (loopback, tests and benches only): one command per line, one JSON line back.

Commands: `state`, `truth` (the scene's ground truth: every instance's pose in the base frame, which is the target,
which the suction holds; with --board the board's pose), `clicks` (the stand-in user: the keypoints clickable in the
wrist camera's current view, as a support.json holds them), `protective-stop`, `estop`, `release-estop`, `drop-sockets`, `fieldbus on|off`,
`remote-control on|off`, `script-never-starts on|off`.
"""
from __future__ import annotations

import json
import socket
from collections.abc import Callable

from .tcp import Listener


class ControlServer:
    """Answer control commands with `handle(command) -> dict`."""

    def __init__(self, host: str, handle: Callable[[str], dict], port: int = 0) -> None:
        self._handle = handle
        self.listener = Listener(host, port, self._serve, "control endpoint")
        self.port = self.listener.port

    def _serve(self, conn: socket.socket, peer: tuple) -> None:
        f = conn.makefile("rb")
        while True:
            line = f.readline(4096)
            if not line:
                return
            cmd = line.decode("utf-8", "replace").strip()
            if cmd:
                conn.sendall((json.dumps(self._handle(cmd)) + "\n").encode())

    def close(self) -> None:
        """Stop serving."""
        self.listener.close()


def send(host: str, port: int, command: str, timeout: float = 10.0) -> dict:
    """One command to a running controller's control endpoint; its JSON reply."""
    with socket.create_connection((host, port), timeout=timeout) as s:
        s.sendall((command + "\n").encode())
        return json.loads(s.makefile("rb").readline().decode())
