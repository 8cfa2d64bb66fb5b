"""MuJoCo backend: a `sim_scenes` scene stepped in simulated time behind the `RobotBackend` interface.

Motions are streamed to the position actuators at the physics rate from limit-respecting trajectories; the suction
pad grasps by MuJoCo adhesion contact. Ground-truth poses are exposed for tests and metrics only.
"""
from __future__ import annotations

from typing import Callable

import mujoco
import numpy as np

from robot.backends.base import CameraInfo, GuardedLine, RobotBackend
from robot.errors import RobotError
from robot.motion.controller import Controller, pose_error
from robot.motion.kinematics import URKinematics
from robot.motion.trajectory import (JointTrajectory, OverlappedTrajectory, blend_start, joint_move, joint_path,
                                     lead_start)

FrameHook = Callable[[np.ndarray], None]


#: A move that ends pressed on something stops settling once the arm has moved slower than this (rad/s, every joint)
#: for PRESS_REST_S: a guarded press short of its target (a grasp's push into the object) is at its end.
PRESS_REST_RAD_S = 0.01
PRESS_REST_S = 0.05
#: A guarded line a joint move goes on into is watched from this long after the joint move's end: the sim's servos
#: still lag 8 mm behind a 2 rad/s, 4 rad/s^2 move as it ends (as much as the guard's stop lag at 0.15 m/s), 3.4 mm
#: 0.1 s later, when the line alone leads them.
GUARD_SETTLE_S = 0.1


class SimBackend(RobotBackend):
    """A UR arm (the scene's `robot_model`) in a `sim_scenes.scene.Scene`: physics at the scene's dt, wrist camera
    rendered offscreen."""

    def __init__(self, scene, width: int = 640, height: int = 480, camera: str = "wrist",
                 settle_tol: float = 2e-3, frame_hook: FrameHook | None = None, video_dt: float = 0.1) -> None:
        from sim_scenes.render import Renderer

        self.scene = scene
        self.model, self.data = scene.model, scene.data
        self._tool0 = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "tool0")
        if self._tool0 < 0 or not getattr(scene, "has_robot", True):
            raise RobotError("the sim scene has no robot: build it with SceneConfig(with_robot=True)")
        self.width, self.height, self.camera = int(width), int(height), camera
        #: frames through JPEG at this quality (4:4:4) as the virtual UR's camera stream sends them (None: raw), so
        #: that the two paths can be compared on the same pixels (bench.rtde_picks)
        self.jpeg_quality: int | None = None
        self.renderer = Renderer(scene, width=self.width, height=self.height)
        self.robot_model = getattr(scene, "robot_model", "ur5")
        self.kin = URKinematics(T_tool0_tcp=scene.T_tool0_tcp, T_tool0_camera=scene.T_tool0_camera,
                                model=self.robot_model)
        self.ctrl = Controller(self.kin)
        self.T_base_world = np.linalg.inv(scene.T_world_base)
        self.dt = float(self.model.opt.timestep)
        self.settle_tol = settle_tol
        self.frame_hook = frame_hook
        self.video_dt = video_dt
        self._next_frame_t = 0.0
        self._suction = False

    # --- state ---------------------------------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        """Measured arm joints from the MuJoCo state."""
        return np.asarray(self.scene.arm_qpos(), float).copy()

    def tcp_pose(self) -> np.ndarray:
        """tool0 in the base frame, from MuJoCo's body pose."""
        return self.T_base_world @ self.scene.body_pose(self._tool0)

    def time(self) -> float:
        """Simulated seconds."""
        return float(self.data.time)

    def camera_info(self) -> CameraInfo:
        """Exact renderer intrinsics, no distortion."""
        return CameraInfo(self.width, self.height, self.scene.camera_K(self.camera, self.width, self.height),
                          np.zeros(5))

    def camera_frame(self) -> np.ndarray:
        """Render the wrist camera now (through JPEG at `jpeg_quality`, 4:4:4, when set: the virtual UR's stream)."""
        rgb = self.renderer.rgb(self.camera)
        if self.jpeg_quality is None:
            return rgb
        from anyokp.mjpeg import jpeg_round_trip

        return jpeg_round_trip(rgb, self.jpeg_quality)

    # --- stepping ------------------------------------------------------------------------------------------------
    def _step(self, q_target: np.ndarray) -> None:
        self.scene.set_arm_ctrl(q_target)
        self.scene.step(1)
        if self.frame_hook is not None and self.data.time >= self._next_frame_t:
            self._next_frame_t = self.data.time + self.video_dt
            self.frame_hook(self.renderer.rgb(self.camera))

    def _check_limits(self, q: np.ndarray) -> None:
        if not self.kin.within_limits(q):
            raise RobotError(f"target joints are outside the {self.robot_model} joint limits: refusing the move")

    def _run(self, traj: JointTrajectory, settle_s: float = 1.0, stop_lag_m: float | None = None,
             guard_from_s: float = 0.0) -> bool:
        """Stream a trajectory, then settle at its end; with stop_lag_m, stop and hold where tool0 falls that far
        behind where the streamed joints put it, from guard_from_s into the trajectory on (False: stopped short)."""
        n = int(np.ceil(traj.duration / self.dt))
        t = np.arange(1, n + 1) * self.dt
        for q, ti in zip(traj.sample(t), t):
            self._step(q)
            watched = stop_lag_m is not None and ti >= guard_from_s - 1e-9
            if watched and np.linalg.norm(self.kin.fk(self.joint_positions(), "tool0")[:3, 3]
                                          - self.kin.fk(q, "tool0")[:3, 3]) > stop_lag_m:
                q_hold = self.joint_positions()
                for _ in range(int(round(0.2 / self.dt))):
                    self._step(q_hold)
                return False
        q_end = traj.q[-1]
        t_end, still = self.data.time + settle_s, 0.0
        while self.data.time < t_end and np.abs(self.joint_positions() - q_end).max() > self.settle_tol:
            self._step(q_end)
            # pressed on something and at rest (a guarded press's end): the arm would wait there for nothing
            touching = self.scene.arm_touches() and np.abs(self.scene.arm_qvel()).max() < PRESS_REST_RAD_S
            still = still + self.dt if touching else 0.0
            if still >= PRESS_REST_S:
                break
        self.arrive(q_end)
        return True

    def arrive(self, q_end: np.ndarray) -> None:
        """End a move at rest on its target, as a real UR's ends on its trajectory: within settle_tol (2 mrad) the
        sim's servos would creep on for 0.5 s (0.8 mm, 0.12 deg at the tool); with nothing touching the robot the arm
        is put on the target at rest, so that a camera pose (and the virtual controller's, robot.virtual_ur) does not
        depend on how the move got there. Held or pressing (a contact), it stays where the servos hold it."""
        if np.abs(self.joint_positions() - q_end).max() <= self.settle_tol and not self.scene.arm_touches():
            self.scene.set_arm_qpos(q_end)

    def _joint_path(self, qs: list[np.ndarray], speed: float, accel: float, chained: bool = True,
                    q0: np.ndarray | None = None) -> JointTrajectory:
        """The joint move from here through the waypoints (robot.motion.trajectory.joint_path: one trapezoidal
        profile, no stop between them; chained=False: joint_move to the one target), speed capped at the slowest
        joint's limit; RobotError for a waypoint outside the joint limits. From q0 (default: here). Shared with the
        virtual UR's arm."""
        qs = [np.asarray(q, float).ravel() for q in qs]
        for q in qs:
            self._check_limits(q)
        speed = min(float(speed), float(self.kin.velocity_limit.min()))
        q0 = self.joint_positions() if q0 is None else np.asarray(q0, float)
        return joint_path(q0, qs, speed, float(accel)) if chained else joint_move(q0, qs[0], speed, float(accel))

    def move_joints(self, q: np.ndarray, speed: float = 0.5, accel: float = 1.0) -> None:
        """Trapezoidal joint move streamed to the actuators, then settle at the target."""
        self._run(self._joint_path([q], speed, accel, chained=False))

    def move_joints_path(self, qs: list[np.ndarray], speed: float = 0.5, accel: float = 1.0,
                         blend_m: float = 0.02) -> None:
        """The waypoints as one streamed joint path (`_joint_path`), then settle at the last. The sim follows the
        polyline itself (blend_m unused)."""
        if len(qs):
            self._run(self._joint_path(list(qs), speed, accel))

    def _linear(self, T_base_tool: np.ndarray, speed: float, accel: float, q0: np.ndarray | None = None
                ) -> JointTrajectory:
        """The straight tool0 line by IK of interpolated poses (1 cm apart), timed to the speed and joint limits;
        from q0 (default: here)."""
        q0 = self.joint_positions() if q0 is None else np.asarray(q0, float)
        T0 = self.kin.fk(q0, "tool0")
        path = self.ctrl.linear_path(q0, T_base_tool, "tool0", step_m=0.01)
        dp, dr = pose_error(T0, T_base_tool)
        length = max(dp, 0.1 * dr, 1e-4)  # 0.1 m per radian: rotation-only moves still take time
        return JointTrajectory(np.vstack([q0] + path), length, speed, accel, joint_vmax=0.5 * self.kin.velocity_limit)

    def move_linear(self, T_base_tool: np.ndarray, speed: float = 0.1, accel: float = 0.5) -> None:
        """Straight tool0 line (`_linear`), streamed to the actuators."""
        self._run(self._linear(T_base_tool, speed, accel))

    def move_linear_into_path(self, T_base_tool: np.ndarray, speed: float, accel: float, qs: list[np.ndarray],
                              joint_speed: float, joint_accel: float, blend_m: float = 0.02,
                              then: GuardedLine | None = None) -> bool:
        """move_linear's line, going on into the joint path through qs (`_joint_path`) as the line has blend_m left
        (robot.motion.trajectory.blend_start): one motion, the speed blended across the corner, settled at the end;
        with `then`, on into that guarded line as move_joints_into_guarded goes (its guard on GUARD_SETTLE_S after
        the joint path's end). True unless `then` stopped short."""
        line = self._linear(T_base_tool, speed, accel)
        if not len(qs):
            self._run(line)
            return True if then is None else self.move_linear_guarded(then.T_base_tool, then.speed, then.accel,
                                                                      then.stop_lag_m)
        path = self._joint_path(list(qs), joint_speed, joint_accel, q0=line.q[-1])
        corner = OverlappedTrajectory(line, path, blend_start(line, path, blend_m))
        if then is None:
            self._run(corner)
            return True
        return self._into_guarded(corner, corner.start, path, then)

    def move_joints_into_guarded(self, qs: list[np.ndarray], joint_speed: float, joint_accel: float,
                                 line: GuardedLine, blend_m: float = 0.02) -> bool:
        """The joint path through qs (`_joint_path`) going on into the guarded line from its end as one motion, the
        guard on GUARD_SETTLE_S after the path's end (robot.motion.trajectory.lead_start: the line starts as the
        path brakes, at most line.lead_m of it run by then); True when the line arrived."""
        if not len(qs):
            return self.move_linear_guarded(line.T_base_tool, line.speed, line.accel, line.stop_lag_m)
        path = self._joint_path(list(qs), joint_speed, joint_accel)
        return self._into_guarded(path, 0.0, path, line)

    def _into_guarded(self, before, path_start: float, path: JointTrajectory, then: GuardedLine) -> bool:
        """Run `before` (ending with the joint path `path`, started path_start s into it) going on into the guarded
        line `then` (`lead_start`), the guard on GUARD_SETTLE_S after the path's end; True when the line arrived."""
        line = self._linear(then.T_base_tool, then.speed, then.accel, q0=path.q[-1])
        start = path_start + lead_start(path, line, then.lead_m, GUARD_SETTLE_S)
        if not self._run(OverlappedTrajectory(before, line, start), stop_lag_m=then.stop_lag_m,
                         guard_from_s=path_start + path.duration + GUARD_SETTLE_S):
            return False
        return float(np.linalg.norm(self.tcp_pose()[:3, 3] - np.asarray(then.T_base_tool, float)[:3, 3])
                     ) <= then.stop_lag_m

    def move_linear_guarded(self, T_base_tool: np.ndarray, speed: float = 0.05, accel: float = 0.5,
                            stop_lag_m: float = 0.01) -> bool:
        """move_linear's line, stopped and held where tool0 falls stop_lag_m behind the streamed motion (the arm
        rests on something), before it pushes what it met aside; True when it arrived."""
        if not self._run(self._linear(T_base_tool, speed, accel), stop_lag_m=stop_lag_m):
            return False
        return float(np.linalg.norm(self.tcp_pose()[:3, 3] - np.asarray(T_base_tool, float)[:3, 3])) <= stop_lag_m

    def servo_joints(self, q: np.ndarray, dt: float) -> None:
        """Hold q as the actuator target for dt simulated seconds."""
        q = np.asarray(q, float).ravel()
        self._check_limits(q)
        for _ in range(max(1, int(round(dt / self.dt)))):
            self._step(q)

    def servo_stop(self) -> None:
        """Nothing to leave in sim: the last target is held."""
        self.scene.set_arm_ctrl(self.joint_positions())

    # --- gripper -------------------------------------------------------------------------------------------------
    def gripper_open(self, rest_speed: float = 0.005, rest_s: float = 0.04) -> None:
        """Suction off; wait for the release: at most 0.3 s, less once the pad touches nothing and what it held has
        moved slower than rest_speed (m/s) for rest_s (a drill let go 2 mm above a place: at rest after 0.1 s).
        No wait when it was off already."""
        was_on = self._suction
        held = sorted(self.held_instances()) if was_on else []
        self._suction = False
        self.scene.set_suction(False)
        if not was_on:
            return
        q, sc = self.joint_positions(), self.scene
        still = 0.0
        for _ in range(int(0.3 / self.dt)):
            self._step(q)
            v = float(sc.instance_speeds()[held].max()) if held else 0.0
            still = still + self.dt if v < rest_speed and not sc.pad_contacts() else 0.0
            if still >= rest_s:
                break

    def gripper_close(self, seal_s: float = 0.1, timeout_s: float = 0.5) -> None:
        """Suction on; wait until the vacuum reads held (`gripper_grasped`) for seal_s, at most timeout_s, as the
        rtde backend waits for its vacuum sensor."""
        self._suction = True
        self.scene.set_suction(True)
        q, held_s = self.joint_positions(), 0.0
        for _ in range(int(round(timeout_s / self.dt))):
            self._step(q)
            held_s = held_s + self.dt if self.gripper_grasped() else 0.0
            if held_s >= seal_s - 1e-9:
                break

    def held_instances(self) -> set[int]:
        """Indices of the scene instances touching the suction pad (within the adhesion gap) now."""
        return set(self.scene.pad_contacts())

    def gripper_grasped(self) -> bool:
        """Suction on and an object touching the pad (a vacuum sensor's answer)."""
        return self._suction and bool(self.held_instances())

    def stop(self) -> None:
        """Hold the current joints."""
        self.scene.set_arm_ctrl(self.joint_positions())

    def close(self) -> None:
        """Stop and free the renderer."""
        self.stop()
        self.renderer.close()

    # --- ground truth (tests and metrics only) -------------------------------------------------------------------
    def gt_instance_poses(self) -> list[np.ndarray]:
        """Object-frame poses of every scene instance in the robot's base frame."""
        return [self.T_base_world @ self.scene.instance_pose(i) for i in range(len(self.scene.instances))]

    def reset_arm(self, q: np.ndarray) -> None:
        """Scene setup only: teleport the arm to q and let objects settle (never used during a pick)."""
        self.scene.set_arm_qpos(np.asarray(q, float))
        self.scene.settle()
