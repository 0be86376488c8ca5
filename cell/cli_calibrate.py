"""``servocell calibrate ...``: calibration procedures.

    servocell calibrate laser-line --scenario lines_laser_generic --out laser_line.toml --plot laser_line.png
    servocell calibrate laser-line --scenario lines_laser_generic --check laser_line.toml
"""

from __future__ import annotations

import sys
from pathlib import Path


def register(subparsers) -> None:
    cal = subparsers.add_parser("calibrate", help="calibrate the laser's epipolar line, the camera, the hand-eye transform",
                                description="Calibration procedures. They move the arm within the limits given.")
    sub = cal.add_subparsers(dest="calibrate_command", metavar="WHAT")
    ll = sub.add_parser("laser-line", help="the laser spot's epipolar line in the image (seed 002, Remark 3)",
                        description="Moves the camera along its view direction (with small lateral and rotational "
                                    "excursions), detects the laser spot in every frame and fits the line robustly. "
                                    "Refuses to write a poorly conditioned calibration.")
    src = ll.add_mutually_exclusive_group(required=True)
    src.add_argument("--scenario", help="run in the simulated workcell (a scenario with a [laser] section)")
    src.add_argument("--config", help="a real cell (TOML): not available yet in this version; use --scenario")
    ll.add_argument("--out", type=Path, help="write the calibration here (TOML)")
    ll.add_argument("--check", type=Path, help="verify this existing calibration against fresh spots instead")
    ll.add_argument("--plot", type=Path, help="PNG of the spots, the fitted line and the residuals")
    ll.add_argument("--approach", type=float, default=0.35, help="travel towards the target first, m (default 0.35)")
    ll.add_argument("--retreat", type=float, default=0.3, help="then away from it past the start, m (default 0.3)")
    ll.add_argument("--speed", type=float, default=0.05, help="m/s (default 0.05)")
    ll.add_argument("--spot-noise", type=float, default=0.0, help="simulation: noise added to the spot, px")
    ll.set_defaults(func=_laser_line)

    cam = sub.add_parser("camera", help="camera intrinsics and distortion from a ChArUco board",
                         description="Intrinsics from views of a ChArUco board: in simulation the arm visits poses "
                                     "around the board; or from a folder of images. Prints the coverage of the image "
                                     "by corners and the reprojection error; writes an OpenCV YAML file.")
    src = cam.add_mutually_exclusive_group(required=True)
    src.add_argument("--scenario", help="simulated workcell with a charuco board (e.g. calibration_board)")
    src.add_argument("--images", type=Path, help="a folder of images (png, jpg) of the board")
    cam.add_argument("--board", default="7x5:0.03:0.7:DICT_4X4_50",
                     help="with --images: squares_x x squares_y : square side (m) : marker ratio : dictionary "
                          "(default 7x5:0.03:0.7:DICT_4X4_50)")
    cam.add_argument("--views", type=int, default=60, help="simulation: poses to visit (default 60)")
    cam.add_argument("--seed", type=int, default=0)
    cam.add_argument("--out", type=Path, required=True, help="calibration file (.yaml, .toml or .json)")
    cam.set_defaults(func=_camera)

    he = sub.add_parser("hand-eye", help="eye-in-hand transform T_flange_camera (cv2.calibrateHandEye)",
                        description="The arm visits poses around the board; the board pose in each view and the "
                                    "flange poses give T_flange_camera. Every OpenCV method is run and compared.")
    he.add_argument("--scenario", required=True, help="simulated workcell with a charuco board (e.g. calibration_board)")
    he.add_argument("--intrinsics", type=Path, help="camera calibration file (default: calibrate first, in the same run)")
    he.add_argument("--method", default="park", choices=["tsai", "park", "horaud", "andreff", "daniilidis"])
    he.add_argument("--views", type=int, default=60)
    he.add_argument("--seed", type=int, default=0)
    he.add_argument("--out", type=Path, required=True, help="write T_flange_camera here (TOML)")
    he.set_defaults(func=_hand_eye)


_last = [-1]


def _progress(frac: float) -> None:
    n = int(frac * 30)
    if n != _last[0]:
        _last[0] = n
        print(f"\r  collecting spots [{'#' * n}{'.' * (30 - n)}] {frac:4.0%}", end="", file=sys.stderr, flush=True)


def _laser_line(args) -> int:
    from calibration.laser_line import (CalibrationRefused, check_laser_line, collect_spots, default_plan,
                                        fit_laser_line, load_laser_line, plot_fit, save_laser_line)

    if args.config:
        print("calibrate laser-line --config: driving a real cell is not implemented yet; "
              "run it in simulation with --scenario", file=sys.stderr)
        return 2
    if not args.out and not args.check:
        print("give --out FILE to calibrate, or --check FILE to verify a calibration", file=sys.stderr)
        return 2
    from sim.scenario import ScenarioError, build_world

    try:
        world = build_world(args.scenario)
    except (ScenarioError, FileNotFoundError) as exc:
        print(f"calibrate laser-line: {exc}", file=sys.stderr)
        return 2
    if world.laser is None:
        print(f"calibrate laser-line: scenario {args.scenario} has no [laser]", file=sys.stderr)
        return 2
    try:
        spots, retreat = collect_spots(world, world.camera, world.laser,
                                       default_plan(args.approach, args.retreat, args.speed), args.spot_noise,
                                       progress=_progress)
        print(file=sys.stderr)
        if args.check:
            res = check_laser_line(load_laser_line(args.check), spots)
            print(f"{args.check}: {res['spots']} fresh spots, rms {res['rms_px']:.3f} px, max {res['max_px']:.3f} px: "
                  f"{'OK' if res['ok'] else 'FAILED: recalibrate'}")
            return 0 if res["ok"] else 1
        fit = fit_laser_line(spots, retreat)
    except CalibrationRefused as exc:
        print(f"\ncalibration refused: {exc}", file=sys.stderr)
        return 1
    n = int(sum(1 for s in spots if s[0] == s[0]))
    save_laser_line(args.out, fit, n, f"scenario {args.scenario}")
    ll = fit.laser_line
    print(f"line {ll.line[0]:.5f} u + {ll.line[1]:.5f} v + {ll.line[2]:.3f} = 0; {int(fit.inliers.sum())}/{n} inliers, "
          f"rms {fit.rms_px:.3f} px, s in [{fit.s_range_px[0]:.1f}, {fit.s_range_px[1]:.1f}] px -> {args.out}")
    if args.plot:
        plot_fit(fit, spots, args.plot)
        print(f"plot -> {args.plot}")
    return 0


def _parse_board(text: str):
    from calibration.board import make_board

    try:
        sq, side, ratio, dictionary = text.split(":")
        sx, sy = (int(v) for v in sq.lower().split("x"))
        return make_board((sx, sy), float(side), float(ratio), dictionary)
    except (ValueError, AttributeError) as exc:
        raise ValueError(f"--board {text!r}: expected e.g. 7x5:0.03:0.7:DICT_4X4_50 ({exc})") from None


def _sim_views(scenario: str, n: int, seed: int):
    from calibration.board import sim_views

    views, flanges, board, world = sim_views(scenario, n, seed, progress=_progress)
    print(file=sys.stderr)
    return views, flanges, board, world


def _camera(args) -> int:
    import cv2

    from calibration.board import calibrate_intrinsics, detect_board
    from calibration.laser_line import CalibrationRefused
    from drivers.camera_calibration import save_intrinsics

    try:
        if args.scenario:
            views, _, _, world = _sim_views(args.scenario, args.views, args.seed)
            size = (world.camera.intrinsics.width, world.camera.intrinsics.height)
        else:
            board = _parse_board(args.board)
            files = sorted(p for p in args.images.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
            if not files:
                print(f"{args.images}: no images", file=sys.stderr)
                return 2
            images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in files]
            size = (images[0].shape[1], images[0].shape[0])
            views = [detect_board(im, board) for im in images]
        intr, rep = calibrate_intrinsics(views, size)
    except (CalibrationRefused, ValueError) as exc:
        print(f"calibration refused: {exc}", file=sys.stderr)
        return 1
    save_intrinsics(args.out, intr)
    print(f"fx {intr.fx:.2f} fy {intr.fy:.2f} cx {intr.cx:.2f} cy {intr.cy:.2f} px, distortion "
          f"{[round(c, 5) for c in intr.distortion]}; {rep['views']} views, {rep['corners']} corners, "
          f"reprojection {rep['rms_px']:.3f} px rms -> {args.out}")
    print("corners per image cell:\n" + "\n".join(" ".join(f"{c:5d}" for c in row) for row in rep["coverage"]))
    if args.scenario:
        t = world.camera.intrinsics
        print(f"(truth: fx {t.fx} fy {t.fy} cx {t.cx} cy {t.cy}: focal off by {100 * (intr.fx / t.fx - 1):+.2f} %)")
    return 0


def _hand_eye(args) -> int:
    import numpy as np

    from calibration.board import calibrate_hand_eye, calibrate_intrinsics
    from calibration.laser_line import CalibrationRefused
    from drivers.camera_calibration import load_intrinsics
    from servo.geometry import rotation_error_deg, thetau_from_rotation

    try:
        views, flanges, _, world = _sim_views(args.scenario, args.views, args.seed)
        size = (world.camera.intrinsics.width, world.camera.intrinsics.height)
        intr = load_intrinsics(args.intrinsics) if args.intrinsics else calibrate_intrinsics(views, size)[0]
        X, rep = calibrate_hand_eye(flanges, views, intr, method=args.method)
    except (CalibrationRefused, ValueError) as exc:
        print(f"calibration refused: {exc}", file=sys.stderr)
        return 1
    tu = np.degrees(thetau_from_rotation(X[:3, :3]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("# T_flange_camera, servocell calibrate hand-eye (" + args.method + ")\n[hand_eye]\n"
                        f"translation = [{X[0, 3]:.6f}, {X[1, 3]:.6f}, {X[2, 3]:.6f}]   # m\n"
                        f"rotation_deg = [{tu[0]:.5f}, {tu[1]:.5f}, {tu[2]:.5f}]   # theta-u\n")
    print(f"T_flange_camera: t = {np.round(X[:3, 3] * 1000, 2).tolist()} mm, theta-u = {np.round(tu, 3).tolist()} deg "
          f"({rep['views']} views, rotations spread {rep['rotation_spread_deg']:.0f} deg) -> {args.out}")
    for name, m in rep["methods"].items():
        print(f"  {name:10s} board pose spread in the base frame: {m['board_spread_m'] * 1000:.2f} mm, "
              f"{m['board_spread_deg']:.3f} deg")
    T = world.T_flange_camera
    print(f"(truth: off by {np.linalg.norm(X[:3, 3] - T[:3, 3]) * 1000:.2f} mm, {rotation_error_deg(X[:3, :3], T[:3, :3]):.3f} deg)")
    return 0
