"""The MuJoCo arm behind the virtual controller: URScript motions (movej, movel, servoj, stops) carried out on the sim
backend's scene, one control period at a time, with the suction on a digital output and a vacuum sensor input.

Motions are the sim backend's own trajectories (robot.trajectory.joint_move for movej, SimBackend._linear for
movel), streamed to the position actuators and settled the same way, so a move through the virtual controller lands
where the sim backend's move lands. Contact (tool_contact) is the sim backend's measure: the flange falling more than
`contact_lag_m` behind the streamed motion.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.backends.rtde import pose_to_ur, ur_to_pose
from robot.errors import RobotError
from robot.motion.trajectory import JointTrajectory, guard_lag_m
from .state import ControllerState

CONTACT_LAG_M = 0.006  # robot.pbvs.PBVSConfig.stop_lag_m: what the sim backend's guarded descent stops on (at up to
# 8 cm/s; faster lines lag more in free motion, and the threshold grows with them: robot.motion.trajectory.guard_lag_m)


@dataclass
class Motion:
    """A running movej/movel: its trajectory sampled at every physics step (as SimBackend._run streams it), the
    next step, and when it started settling."""

    kind: str
    traj: JointTrajectory
    samples: np.ndarray
    step: int = 0
    settle_until: float | None = None


#: ARRIVAL: a move arrives where the sim backend's settle ends (within its settle_tol of the target), is put on its
#: target at rest there as the sim backend's is (SimBackend.arrive: with nothing touching the robot), and stands still,
#: as a real UR's does at the end of its trajectory: the frame rendered then and the pose a client reads later are of
#: one arm pose, the pose the sim backend looks from. (Left to its servos, the sim's arm creeps on from there at
#: 30 mrad/s: 0.8 mm and 0.12 deg at the tool over 0.5 s; a frame rendered once it fell under 5 mrad/s still differed
#: from the pose read 0.25 s later by 0.17 mm / 0.025 deg.)


class SimArm:
    """Carry out motions on a SimWorld's backend; `cycle()` advances one control period of simulated time."""

    def __init__(self, world, state: ControllerState, period: float, suction_bit: int = 0, vacuum_bit: int = 0,
                 settle_s: float = 1.0) -> None:
        self.world, self.b, self.state = world, world.backend, state
        self.period = float(period)  # one cycle(): physics steps of the scene's dt
        self.step_time = self.period  # what get_steptime reports (the controller's RTDE period)
        self.n_sub = max(1, int(round(self.period / self.b.dt)))
        self.suction_bit, self.vacuum_bit = suction_bit, vacuum_bit
        self.settle_s = settle_s
        self.T_tool0_tcp = np.eye(4)
        self.motion: Motion | None = None
        self.q_cmd = self.b.joint_positions()
        self.contact_cycles = 0  # control periods since the flange first lagged (0: no contact)
        self.contact_lag_m = CONTACT_LAG_M  # the running movel's (its speed's) contact lag
        self._suction = False
        self.history: list[np.ndarray] = []
        self.publish()

    @property
    def time(self) -> float:
        """Simulated seconds."""
        return self.b.time()

    @property
    def moving(self) -> bool:
        """Whether a movej/movel is running (streaming or settling)."""
        return self.motion is not None

    # -- commands ------------------------------------------------------------------------------------------------
    def movej(self, q, speed: float, accel: float) -> None:
        """Start a joint move (the sim backend's trapezoid, speed capped at the slowest joint's limit)."""
        self._start("movej", self.b._joint_path([q], speed, accel, chained=False))

    def movej_path(self, qs: list, speed: float, accel: float) -> None:
        """Start a joint move through the waypoints without a stop at them (ur_rtde's moveJ(path)): the sim
        backend's move_joints_path profile."""
        self._start("movej", self.b._joint_path(qs, speed, accel))

    def movel(self, pose, speed: float, accel: float) -> None:
        """Start a straight move of the TCP to `pose` ([x, y, z, rx, ry, rz], base frame)."""
        T_tool0 = ur_to_pose(pose) @ np.linalg.inv(self.T_tool0_tcp)
        self._start("movel", self.b._linear(T_tool0, float(speed), float(accel)))
        self.contact_lag_m = guard_lag_m(float(speed), CONTACT_LAG_M)

    def _start(self, kind: str, traj: JointTrajectory) -> None:
        n = int(np.ceil(traj.duration / self.b.dt))
        self.motion = Motion(kind, traj, traj.sample(np.arange(1, n + 1) * self.b.dt).reshape(n, 6))
        self.contact_cycles = 0

    def servoj(self, q) -> None:
        """Hold `q` as the actuator target (servoj's set point)."""
        q = np.asarray(q, float).ravel()
        if not self.b.kin.within_limits(q):
            raise RobotError(f"servoj target {np.round(q, 3).tolist()} is outside the joint limits")
        self.motion = None
        self.q_cmd = q

    def stop(self) -> None:
        """stopj/stopl/servo_stop: end any motion and hold the measured joints."""
        self.motion = None
        self.q_cmd = self.b.joint_positions()
        self.contact_cycles = 0

    def set_tcp(self, pose) -> None:
        """The TCP offset from tool0 (set_tcp)."""
        self.T_tool0_tcp = ur_to_pose(pose)
        self.publish()  # the reported TCP pose follows at once, as the controller's does

    def joint_history(self, steps: int) -> np.ndarray:
        """The measured joints `steps` control periods ago (get_actual_joint_positions_history)."""
        if not self.history:
            return self.b.joint_positions()
        return self.history[-1 - min(max(0, int(steps)), len(self.history) - 1)]

    # -- the control period ---------------------------------------------------------------------------------------
    def cycle(self) -> bool:
        """One control period: suction from the digital output, the motion's set points streamed to the actuators,
        contact tracking, then the state published. True when a motion settled in this period."""
        with self.state.lock:
            suction = bool(self.state.digital_out >> self.suction_bit & 1)
        if suction != self._suction:
            self._suction = suction
            self.b.scene.set_suction(suction)
        settled = False
        m = self.motion
        for _ in range(self.n_sub):
            if m is not None and m.settle_until is None:
                if m.step < len(m.samples):
                    self.q_cmd = m.samples[m.step]
                    m.step += 1
                if m.step >= len(m.samples):
                    self.q_cmd = m.traj.q[-1]
                    m.settle_until = self.time + self.settle_s
            if m is not None and m.settle_until is not None and not settled and (
                    np.abs(self.b.joint_positions() - m.traj.q[-1]).max() <= self.b.settle_tol
                    or self.time >= m.settle_until):
                self.b.arrive(m.traj.q[-1])  # the sim backend's arrival: on the target at rest when free (ARRIVAL)
                self.q_cmd = self.b.joint_positions()
                self.b.data.qvel[self.b.scene._arm_dadr] = 0.0
                settled = True
            self.b._step(self.q_cmd)
        if m is not None:
            if settled:
                self.motion = None
            elif m.settle_until is None and m.kind == "movel":
                q = self.b.joint_positions()
                lag = np.linalg.norm(self.b.kin.fk(q, "tool0")[:3, 3] - self.b.kin.fk(self.q_cmd, "tool0")[:3, 3])
                self.contact_cycles = self.contact_cycles + 1 if lag > self.contact_lag_m else 0
        self.publish()
        return settled

    def publish(self) -> None:
        """Write the arm's state into the controller state (joints, TCP pose and speed, vacuum input)."""
        b = self.b
        q = b.joint_positions()
        qd = np.asarray(b.data.qvel[b.scene._arm_dadr], float).copy()
        T_tcp = b.tcp_pose() @ self.T_tool0_tcp
        self.history.append(q)
        if len(self.history) > 1000:
            del self.history[:-500]
        self._n_pub = getattr(self, "_n_pub", 0) + 1
        if self._n_pub % 5 == 0 or not self._suction:  # the pad's contacts: every 5th period while sucking
            self._vacuum = self._suction and bool(b.held_instances())
        vacuum = self._vacuum
        with self.state.lock:
            s = self.state
            prev = np.asarray(s.tcp_pose[:3])
            s.q, s.qd, s.target_q = q, qd, np.asarray(self.q_cmd, float).copy()
            s.tcp_pose = pose_to_ur(T_tcp)
            s.tcp_speed = list((T_tcp[:3, 3] - prev) / self.period) + [0.0, 0.0, 0.0]
            s.digital_in = (s.digital_in & ~(1 << self.vacuum_bit)) | (int(vacuum) << self.vacuum_bit)

    def render(self) -> np.ndarray:
        """The wrist camera's image now (RGB)."""
        return self.b.camera_frame()
