"""Camera intrinsics and eye-in-hand calibration from a ChArUco board (OpenCV's aruco module).

    views = [detect_board(image, board) for image in images]          # corners of each view
    intr, report = calibrate_intrinsics(views, board, (w, h))          # cv2.calibrateCamera
    T_flange_camera, report = calibrate_hand_eye(T_base_flange, views, board, intr)  # cv2.calibrateHandEye

Both refuse (CalibrationRefused) data that cannot support a calibration: too few views or corners,
poor coverage of the image, a large reprojection error, poses without rotation diversity.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from servocell.calibration.errors import CalibrationRefused
from servocell.drivers.files import write_atomic
from servocell.drivers.interfaces import CameraIntrinsics
from servocell.servo.geometry import make_T, rotation_angle, rotation_from_thetau, thetau_from_rotation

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
    residuals = []  # (k, 2) per view: reprojected - detected, px
    for v, rv, tv in zip(views, rvecs, tvecs):
        proj, _ = cv2.projectPoints(v.object_points, rv, tv, K, dist)
        residuals.append(proj.reshape(-1, 2) - v.image_points)
    return intr, {"rms_px": float(rms), "views": len(views), "corners": int(sum(len(v.ids) for v in views)),
                  "coverage": cov.tolist(),
                  "per_view_rms_px": [float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))) for r in residuals],
                  "image_points": [v.image_points for v in views], "residuals_px": residuals}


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
    the base frame, T_base_flange T_flange_camera T_camera_board, varies across the views (rms
    deviation from its mean, and each view's)."""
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
        # the board's mean pose in the base frame (chordal mean of the rotations), each view's deviation
        U, _, Vt = np.linalg.svd(sum(b[:3, :3] for b in boards))
        R_mean = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        t_mean = np.mean([b[:3, 3] for b in boards], axis=0)
        dev_t = np.array([np.linalg.norm(b[:3, 3] - t_mean) for b in boards])
        dev_r = np.degrees([rotation_angle(R_mean.T @ b[:3, :3]) for b in boards])
        results[name] = {"T_flange_camera": X, "board_spread_m": float(np.sqrt(np.mean(dev_t ** 2))),
                         "board_spread_deg": float(np.sqrt(np.mean(dev_r ** 2))),
                         "per_view_m": dev_t.tolist(), "per_view_deg": dev_r.tolist()}
    X = results[method]["T_flange_camera"]
    return X, {"method": method, "views": len(pairs), "rotation_spread_deg": float(spread),
               "methods": {k: {key: v[key] for key in ("board_spread_m", "board_spread_deg", "per_view_m", "per_view_deg")}
                           for k, v in results.items()},
               "all": {k: v["T_flange_camera"] for k, v in results.items()}}


def calibration_poses(n: int, T_base_goal: np.ndarray, target_distance: float, rng: np.random.Generator,
                      max_tilt_deg: float = 45.0, distance_range=(0.75, 1.25), max_roll_deg: float = 40.0,
                      max_offset_m: float = 0.12, image_rays: list | None = None) -> list[np.ndarray]:
    """Camera poses around a goal looking at the board centre (on the goal's optical axis at
    target_distance): tilted up to max_tilt_deg, at 0.75-1.25 x the distance, rolled, aimed a bit
    off-centre so the board sweeps the image (coverage for the intrinsics, rotation diversity for
    the hand-eye). ``image_rays`` (one per pose, camera frame, e.g. K^-1 (u, v, 1)): instead of the
    random aim, each pose puts the board centre on its ray, i.e. at that point of the image."""
    centre = T_base_goal[:3, :3] @ np.array([0.0, 0.0, target_distance]) + T_base_goal[:3, 3]
    out = []
    for _ in range(n):
        axis = rng.normal(size=2)
        axis = np.array([axis[0], axis[1], 0.0]) / np.linalg.norm(axis)
        tilt = np.radians(rng.uniform(0.3, 1.0) * max_tilt_deg)
        R = T_base_goal[:3, :3] @ rotation_from_thetau(tilt * axis)
        R = R @ rotation_from_thetau(np.array([0.0, 0.0, np.radians(rng.uniform(-max_roll_deg, max_roll_deg))]))
        d = target_distance * rng.uniform(*distance_range)
        if image_rays is not None:
            # seen from where the centred pose is (the same line of sight, the same obliquity), the
            # camera turned (the least rotation) so that the board centre falls on the ray
            r = np.asarray(image_rays[len(out)], float)
            r = r / np.linalg.norm(r)
            axis = np.cross(r, [0.0, 0.0, 1.0])
            s = float(np.linalg.norm(axis))
            Q = rotation_from_thetau(axis / s * np.arctan2(s, r[2])) if s > 1e-12 else np.eye(3)
            out.append(make_T(R @ Q, centre - d * R[:, 2]))
            continue
        aim = centre + T_base_goal[:3, :3] @ np.array([*rng.uniform(-max_offset_m, max_offset_m, 2), 0.0])
        C = aim - d * R[:, 2]
        out.append(make_T(R, C))
    return out


def save_hand_eye(path, T_flange_camera: np.ndarray, method: str, source: str = ""):
    """The ``[hand_eye]`` file cell.config.load_hand_eye reads (translation m, theta-u deg)."""
    X = np.asarray(T_flange_camera, float)
    tu = np.degrees(thetau_from_rotation(X[:3, :3]))
    return write_atomic(path, f"# T_flange_camera, servocell calibrate hand-eye ({method}{', ' + source if source else ''})\n[hand_eye]\n"
                 f"translation = [{X[0, 3]:.6f}, {X[1, 3]:.6f}, {X[2, 3]:.6f}]   # m\n"
                 f"rotation_deg = [{tu[0]:.5f}, {tu[1]:.5f}, {tu[2]:.5f}]   # theta-u\n")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_intrinsics(report: dict, size: tuple[int, int], path) -> None:
    """PNG: reprojection rms per view, and the corners over the image (colour: residual, px) with the
    coverage grid's counts."""
    plt = _pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    rms = report["per_view_rms_px"]
    ax[0].bar(np.arange(1, len(rms) + 1), rms, color="tab:blue")
    ax[0].axhline(report["rms_px"], color="k", lw=1, ls="--", label=f"overall {report['rms_px']:.3f} px")
    ax[0].set_xlabel("view")
    ax[0].set_ylabel("reprojection rms (px)")
    ax[0].set_title(f"reprojection error per view ({report['views']} views, {report['corners']} corners)")
    ax[0].legend()
    pts = np.vstack(report["image_points"])
    err = np.linalg.norm(np.vstack(report["residuals_px"]), axis=1)
    sc = ax[1].scatter(pts[:, 0], pts[:, 1], c=err, s=4, cmap="viridis")
    fig.colorbar(sc, ax=ax[1], label="residual (px)")
    w, h = size
    cov = np.asarray(report["coverage"])
    gy, gx = cov.shape
    for i in range(gy):
        for j in range(gx):
            ax[1].text((j + 0.5) * w / gx, (i + 0.5) * h / gy, str(cov[i, j]), ha="center", va="center",
                       color="r" if cov[i, j] == 0 else "k", fontsize=11, weight="bold")
    for j in range(1, gx):
        ax[1].axvline(j * w / gx, color="grey", lw=0.5)
    for i in range(1, gy):
        ax[1].axhline(i * h / gy, color="grey", lw=0.5)
    ax[1].set_xlim(0, w)
    ax[1].set_ylim(h, 0)
    ax[1].set_aspect("equal")
    ax[1].set_title("corners over the image (counts per cell: coverage)")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_hand_eye(report: dict, path, truth_errors: dict | None = None) -> None:
    """PNG: each view's deviation of the board pose in the base frame (the chosen method), and the
    methods compared (board spread; error to the truth in simulation: ``truth_errors`` name ->
    (m, deg))."""
    plt = _pyplot()
    m = report["methods"][report["method"]]
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    k = np.arange(1, len(m["per_view_m"]) + 1)
    ax[0].bar(k - 0.2, np.asarray(m["per_view_m"]) * 1000, 0.4, label="translation (mm)", color="tab:blue")
    ax[0].bar(k + 0.2, m["per_view_deg"], 0.4, label="rotation (deg)", color="tab:orange")
    ax[0].set_xlabel("view")
    ax[0].set_title(f"board pose in the base frame: deviation per view ({report['method']})")
    ax[0].legend()
    names = list(report["methods"])
    x = np.arange(len(names))
    ax[1].bar(x - 0.2, [report["methods"][n]["board_spread_m"] * 1000 for n in names], 0.4,
              label="board spread (mm rms)", color="tab:blue")
    ax[1].bar(x + 0.2, [report["methods"][n]["board_spread_deg"] for n in names], 0.4,
              label="board spread (deg rms)", color="tab:orange")
    if truth_errors:
        ax[1].plot(x - 0.2, [truth_errors[n][0] * 1000 for n in names], "kv", label="error to truth (mm)")
        ax[1].plot(x + 0.2, [truth_errors[n][1] for n in names], "k^", label="error to truth (deg)")
    ax[1].set_xticks(x, names)
    ax[1].set_title("hand-eye methods compared")
    ax[1].legend()
    for a in ax:
        a.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
