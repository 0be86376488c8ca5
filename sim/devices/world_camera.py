"""A simulated World (sim/world.py) seen through the device interfaces, for the teach procedure
(cell/procedures/teach.py) in the single-process loops and the simulated cell's planning:

- :class:`WorldCamera`: a Camera whose reads render the world where it is (no simulated time
  passes), optionally putting the camera at the next pose of a path first (the simulated operator
  moving the arm away from the goal, one frame per pose);
- :class:`WorldJog`: the k probe's jog, done by putting the camera at the offset exactly (the
  cell/procedures/teach.py CameraJog protocol; a real cell jogs the arm: teach.ArmJog).
"""

from __future__ import annotations

import numpy as np

from servocell.drivers.interfaces import CameraIntrinsics, Frame
from servocell.servo.geometry import invert_T, make_T, rotation_from_thetau, thetau_from_rotation


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, s: float) -> np.ndarray:
    """Pose a fraction s of the way from T0 to T1 (screw-free: rotation by theta-u, translation linear)."""
    D = invert_T(T0) @ T1
    T = np.eye(4)
    T[:3, :3] = rotation_from_thetau(s * thetau_from_rotation(D[:3, :3]))
    T[:3, 3] = s * D[:3, 3]
    return T0 @ T


def straight_path(T_from: np.ndarray, T_to: np.ndarray, frames: int) -> list[np.ndarray]:
    """``frames`` camera poses from just after T_from to T_to (the last one is T_to's interpolation at 1)."""
    return [interpolate_pose(T_from, T_to, k / frames) for k in range(1, frames + 1)]


class WorldCamera:
    """A Camera over a World: each read renders the current view. ``path``: camera poses (base
    frame) to go through, one per read; :meth:`at_end` is True once the last one was rendered."""

    def __init__(self, world, path=(), name: str = "cam0") -> None:
        self.world = world
        self.name = name
        self._path = list(path)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.world.camera.intrinsics

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass

    def read(self, timeout_s: float = 1.0) -> Frame:
        if self._path:
            self.world.set_camera_pose(self._path.pop(0))
        return self.world.render()

    def at_end(self) -> bool:
        return not self._path


class WorldJog:
    """The k probe's jog in a World: the camera is put ``d`` along ``direction`` (goal camera frame)
    from ``T_goal`` (default: where it is at the first jog), exactly; :meth:`back` puts it there."""

    def __init__(self, world, T_goal: np.ndarray | None = None) -> None:
        self.world = world
        self._T_goal = None if T_goal is None else np.asarray(T_goal, float)

    def offset(self, direction: np.ndarray, d: float) -> float:
        if self._T_goal is None:
            self._T_goal = self.world.T_base_camera.copy()
        self.world.set_camera_pose(self._T_goal @ make_T(None, d * np.asarray(direction, float)))
        return float(d)

    def back(self) -> None:
        if self._T_goal is not None:
            self.world.set_camera_pose(self._T_goal)
