"""A backend base for tests whose arm is pure kinematics: joints are set, not simulated; gripper and stop do nothing."""
import numpy as np

from robot.backends.base import RobotBackend


class KinematicArm(RobotBackend):
    """Holds `self.q` and `self.kin`; subclasses add the moves and the camera they need."""

    def joint_positions(self):
        return self.q.copy()

    def tcp_pose(self):
        return self.kin.fk(self.q)

    def servo_joints(self, q, dt):
        self.q = np.array(q, float)

    def servo_stop(self): ...
    def gripper_open(self): ...
    def gripper_close(self): ...
    def gripper_grasped(self): return False
    def time(self): return 0.0
    def stop(self): ...
