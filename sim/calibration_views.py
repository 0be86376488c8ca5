"""The calibration data collection of ``servocell calibrate --scenario``, in the simulated workcell:
the arm visits the planned poses around the scenario's ChArUco board and the board is detected in
each render (servocell.calibration.board does the rest, as on a real cell)."""

from __future__ import annotations

import numpy as np

from servocell.calibration.board import calibration_poses, detect_board
from servocell.sim.camera import charuco_board
from servocell.sim.scenario import build_world


def sim_views(scenario: str, n: int, seed: int = 0, progress=None):
    """The calibration data collection in the simulated workcell: the arm visits n poses around the
    scenario's ChArUco board; returns (views, flange poses, board, world)."""
    world = build_world(scenario)
    faces = [f for f in world.scene.faces if f.texture is not None and f.texture.kind == "charuco"]
    if not faces:
        raise ValueError(f"scenario {scenario} has no charuco board")
    board = charuco_board(faces[0].texture)
    dist = float(np.linalg.norm(world.T_camera_object[:3, 3]))
    views, flanges = [], []
    for k, T in enumerate(calibration_poses(n, world.T_base_goal, dist, np.random.default_rng(seed))):
        world.set_camera_pose(T)
        views.append(detect_board(world.render().image, board))
        flanges.append(world.arm.T_base_tcp.copy())
        if progress is not None:
            progress((k + 1) / n)
    return views, flanges, board, world
