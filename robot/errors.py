"""Exceptions of the robot side; each message is one line for the user."""


class RobotError(RuntimeError):
    """A robot-side failure (no pose, unreachable target, lost connection): the pick stops safely."""


class SafetyError(RobotError):
    """A command was refused because it would leave the workspace box or exceed a speed or joint limit."""


class RobotFault(RobotError):
    """The robot stopped, faulted or lost its link during a task (a stop, a collision, a dropped connection): a fault
    of the cell, not of the input, so the commands exit 1 rather than 2."""

