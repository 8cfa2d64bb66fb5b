"""A calibration board instead of objects: the sim hand-eye scene (a ChArUco board face up on the table, the arm
above it) behind the virtual controller, so `calib.handeye --backend rtde` runs against it."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class BoardWorld:
    """What the controller uses of a world (backend, scene, layout), with the board's true pose (base frame)."""

    backend: object
    scene: object
    layout: object
    T_base_board: np.ndarray
    spec: str


def board_world(spec_text: str, seed: int, robot_model: str) -> BoardWorld:
    """The board scene of `calib.sim_views` for this arm, the arm started 0.4 m above the board's centre."""
    from calib.boards import parse_board_spec
    from calib.sim_views import start_sim_robot
    from sim_scenes.scene import sim_layout

    spec = parse_board_spec(spec_text)
    backend, T_base_board = start_sim_robot(spec, seed=seed, robot_model=robot_model)
    return BoardWorld(backend, backend.scene, sim_layout(robot_model), T_base_board, str(spec))
