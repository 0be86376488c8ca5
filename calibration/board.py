"""Camera intrinsics and eye-in-hand calibration from a ChArUco board (OpenCV's aruco module).

    views = [detect_board(image, board) for image in images]          # corners of each view
    intr, report = calibrate_intrinsics(views, board, (w, h))          # cv2.calibrateCamera
    T_flange_camera, report = calibrate_hand_eye(T_base_flange, views, board, intr)  # cv2.calibrateHandEye

Both refuse (CalibrationRefused) data that cannot support a calibration: too few views or corners,
poor coverage of the image, a large reprojection error, poses without rotation diversity.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.laser_line import CalibrationRefused
from drivers.interfaces import CameraIntrinsics
from servo.geometry import make_T, rotation_angle

HAND_EYE_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}


def make_board(squares=(7, 5), square_m: float = 0.03, marker_ratio: float = 0.7, dictionary: str = "DICT_4X4_50"):
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    return cv2.aruco.CharucoBoard(tuple(squares), square_m, square_m * marker_ratio, d)


@dataclass
class BoardView:
    object_points: np.ndarray  # (k, 3) board frame, metres
    image_points: np.ndarray  # (k, 2) pixels
    ids: np.ndarray


def detect_board(image: np.ndarray, board, min_corners: int = 6) -> BoardView | None:
    """ChArUco corners of one image (None when fewer than min_corners are found)."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    cc, ci, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if cc is None or ci is None or len(cc) < min_corners:
        return None
    obj, img = board.matchImagePoints(cc, ci)
    return BoardView(obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64), ci.ravel())


def coverage(views: list[BoardView], size: tuple[int, int], grid: tuple[int, int] = (4, 3)) -> np.ndarray:
    """Corners per cell of a grid over the image: the operator's feedback on where views are missing."""
    w, h = size
    counts = np.zeros((grid[1], grid[0]), int)
    for v in views:
        gx = np.clip((v.image_points[:, 0] / w * grid[0]).astype(int), 0, grid[0] - 1)
        gy = np.clip((v.image_points[:, 1] / h * grid[1]).astype(int), 0, grid[1] - 1)
        np.add.at(counts, (gy, gx), 1)
    return counts


def calibrate_intrinsics(views: list[BoardView], size: tuple[int, int], min_views: int = 10,
                         max_rms_px: float = 1.0, min_coverage: float = 0.75,
                         flags: int = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST) -> tuple[CameraIntrinsics, dict]:
    """Pinhole + distortion (k1, k2, p1, p2; k3 fixed at 0 by default: with a board of this size it
    trades off against the principal point) from the views (cv2.calibrateCamera)."""
    views = [v for v in views if v is not None]
    if len(views) < min_views:
        raise CalibrationRefused(f"only {len(views)} views with the board (need {min_views}): show it in more poses")
    cov = coverage(views, size)
    frac = float((cov > 0).mean())
    if frac < min_coverage:
        raise CalibrationRefused(f"the corners cover {frac:.0%} of the image cells (need {min_coverage:.0%}); "
                                 f"corners per cell:\n{cov}")
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera([v.object_points.astype(np.float32) for v in views],
                                                     [v.image_points.astype(np.float32) for v in views],
                                                     size, None, None, flags=flags)
    if not np.isfinite(rms) or rms > max_rms_px:
        raise CalibrationRefused(f"reprojection error {rms:.2f} px rms (max {max_rms_px}): bad detections or a moving board")
    intr = CameraIntrinsics.from_K(K, size[0], size[1], tuple(float(c) for c in dist.ravel()[:5]))
    return intr, {"rms_px": float(rms), "views": len(views), "corners": int(sum(len(v.ids) for v in views)),
                  "coverage": cov.tolist()}


def board_pose(view: BoardView, intr: CameraIntrinsics) -> np.ndarray:
    """T_camera_board by PnP (iterative, from all the view's corners)."""
    ok, rvec, tvec = cv2.solvePnP(view.object_points, view.image_points, intr.K, np.asarray(intr.distortion),
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationRefused("PnP failed on a view")
    R, _ = cv2.Rodrigues(rvec)
    return make_T(R, tvec.ravel())


def calibrate_hand_eye(T_base_flange: list[np.ndarray], views: list[BoardView], intr: CameraIntrinsics,
                       method: str = "park", min_views: int = 8, min_rotation_deg: float = 10.0) -> tuple[np.ndarray, dict]:
    """Eye-in-hand: T_flange_camera from the flange poses and the board seen in each view.

    Also reports every method's answer and the consistency residual: how much the board's pose in
    the base frame, T_base_flange T_flange_camera T_camera_board, varies across the views."""
    pairs = [(T, v) for T, v in zip(T_base_flange, views) if v is not None]
    if len(pairs) < min_views:
        raise CalibrationRefused(f"only {len(pairs)} poses with the board seen (need {min_views})")
    Rs = [T[:3, :3] for T, _ in pairs]
    spread = max(np.degrees(rotation_angle(Rs[0].T @ R)) for R in Rs)
    if spread < min_rotation_deg:
        raise CalibrationRefused(f"the poses rotate by at most {spread:.1f} deg (need {min_rotation_deg}): "
                                 "hand-eye needs rotations about different axes")
    if method not in HAND_EYE_METHODS:
        raise ValueError(f"unknown hand-eye method {method!r}: {', '.join(HAND_EYE_METHODS)}")
    T_cam_board = [board_pose(v, intr) for _, v in pairs]
    args = ([T[:3, :3] for T, _ in pairs], [T[:3, 3] for T, _ in pairs],
            [T[:3, :3] for T in T_cam_board], [T[:3, 3] for T in T_cam_board])
    results = {}
    for name, flag in HAND_EYE_METHODS.items():
        R, t = cv2.calibrateHandEye(*args, method=flag)
        X = make_T(R, t.ravel())
        boards = [T @ X @ B for (T, _), B in zip(pairs, T_cam_board)]
        ref = boards[0]
        resid_t = float(np.sqrt(np.mean([np.sum((b[:3, 3] - ref[:3, 3]) ** 2) for b in boards])))
        resid_r = float(np.degrees(np.sqrt(np.mean([rotation_angle(ref[:3, :3].T @ b[:3, :3]) ** 2 for b in boards]))))
        results[name] = {"T_flange_camera": X, "board_spread_m": resid_t, "board_spread_deg": resid_r}
    X = results[method]["T_flange_camera"]
    return X, {"method": method, "views": len(pairs), "rotation_spread_deg": float(spread),
               "methods": {k: {"board_spread_m": v["board_spread_m"], "board_spread_deg": v["board_spread_deg"]}
                           for k, v in results.items()},
               "all": {k: v["T_flange_camera"] for k, v in results.items()}}


def calibration_poses(n: int, T_base_goal: np.ndarray, target_distance: float, rng: np.random.Generator,
                      max_tilt_deg: float = 45.0, distance_range=(0.75, 1.25), max_roll_deg: float = 40.0,
                      max_offset_m: float = 0.12) -> list[np.ndarray]:
    """Camera poses around a goal looking at the board centre (on the goal's optical axis at
    target_distance): tilted up to max_tilt_deg, at 0.75-1.25 x the distance, rolled, aimed a bit
    off-centre so the board sweeps the image (coverage for the intrinsics, rotation diversity for
    the hand-eye)."""
    from servo.geometry import rotation_from_thetau

    centre = T_base_goal[:3, :3] @ np.array([0.0, 0.0, target_distance]) + T_base_goal[:3, 3]
    out = []
    for _ in range(n):
        axis = rng.normal(size=2)
        axis = np.array([axis[0], axis[1], 0.0]) / np.linalg.norm(axis)
        tilt = np.radians(rng.uniform(0.3, 1.0) * max_tilt_deg)
        R = T_base_goal[:3, :3] @ rotation_from_thetau(tilt * axis)
        R = R @ rotation_from_thetau(np.array([0.0, 0.0, np.radians(rng.uniform(-max_roll_deg, max_roll_deg))]))
        d = target_distance * rng.uniform(*distance_range)
        aim = centre + T_base_goal[:3, :3] @ np.array([*rng.uniform(-max_offset_m, max_offset_m, 2), 0.0])
        C = aim - d * R[:, 2]
        out.append(make_T(R, C))
    return out


def sim_views(scenario: str, n: int, seed: int = 0, progress=None):
    """The calibration data collection in the simulated workcell: the arm visits n poses around the
    scenario's ChArUco board; returns (views, flange poses, board, world)."""
    from sim.camera import charuco_board
    from sim.scenario import build_world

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
