"""The controller's shared state: modes, status bits, registers and I/O, guarded by one lock.

Codes are UR's (RTDE guide / Dashboard Server manual): robot_mode 3 POWER_OFF, 5 IDLE, 7 RUNNING; safety_mode 1 NORMAL,
3 PROTECTIVE_STOP, 7 ROBOT_EMERGENCY_STOP; runtime_state 1 STOPPED, 2 PLAYING; safety_status_bits bit 0 normal,
2 protective stopped, 6 robot emergency stopped, 7 emergency stopped; robot_status_bits bit 0 power on, 1 program
running.
"""
from __future__ import annotations

import threading
from collections import ChainMap
from dataclasses import dataclass, field

import numpy as np

from .rtde_protocol import OUTPUTS

ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF", 4: "POWER_ON",
               5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2
SAFETY_NORMAL, SAFETY_PROTECTIVE, SAFETY_ESTOP = 1, 3, 7
ROBOT_POWER_OFF, ROBOT_IDLE, ROBOT_RUNNING = 3, 5, 7


def _default(t: str) -> object:
    if t.startswith("VECTOR"):
        n = 3 if t == "VECTOR3D" else 6
        return [0.0 if t.endswith("D") else 0] * n
    return 0.0 if t == "DOUBLE" else (False if t == "BOOL" else 0)


_DEFAULTS = {n: _default(t) for n, t in OUTPUTS.items()}


@dataclass
class ControllerState:
    """Everything the servers read and the arm writes; take `lock` for multi-field reads or writes."""

    robot_mode: int = ROBOT_RUNNING
    safety_mode: int = SAFETY_NORMAL
    runtime_state: int = RUNTIME_STOPPED
    remote_control: bool = True
    program_name: str = "<unnamed>"
    input_int: list[int] = field(default_factory=lambda: [0] * 48)
    input_double: list[float] = field(default_factory=lambda: [0.0] * 48)
    output_int: list[int] = field(default_factory=lambda: [0] * 48)
    output_double: list[float] = field(default_factory=lambda: [0.0] * 48)
    digital_out: int = 0  # bits 0-7 standard, 8-15 configurable, 16-17 tool
    digital_in: int = 0
    speed_slider: float = 1.0
    q: np.ndarray = field(default_factory=lambda: np.zeros(6))
    qd: np.ndarray = field(default_factory=lambda: np.zeros(6))
    target_q: np.ndarray = field(default_factory=lambda: np.zeros(6))
    tcp_pose: list[float] = field(default_factory=lambda: [0.0] * 6)  # [x, y, z, rx, ry, rz] of the TCP
    tcp_speed: list[float] = field(default_factory=lambda: [0.0] * 6)
    payload: float = 0.0
    t0: float = 0.0
    lock: threading.RLock = field(default_factory=threading.RLock, repr=False)

    def safety_status_bits(self) -> int:
        """safety_status_bits from safety_mode."""
        m = self.safety_mode
        bits = 0
        if m == SAFETY_NORMAL:
            bits |= 1
        if m == 2:
            bits |= 2
        if m == SAFETY_PROTECTIVE:
            bits |= 1 << 2 | 1 << 10
        if m == 5:
            bits |= 1 << 4 | 1 << 10
        if m == 6:
            bits |= 1 << 5 | 1 << 7 | 1 << 10
        if m == SAFETY_ESTOP:
            bits |= 1 << 6 | 1 << 7 | 1 << 10
        return bits

    def robot_status_bits(self) -> int:
        """robot_status_bits: bit 0 power on, bit 1 program running."""
        on = self.robot_mode in (4, 5, 6, 7)
        return int(on) | (int(self.runtime_state == RUNTIME_PLAYING) << 1)

    def movable(self) -> bool:
        """Whether the arm may move: running, normal safety mode, script playing."""
        return self.robot_mode == ROBOT_RUNNING and self.safety_mode in (1, 2)

    def output_values(self, now: float) -> dict[str, object]:
        """The current value of every output variable a recipe may name (see rtde_protocol.OUTPUTS)."""
        with self.lock:
            v = dict(_DEFAULTS)
            v.update({
                "timestamp": now - self.t0, "actual_q": list(self.q), "actual_qd": list(self.qd),
                "target_q": list(self.target_q), "target_qd": list(self.qd), "target_qdd": [0.0] * 6,
                "actual_TCP_pose": list(self.tcp_pose), "target_TCP_pose": list(self.tcp_pose),
                "actual_TCP_speed": list(self.tcp_speed), "target_TCP_speed": list(self.tcp_speed),
                "robot_mode": self.robot_mode, "safety_mode": self.safety_mode, "safety_status": self.safety_mode,
                "runtime_state": self.runtime_state, "robot_status_bits": self.robot_status_bits(),
                "safety_status_bits": self.safety_status_bits(), "actual_digital_output_bits": self.digital_out,
                "actual_digital_input_bits": self.digital_in, "speed_scaling": 1.0,
                "target_speed_fraction": self.speed_slider, "payload": self.payload,
                "joint_mode": [253 if self.robot_mode == ROBOT_RUNNING else 255] * 6,
                "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0, "actual_robot_current": 1.0,
                "joint_temperatures": [30.0] * 6, "actual_joint_voltage": [48.0] * 6,
                "output_bit_registers0_to_31": 0, "output_bit_registers32_to_63": 0,
                "input_bit_registers0_to_31": 0, "input_bit_registers32_to_63": 0})
            for i in range(48):
                v[f"output_int_register_{i}"] = self.output_int[i]
                v[f"output_double_register_{i}"] = self.output_double[i]
                v[f"input_int_register_{i}"] = self.input_int[i]
                v[f"input_double_register_{i}"] = self.input_double[i]
        return v

    def refresh(self) -> None:
        """Take a snapshot of every output (the control loop calls this once a period, and whatever changes the state
        between periods; RTDE streams from it). Under the lock, so an older snapshot never replaces a newer one."""
        with self.lock:
            self._snapshot = self.output_values(self.t0)

    def snapshot(self, now: float) -> dict[str, object]:
        """The latest snapshot with the timestamp of `now` (taken fresh when none exists yet)."""
        snap = getattr(self, "_snapshot", None)
        if snap is None:
            return self.output_values(now)
        return ChainMap({"timestamp": now - self.t0}, snap)

    def apply_inputs(self, values: dict[str, object]) -> None:
        """Take a client's input data package: registers, digital outputs (mask + value), speed slider."""
        with self.lock:
            for n, x in values.items():
                if n.startswith("input_int_register_"):
                    self.input_int[int(n.rsplit("_", 1)[1])] = int(x)
                elif n.startswith("input_double_register_"):
                    self.input_double[int(n.rsplit("_", 1)[1])] = float(x)
                elif n == "speed_slider_fraction" and values.get("speed_slider_mask"):
                    self.speed_slider = float(x)
            for kind, shift in (("standard", 0), ("configurable", 8), ("tool", 16)):
                mask = int(values.get(f"{kind}_digital_output_mask", 0) or 0)
                if mask:
                    val = int(values.get(f"{kind}_digital_output", 0) or 0)
                    self.digital_out = (self.digital_out & ~(mask << shift)) | ((val & mask) << shift)
