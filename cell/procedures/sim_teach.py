"""The teach procedure (cell/procedures/teach.py) on a simulated World, the operator simulated:
the camera is put at the goal, the operator's clicks on the trihedron are its true pixels plus
``click_noise_px`` of Gaussian noise, the k probe's jog puts the camera at the offsets exactly,
and moving the arm away is a straight path from the goal to the start pose, one frame per pose
(sim/devices/world_camera.py). Used by the single-process loops (cell/loops/points.py,
cell/loops/lines.py) and the simulated cell (cell/runtime/supervisor.py, through plan.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from servocell.cell.procedures.teach import follow_lines, follow_points, teach_lines, teach_points
from servocell.sim.devices.world_camera import WorldCamera, WorldJog, straight_path
from servocell.tracking.lines import TrihedronTracker


def moving_away(world, T_start: np.ndarray, frames: int) -> WorldCamera:
    """The camera the operator sees while moving the arm from the goal to ``T_start`` in ``frames`` frames."""
    return WorldCamera(world, straight_path(world.T_base_goal, T_start, frames))


def teach_points_in_world(world, frames: int, move_away_frames: int, min_marks: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Teach the marks at the goal (mean of ``frames`` renders), move away to where the camera is
    now while following them: (desired, start_points). The world is left at the start."""
    T_start = world.T_base_camera
    world.set_camera_pose(world.T_base_goal)
    desired = teach_points(WorldCamera(world), frames, min_marks)
    cam = moving_away(world, T_start, move_away_frames)
    start = follow_points(cam, desired, cam.at_end)
    world.set_camera_pose(T_start)
    return desired, start


def segments_truth(world):
    """The world's ground truth and the image of the trihedron's far ends (the operator's clicks' truth)."""
    gt = world.truth()
    ends = np.array([world.camera.project((p + ln.length * d)[None])[0]
                     for ln, p, d in zip(world.scene.lines, gt.lines.points_cam, gt.lines.directions_cam)])
    return gt, ends


@dataclass
class TaughtLines:
    """What teaching at the goal gives: the desired features, k, the tracker left locked on the
    edges at the goal, the laser's epipolar line searched (None without the laser)."""

    u_star: np.ndarray  # (3, 3)
    h_bar_star: np.ndarray  # (3, 3)
    s_star: float | None  # px along the epipolar line (None without the laser)
    laser_k: float | None  # px per m along the junction's view line
    tracker: TrihedronTracker
    epipolar_line: np.ndarray | None  # (a, b, c) px
    truth: object  # the world's ground truth at the goal


def teach_lines_in_world(world, frames: int = 10, click_noise_px: float = 2.0, k_probe_m: float = 0.01,
                         concave: bool = True, use_laser: bool = True, rng=None, epipolar_line=None) -> TaughtLines:
    """At the goal: clicks (true pixels + noise) -> tracker; mean of ``frames`` features; k by a
    +-``k_probe_m`` jog along the junction's view line. The world is left at the goal.
    ``epipolar_line``: the laser line to search (a calibration); None: the world's true one."""
    rng = rng if rng is not None else np.random.default_rng(500)
    world.set_camera_pose(world.T_base_goal)
    gt_goal, ends = segments_truth(world)
    junction_click = gt_goal.junction_px + rng.normal(0, click_noise_px, 2)
    ends_click = ends + rng.normal(0, click_noise_px, (3, 2))
    line = None
    if use_laser:
        line = np.asarray(gt_goal.laser.epipolar_line if epipolar_line is None else epipolar_line, float)
    out, tracker = teach_lines(WorldCamera(world), WorldJog(world, world.T_base_goal), junction_click, ends_click,
                               world.camera.K, line, frames, k_probe_m, concave)
    return TaughtLines(np.array(out["u_star"]), np.array(out["h_bar_star"]), out["s_star"], out["laser_k"], tracker,
                       line, gt_goal)


def move_away_lines(world, tracker: TrihedronTracker, T_start: np.ndarray, frames: int) -> None:
    """From the goal to ``T_start`` in ``frames`` frames, the tracker following the edges (the matching)."""
    cam = moving_away(world, T_start, frames)
    follow_lines(cam, tracker, cam.at_end)
    world.set_camera_pose(T_start)
