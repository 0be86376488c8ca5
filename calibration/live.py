"""Calibration data from a live cell: the arm, camera and laser drivers (cell.devices.open_devices).

    views = board_views(arm, camera, board, tcp_targets)             # camera intrinsics, hand-eye
    targets = board_poses(n, T_base_tcp_start, distance_m, T_tcp_camera_guess, rng)
    X, centre, _ = rough_hand_eye(data.T_base_tcp, data.views, intr, board)   # from the first views
    targets = aimed_board_poses(m, T_base_tcp_start, centre, X, intr, board, rng)  # the rest
    laser_off_check(camera, laser)                                   # before collecting spots
    views = manual_views(camera, board, n)                           # the board moved by hand (--manual)

The arm moves its TCP (T_tcp_camera = identity) with calibration.motion.move_to, stops, and one
fresh frame is taken at rest with the arm's measured pose. The board poses are planned around the
start pose, where the operator has put the camera in front of the board: the camera is assumed to
be at ``T_tcp_camera_guess`` on the TCP (the configured hand-eye when recalibrating, the identity
before the first one: then the poses pivot on the TCP's z axis); views where the board is not seen
are skipped and counted. A camera off the TCP's axis makes those poses pivot about the wrong point
(the board drifts to one side of the image): the procedures (cell/cli/calibrate.py) plan a first
part of the views so, then the rest with a first hand-eye and intrinsics from them
(:func:`rough_hand_eye`, :func:`aimed_board_poses`): about the board's centre, the board near each of
the image's edges and corners in turn.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from servocell.calibration.board import BoardView, board_pose, calibrate_hand_eye, calibration_poses, detect_board
from servocell.calibration.errors import CalibrationRefused
from servocell.calibration.laser_line import detect_spot
from servocell.calibration.motion import PoseNotReached, in_workspace, move_to, nearest_first
from servocell.drivers.interfaces import CameraIntrinsics
from servocell.servo.geometry import invert_T, make_T, rotation_from_thetau


class Paced:
    """A camera that renders on demand (``needs_pacing``, e.g. the simulated cell's) read at its
    frame rate, as a real one delivers: the procedures then load the machine as a real camera would
    (a 2-core machine running the emulators flat out starves the arm's client)."""

    def __init__(self, camera) -> None:
        self.camera = camera
        self.name = getattr(camera, "name", "camera")
        self.period_s = 1.0 / float(getattr(camera, "fps", 30.0) or 30.0)
        self._next = 0.0

    @property
    def intrinsics(self):
        return self.camera.intrinsics

    def start(self) -> None:
        self.camera.start()

    def stop(self) -> None:
        self.camera.stop()

    def read(self, timeout_s: float = 1.0):
        now = time.monotonic()
        if now < self._next:
            time.sleep(self._next - now)
        self._next = max(now, self._next) + self.period_s
        return self.camera.read(timeout_s)


def paced(camera):
    """``camera``, paced at its frame rate if it needs it (see :class:`Paced`)."""
    return Paced(camera) if getattr(camera, "needs_pacing", False) else camera


def fresh_frame(camera, flush: int = 2, timeout_s: float = 1.0):
    """A frame captured after this call (``flush`` frames are dropped: a camera may hand out one
    exposed while the arm was still moving)."""
    f = None
    for _ in range(flush + 1):
        f = camera.read(timeout_s=timeout_s)
        if f is None:
            raise CalibrationRefused(f"no frame from the camera {getattr(camera, 'name', '')} within {timeout_s} s")
    return f


def guess_intrinsics(camera, width: int, height: int) -> CameraIntrinsics:
    """The camera's intrinsics if it has them, else a 60-degree guess (enough to plan poses)."""
    try:
        intr = camera.intrinsics
        if intr is not None:
            return intr
    except AttributeError:
        pass
    f = width / (2 * np.tan(np.radians(30.0)))
    return CameraIntrinsics(f, f, width / 2, height / 2, width, height)


def board_distance(view: BoardView, board, intr: CameraIntrinsics) -> float:
    """Distance (m) from the camera to the board's centre, by PnP."""
    T = board_pose(view, intr)
    return float(np.linalg.norm(T[:3, :3] @ board_centre(board) + T[:3, 3]))


def board_poses(n: int, T_base_tcp_start: np.ndarray, distance_m: float, T_tcp_camera_guess: np.ndarray,
                rng: np.random.Generator, max_tilt_deg: float = 45.0, max_offset_m: float | None = None,
                max_roll_deg: float = 40.0) -> list[np.ndarray]:
    """n TCP targets (base frame) putting the camera around the board seen from the start pose:
    tilted up to max_tilt_deg about the board's centre (on the camera's axis at distance_m),
    at 0.8-1.2 x the distance, rolled, aimed off-centre (see calibration.board.calibration_poses)."""
    X = np.asarray(T_tcp_camera_guess, float)
    T_base_camera = np.asarray(T_base_tcp_start, float) @ X
    off = 0.15 * distance_m if max_offset_m is None else max_offset_m
    cams = calibration_poses(n, T_base_camera, distance_m, rng, max_tilt_deg=max_tilt_deg, distance_range=(0.8, 1.2),
                             max_roll_deg=max_roll_deg, max_offset_m=off)
    return [T @ invert_T(X) for T in cams]


def board_centre(board) -> np.ndarray:
    """The board's centre in its own frame (m)."""
    sx, sy = board.getChessboardSize()
    side = board.getSquareLength()
    return np.array([sx * side / 2, sy * side / 2, 0.0])


def rough_hand_eye(T_base_tcp: list[np.ndarray], views: list, intr: CameraIntrinsics, board,
                   max_translation_m: float = 0.5, max_spread_m: float = 0.02,
                   min_views: int = 6) -> tuple[np.ndarray, np.ndarray, dict]:
    """A first T_tcp_camera from views planned with a guess (calibration.board.calibrate_hand_eye,
    cv2.calibrateHandEye with Park's method, on the TCP poses), and the board's centre in the base
    frame (the median over the views). Raises CalibrationRefused when it cannot be computed or
    looks absurd: a camera more than ``max_translation_m`` from the TCP, or the board's pose in the
    base frame spread over more than ``max_spread_m`` (rms) across the views."""
    X, rep = calibrate_hand_eye(T_base_tcp, views, intr, method="park", min_views=min_views)
    t = float(np.linalg.norm(X[:3, 3]))
    if not np.all(np.isfinite(X)) or t > max_translation_m:
        raise CalibrationRefused(f"the camera would be {t:.2f} m from the TCP (more than {max_translation_m} m)")
    spread = rep["methods"]["park"]["board_spread_m"]
    if spread > max_spread_m:
        raise CalibrationRefused(f"the board's pose in the base frame spreads over {spread * 1000:.0f} mm rms "
                                 f"(more than {max_spread_m * 1000:.0f} mm)")
    c = np.append(board_centre(board), 1.0)
    centres = [(T @ X @ board_pose(v, intr) @ c)[:3] for T, v in zip(T_base_tcp, views) if v is not None]
    return X, np.median(centres, axis=0), rep


def look_at(T_base_camera: np.ndarray, point: np.ndarray) -> np.ndarray:
    """``T_base_camera`` turned (the least rotation, about its centre) so that its optical axis passes
    through ``point`` (base frame)."""
    T = np.asarray(T_base_camera, float)
    z0 = T[:3, 2]
    z1 = np.asarray(point, float) - T[:3, 3]
    z1 = z1 / np.linalg.norm(z1)
    axis = np.cross(z0, z1)
    s, c = float(np.linalg.norm(axis)), float(np.dot(z0, z1))
    R = rotation_from_thetau(axis / s * np.arctan2(s, c)) if s > 1e-12 else np.eye(3)
    return make_T(R @ T[:3, :3], T[:3, 3])


def edge_targets(n: int, intr: CameraIntrinsics, half_extent_px: tuple[float, float],
                 rng: np.random.Generator, reach: tuple[float, float] = (1.0, 1.3)) -> list[tuple[float, float]]:
    """n image points (px) for the board's centre, cycling in shuffled rounds through the image's four
    corners and four edge midpoints: inset from the edge by ``reach`` (random) x the half extent of
    the board's corners in the image, so its outer corners land near the edge."""
    w, h = intr.width, intr.height
    hx, hy = half_extent_px
    cells = [(i, j) for i in (0, 1, 2) for j in (0, 1, 2) if (i, j) != (1, 1)]
    out = []
    while len(out) < n:
        for k in rng.permutation(len(cells)):
            i, j = cells[k]
            au, av = hx * rng.uniform(*reach), hy * rng.uniform(*reach)
            u = (au, intr.cx, w - au)[i]
            v = (av, intr.cy, h - av)[j]
            out.append((float(u), float(v)))
    return out[:n]


def aimed_board_poses(n: int, T_base_tcp_start: np.ndarray, board_centre_base: np.ndarray, T_tcp_camera: np.ndarray,
                      intr: CameraIntrinsics, board, rng: np.random.Generator, max_tilt_deg: float = 45.0,
                      max_roll_deg: float = 40.0, distance_range=(0.7, 1.0), reach=(1.0, 1.3)) -> list[np.ndarray]:
    """n TCP targets (base frame) with a known T_tcp_camera (a first estimate) and the board's centre
    (base frame): the camera pivots about the board's centre (the start camera pose turned to look
    at it, at its distance there), tilted and rolled as :func:`board_poses`, at ``distance_range``
    x the distance; then turned, in place, so that the board lands near each of the image's edges
    and corners in turn (:func:`edge_targets`, with ``intr`` a first estimate): the coverage of the
    image, with no view more oblique than the tilt. (In simulation, 40 seeds: nearer than the first
    views (0.7-1.0 x) and the board kept in the image (``reach`` 1.0-1.3) gave the best focal length
    and hand-eye; pushing the board past the edges (reach 0.6-1.0) made the principal point worse.)"""
    X = np.asarray(T_tcp_camera, float)
    goal = look_at(np.asarray(T_base_tcp_start, float) @ X, board_centre_base)
    d = float(np.linalg.norm(np.asarray(board_centre_base, float) - goal[:3, 3]))
    sx, sy = board.getChessboardSize()
    side = board.getSquareLength()
    # the board's inner corners span (sx - 2) x (sy - 2) squares
    half = (intr.fx * (sx - 2) * side / 2 / d, intr.fy * (sy - 2) * side / 2 / d)
    pts = edge_targets(n, intr, half, rng, reach)
    rays = [np.array([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0]) for u, v in pts]
    cams = calibration_poses(n, goal, d, rng, max_tilt_deg=max_tilt_deg, distance_range=distance_range,
                             max_roll_deg=max_roll_deg, image_rays=rays)
    return [T @ invert_T(X) for T in cams]


@dataclass
class BoardData:
    """Views of the board (None where it was not seen) and the TCP poses they were taken at."""

    views: list = field(default_factory=list)
    T_base_tcp: list = field(default_factory=list)
    size: tuple[int, int] = (0, 0)
    skipped: list = field(default_factory=list)  # (index, why)

    @property
    def seen(self) -> int:
        return sum(v is not None for v in self.views)


def board_views(arm, camera, board, tcp_targets: list[np.ndarray], *, progress=None, min_corners: int = 6,
                **move) -> BoardData:
    """Visit the targets (nearest first), take a fresh frame at rest at each and detect the board.
    Targets outside the arm's workspace are skipped (listed in ``skipped``); a target the arm does
    not reach raises PoseNotReached. ``move``: calibration.motion.move_to's keyword arguments."""
    data = BoardData()
    reachable = []
    for k, T in enumerate(tcp_targets):
        if in_workspace(arm, T):
            reachable.append(k)
        else:
            data.skipped.append((k, f"TCP at {np.round(T[:3, 3], 3).tolist()} m is outside the workspace"))
    if not reachable:
        lim = arm.limits
        raise PoseNotReached(f"none of the {len(tcp_targets)} poses puts the TCP inside the arm's workspace "
                             f"{list(lim.workspace_min)} .. {list(lim.workspace_max)} m: widen [arm] workspace_min/max "
                             "or start from another pose")
    start = arm.state().T_base_tcp
    order = [reachable[i] for i in nearest_first(start, [tcp_targets[k] for k in reachable])]
    try:
        for j, k in enumerate(order):
            try:
                st = move_to(arm, tcp_targets[k], **move)
            except PoseNotReached as exc:
                raise PoseNotReached(f"pose {k + 1} of {len(tcp_targets)}: {exc}") from None
            f = fresh_frame(camera)
            T = arm.state().T_base_tcp  # at rest: the pose the frame was taken at
            if np.linalg.norm(T[:3, 3] - st.T_base_tcp[:3, 3]) > 1e-3:
                raise CalibrationRefused(f"pose {k + 1}: the arm moved while the frame was taken")
            data.size = (f.width, f.height)
            v = detect_board(f.mono(), board, min_corners)
            if v is None:
                data.skipped.append((k, "board not seen"))
            data.views.append(v)
            data.T_base_tcp.append(T)
            if progress is not None:
                progress((j + 1) / len(order), f"{data.seen} views")
    finally:
        arm.stop()
    return data


def laser_off_check(camera, laser, min_contrast: float = 40.0) -> dict:
    """The laser off as a background reference, at the start pose: with the laser on, the spot the
    detector picks (the brightest) must be the laser's: not there with the laser off, and brighter
    than anything seen with the laser off (a lamp or a reflection would be taken for it). Refuses
    otherwise; leaves the laser off. Returns the spot and the two contrasts."""
    if not laser.off():
        raise CalibrationRefused("the laser did not switch off (check its serial line)")
    off = fresh_frame(camera).mono()
    if not laser.on():
        raise CalibrationRefused("the laser did not switch on (check its serial line)")
    try:
        on = fresh_frame(camera).mono()
    finally:
        laser.off()
    det_on, det_off = detect_spot(on, min_contrast), detect_spot(off, min_contrast)
    if det_on is None:
        raise CalibrationRefused("with the laser on no spot is seen at the start pose: point the beam at a surface "
                                 "in view (nearer the target)")
    u, v = (int(round(c)) for c in det_on[0])
    gain = float(on[v, u]) - float(off[v, u])
    if gain < min_contrast:
        raise CalibrationRefused(f"the brightest spot, at ({u}, {v}) px, is there with the laser off too: a lamp or a "
                                 "reflection, not the laser; remove it or move the target")
    c_off = det_off[1] if det_off is not None else 0.0
    if c_off > 0.8 * det_on[1]:
        uo, vo = det_off[0]
        raise CalibrationRefused(f"with the laser off a spot of contrast {c_off:.0f} is seen at ({uo:.0f}, {vo:.0f}) px, "
                                 f"nearly as bright as the laser's ({det_on[1]:.0f}): it could be taken for the laser's "
                                 "spot; remove it or move the target")
    return {"spot_px": det_on[0], "contrast_on": det_on[1], "contrast_off": c_off}


def is_new_view(view: BoardView, accepted: list[BoardView], min_shift_px: float = 25.0) -> bool:
    """A view unlike every accepted one: its corners (those both saw) moved by more than
    ``min_shift_px`` on average (fewer than 4 in common: new)."""
    for a in accepted:
        common, ia, iv = np.intersect1d(a.ids, view.ids, return_indices=True)
        if len(common) >= 4 and np.mean(np.linalg.norm(a.image_points[ia] - view.image_points[iv], axis=1)) < min_shift_px:
            return False
    return True


def manual_views(camera, board, n: int, *, every_s: float = 1.0, duration_s: float = 300.0, min_corners: int = 12,
                 progress=None, idle_timeout_s: float = 2.0) -> BoardData:
    """The operator moves the board by hand in front of a still camera: a frame every ``every_s``
    seconds is kept when the board is seen (``min_corners``) in a new view (see :func:`is_new_view`),
    until n views, ``duration_s`` seconds, or a camera that stops delivering frames (the end of a file)."""
    data = BoardData()
    end = time.monotonic() + duration_s
    next_t = 0.0
    while data.seen < n and time.monotonic() < end:
        f = camera.read(timeout_s=idle_timeout_s)
        if f is None:
            break
        now = time.monotonic()
        if now < next_t:
            continue
        data.size = (f.width, f.height)
        v = detect_board(f.mono(), board, min_corners)
        if v is not None and is_new_view(v, [w for w in data.views if w is not None]):
            data.views.append(v)
            next_t = now + every_s
        if progress is not None:
            progress(data.seen / n, f"{data.seen} views" + ("" if v is not None else " (board not seen)"))
    return data
