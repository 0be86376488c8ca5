"""``servocell calibrate ...``: calibration procedures.

On a cell (``--config FILE``: the cell's real drivers, cell.devices.open_devices; a ``[sim]`` config
runs them against the emulators, and ``--scenario`` then replaces its scenario)::

    servocell calibrate camera     --config deploy/workcell.example.toml --out camera.yaml --plot camera.png
    servocell calibrate hand-eye   --config deploy/workcell.example.toml --out hand_eye.toml --plot hand_eye.png
    servocell calibrate laser-line --config deploy/workcell.example.toml --out laser_line.toml --plot laser_line.png

In the simulated world in this process (``--scenario`` alone), or from images (``--images DIR``)::

    servocell calibrate laser-line --scenario lines_laser_generic --out laser_line.toml --plot laser_line.png
    servocell calibrate laser-line --scenario lines_laser_generic --check laser_line.toml

Exit codes: 0 done, 1 calibration refused (the reason printed), 2 bad input.
"""

from __future__ import annotations

import logging
import re
import sys
from pathlib import Path

import numpy as np

from servocell.calibration.errors import CalibrationRefused
from servocell.calibration.laser_line import (check_laser_line, collect_spots, default_plan,
                                              fit_laser_line, load_laser_line, max_distance_over_image, plot_fit,
                                              save_laser_line)
from servocell.cell.cli.args import add_config, add_output, add_seed, load_cell_config
from servocell.cell.config import ConfigError
from servocell.calibration.motion import in_workspace
from servocell.drivers.camera_calibration import load_intrinsics, save_intrinsics
from servocell.servo.geometry import T_from_ur_pose, invert_T, rotation_error_deg, thetau_from_rotation

log = logging.getLogger(__name__)

DEFAULT_BOARD = "7x5:0.03:0.7:DICT_4X4_50"
INTRINSICS_FORMATS = ("opencv", "ros", "both")
FORMAT_NAMES = {"opencv": "OpenCV", "ros": "ROS camera_info", "toml": "TOML", "json": "JSON"}


def _source_args(p, what: str) -> None:
    add_config(p, help="drive this cell (its real drivers; a [sim] config runs them against the emulators)")
    p.add_argument("--scenario", help=f"without --config: the simulated world in this process ({what}); with a [sim] "
                                      "--config: replaces the config's scenario")


def _motion_args(p) -> None:
    p.add_argument("--speed", type=float, help="--config: TCP speed between poses, m/s (default: the arm's limit)")
    p.add_argument("--angular-speed", type=float, help="--config: rad/s (default: the arm's limit)")
    p.add_argument("--max-tilt", type=float, default=45.0,
                   help="--config: tilt of the views about the board's centre, deg (default 45)")
    p.add_argument("--plan", choices=["two-stage", "guess"], default="two-stage",
                   help="--config: 'two-stage' (default; from 16 views): half of the views planned with the guessed "
                        "camera pose on the TCP, then a first hand-eye and intrinsics from them plan the rest about the "
                        "board's centre and towards the image's edges and corners; 'guess': all of them with the guess")


def register(subparsers) -> None:
    cal = subparsers.add_parser("calibrate", description="Calibration procedures. They move the arm within the limits of the cell's "
                                            "configuration. Order on a new cell: camera, hand-eye, laser-line.")
    sub = cal.add_subparsers(dest="calibrate_command", metavar="WHAT")
    ll = sub.add_parser("laser-line", help="the laser spot's epipolar line in the image ([AEH01] Remark 3)",
                        description="Moves the camera along its view direction (with small lateral and rotational "
                                    "excursions), detects the laser spot in every frame and fits the line robustly. "
                                    "Refuses to write a poorly conditioned calibration. On a cell the camera moves "
                                    "with the configured hand-eye ([arm] hand_eye), from where the operator put it: "
                                    "the beam on a surface in view, the target ahead.")
    _source_args(ll, "a scenario with a [laser] section, e.g. lines_laser_generic")
    add_output(ll, "--out", "write the calibration here (TOML)", metavar="OUT.toml")
    ll.add_argument("--check", type=Path, help="verify this existing calibration against fresh spots instead")
    add_output(ll, "--plot", "PNG of the spots, the fitted line and the residuals")
    ll.add_argument("--approach", type=float, default=0.35, help="travel towards the target first, m (default 0.35)")
    ll.add_argument("--retreat", type=float, default=0.3, help="then away from it past the start, m (default 0.3)")
    ll.add_argument("--speed", type=float, default=0.05, help="m/s (default 0.05)")
    ll.add_argument("--spot-noise", type=float, default=0.0, help="simulation: noise added to the spot, px")
    add_seed(ll, "simulation: that noise", default=0)
    ll.set_defaults(func=_laser_line)

    cam = sub.add_parser("camera", help="camera intrinsics and distortion from a ChArUco board",
                         description="Intrinsics from views of a ChArUco board: on a cell the arm visits poses around "
                                     "the board in front of the camera's start pose; or from a folder of images. "
                                     "Prints the coverage of the image by corners and the reprojection error; writes "
                                     "an OpenCV YAML file and a ROS camera_info YAML next to it (--format).")
    _source_args(cam, "a scenario with a charuco board, e.g. calibration_board")
    cam.add_argument("--images", type=Path, help="a folder of images (png, jpg) of the board")
    cam.add_argument("--board", default=None,
                     help="squares_x x squares_y : square side (m) : marker ratio : dictionary (default "
                          f"{DEFAULT_BOARD}; a simulated cell uses its scenario's board)")
    cam.add_argument("--views", type=int, help="poses to visit (default 60 with --scenario, 40 with --config); "
                                               "--manual: views to keep (default 25)")
    add_seed(cam, "the random poses", default=0)
    add_output(cam, "--out", "calibration file (.yaml, .xml, .toml or .json)", required=True)
    cam.add_argument("--format", choices=INTRINSICS_FORMATS, default=None,
                     help="a .yaml --out: 'opencv' (cv2.FileStorage, OpenCV's calibration sample), 'ros' (ROS "
                          "camera_info: camera_name, distortion_model, R, P), or 'both' (the default for .yaml: the "
                          "OpenCV file at --out and the ROS one beside it, OUT.ros.yaml); .xml is OpenCV's, "
                          ".toml / .json servocell's plain table. Every file is written whole or not at all")
    add_output(cam, "--plot", "PNG of the reprojection error per view and the coverage")
    cam.add_argument("--manual", action="store_true",
                     help="--config (a real cell): the arm stays still and you move the board in front of the camera; "
                          "a frame is kept every --every seconds when the board is seen in a new view, until --views")
    cam.add_argument("--every", type=float, default=1.0, help="--manual: seconds between kept frames (default 1)")
    cam.add_argument("--duration", type=float, default=300.0, help="--manual: give up after this many seconds (default 300)")
    _motion_args(cam)
    cam.set_defaults(func=_camera)

    he = sub.add_parser("hand-eye", help="eye-in-hand transform T_flange_camera (cv2.calibrateHandEye)",
                        description="The arm visits poses around the board; the board pose in each view and the "
                                    "flange poses (the TCP's, less the configured [arm] tcp_offset) give "
                                    "T_flange_camera. Every OpenCV method is run and compared.")
    _source_args(he, "a scenario with a charuco board, e.g. calibration_board")
    he.add_argument("--intrinsics", type=Path, help="camera calibration file (default: the config's [camera] "
                                                    "intrinsics, else calibrated from the same views)")
    he.add_argument("--board", default=None, help=f"as for camera (default {DEFAULT_BOARD})")
    he.add_argument("--method", default="park", choices=["tsai", "park", "horaud", "andreff", "daniilidis"])
    he.add_argument("--views", type=int, help="poses to visit (default 60 with --scenario, 40 with --config)")
    add_seed(he, "the random poses", default=0)
    add_output(he, "--out", "write T_flange_camera here (TOML)", required=True, metavar="OUT.toml")
    add_output(he, "--plot", "PNG of the residual per view and the methods compared")
    _motion_args(he)
    he.set_defaults(func=_hand_eye)


class _Bar:
    """A progress bar on stderr, drawn when this module logs at INFO (--log-level): ``bar(fraction,
    note)``; ``bar.warn(text)`` logs a warning under it; ``bar.done()`` ends its line."""

    def __init__(self, label: str, width: int = 30) -> None:
        self.label, self.width, self.last = label, width, None

    def __call__(self, frac: float, note: str = "") -> None:
        n = int(max(0.0, min(1.0, frac)) * self.width)
        if (n, note) != self.last and log.isEnabledFor(logging.INFO):
            self.last = (n, note)
            print(f"\r  {self.label} [{'#' * n}{'.' * (self.width - n)}] {frac:4.0%} {note}", end="",
                  file=sys.stderr, flush=True)

    def warn(self, text: str) -> None:
        self.done()
        log.warning(text)

    def done(self) -> None:
        if self.last is not None:
            print(file=sys.stderr)
            self.last = None


class _BadInput(Exception):
    """Exit code 2 with this message."""


def _refused(exc) -> int:
    print(f"\ncalibration refused: {exc}", file=sys.stderr)
    return 1


def _cell_config(args):
    """The --config file, with --scenario replacing its [sim] scenario."""
    try:
        cfg = load_cell_config(args.config)
    except ConfigError as exc:
        raise _BadInput(str(exc)) from None
    if args.scenario:
        if cfg.sim is None:
            raise _BadInput(f"{args.config}: --scenario replaces the [sim] scenario, and this is a real cell (no [sim])")
        cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"scenario": args.scenario})})
    return cfg


def _check_scenario(cfg, need: str) -> None:
    """A [sim] cell's scenario must have what the procedure needs ("laser" or "board"), checked
    before anything is started."""
    from servocell.sim.scenario import ScenarioError, load_scenario  # OpenCV

    if cfg.sim is None:
        return
    try:
        sc = load_scenario(cfg.sim.scenario)
        faces = sc.load_scene().faces
    except (ScenarioError, FileNotFoundError, ValueError) as exc:
        raise _BadInput(f"{cfg.source}: sim.scenario: {exc}") from None
    if need == "laser" and sc.laser is None:
        raise _BadInput(f"scenario {cfg.sim.scenario} has no [laser]: its camera draws no spot")
    if need == "board" and not any(f.texture is not None and f.texture.kind == "charuco" for f in faces):
        raise _BadInput(f"scenario {cfg.sim.scenario} has no charuco board")


def _open_devices(cfg, **kw):
    """cell.devices.open_devices; a device that cannot be opened is bad input, named."""
    from servocell.cell.devices import open_devices  # OpenCV, Zenoh: the drivers

    try:
        return open_devices(cfg, **kw)
    except ConfigError as exc:
        raise _BadInput(str(exc)) from None
    except (RuntimeError, OSError, ValueError) as exc:
        raise _BadInput(f"{cfg.source}: cannot open the cell's devices: {exc}") from None


def _run(fn, args) -> int:
    try:
        return fn(args)
    except _BadInput as exc:
        print(f"\ncalibrate {args.calibrate_command}: {exc}", file=sys.stderr)
        return 2
    except CalibrationRefused as exc:
        return _refused(exc)


# --- laser line -------------------------------------------------------------------------------


def _laser_line(args) -> int:
    if not args.config and not args.scenario:
        print("calibrate laser-line: give --config FILE (a cell) or --scenario NAME (the simulated world)", file=sys.stderr)
        return 2
    if not args.out and not args.check:
        print("give --out FILE to calibrate, or --check FILE to verify a calibration", file=sys.stderr)
        return 2
    return _run(_laser_line_config if args.config else _laser_line_scenario, args)


def _laser_line_scenario(args) -> int:
    from servocell.sim.scenario import ScenarioError, build_world  # OpenCV

    try:
        world = build_world(args.scenario)
    except (ScenarioError, FileNotFoundError) as exc:
        raise _BadInput(str(exc)) from None
    if world.laser is None:
        raise _BadInput(f"scenario {args.scenario} has no [laser]")
    bar = _Bar("collecting spots")
    try:
        spots, retreat = collect_spots(world.arm, world.camera, world.laser,
                                       default_plan(args.approach, args.retreat, args.speed), args.spot_noise,
                                       rng=np.random.default_rng(args.seed), progress=bar)
    finally:
        bar.done()
    true_line = world.truth().laser.epipolar_line
    size = (world.camera.intrinsics.width, world.camera.intrinsics.height)
    return _laser_line_result(args, spots, retreat, f"scenario {args.scenario}", true_line, size)


def _laser_line_config(args) -> int:
    from servocell.calibration.live import laser_off_check, paced  # OpenCV

    cfg = _cell_config(args)
    if cfg.sim is None and cfg.laser is None:
        raise _BadInput(f"{args.config}: [laser]: laser-line needs the laser's serial port")
    if cfg.sim is None and args.spot_noise:
        raise _BadInput("--spot-noise adds noise to simulated spots: not on a real cell")
    _check_scenario(cfg, "laser")
    with _open_devices(cfg, laser=True) as dev:
        world = dev.truth.get("world")
        if dev.laser is None:
            raise _BadInput(f"{args.config}: no laser (sim.emulate_laser = false?)")
        camera = paced(dev.camera)
        ref = laser_off_check(camera, dev.laser)
        log.info(f"laser spot at ({ref['spot_px'][0]:.1f}, {ref['spot_px'][1]:.1f}) px, contrast {ref['contrast_on']:.0f} "
                 f"(brightest spot with the laser off: {ref['contrast_off']:.0f})")
        bar = _Bar("collecting spots")
        try:
            spots, retreat = collect_spots(dev.arm, camera, dev.laser,
                                           default_plan(args.approach, args.retreat, args.speed), args.spot_noise,
                                           rng=np.random.default_rng(args.seed), progress=bar, log=bar.warn)
        finally:
            bar.done()
        true_line = world.truth().laser.epipolar_line if world is not None else None
        f = camera.read(1.0)
        size = (f.width, f.height) if f is not None else None
    return _laser_line_result(args, spots, retreat, f"cell {cfg.cell.name} ({args.config})", true_line, size)


def _laser_line_result(args, spots, retreat, source: str, true_line=None, size=None) -> int:
    if args.check:
        res = check_laser_line(load_laser_line(args.check), spots)
        print(f"{args.check}: {res['spots']} fresh spots, rms {res['rms_px']:.3f} px, max {res['max_px']:.3f} px: "
              f"{'OK' if res['ok'] else 'FAILED: recalibrate'}")
        return 0 if res["ok"] else 1
    fit = fit_laser_line(spots, retreat)
    n = int(sum(1 for s in spots if s[0] == s[0]))
    save_laser_line(args.out, fit, n, source)
    ll = fit.laser_line
    print(f"line {ll.line[0]:.5f} u + {ll.line[1]:.5f} v + {ll.line[2]:.3f} = 0; {int(fit.inliers.sum())}/{n} inliers, "
          f"rms {fit.rms_px:.3f} px, s in [{fit.s_range_px[0]:.1f}, {fit.s_range_px[1]:.1f}] px -> {args.out}")
    if true_line is not None and size is not None:
        print(f"(truth: the fitted line is within {max_distance_over_image(ll, true_line, *size):.3f} px of the "
              "ray's image over the whole image)")
    if args.plot:
        plot_fit(fit, spots, args.plot)
        print(f"plot -> {args.plot}")
    return 0


# --- board views (camera, hand-eye) ------------------------------------------------------------


def _parse_board(text: str):
    from servocell.calibration.board import make_board  # OpenCV

    try:
        sq, side, ratio, dictionary = text.split(":")
        sx, sy = (int(v) for v in sq.lower().split("x"))
        return make_board((sx, sy), float(side), float(ratio), dictionary)
    except (ValueError, AttributeError) as exc:
        raise _BadInput(f"--board {text!r}: expected e.g. {DEFAULT_BOARD} ({exc})") from None


def _sim_board(world, scenario: str):
    from servocell.sim.camera import charuco_board  # OpenCV

    faces = [f for f in world.scene.faces if f.texture is not None and f.texture.kind == "charuco"]
    if not faces:
        raise _BadInput(f"scenario {scenario} has no charuco board")
    return charuco_board(faces[0].texture)


def _sim_views(scenario: str, n: int, seed: int):
    from servocell.sim.calibration_views import sim_views  # OpenCV

    bar = _Bar("visiting poses")
    try:
        views, flanges, board, world = sim_views(scenario, n, seed, progress=bar)
    except (ValueError, FileNotFoundError) as exc:
        raise _BadInput(str(exc)) from None
    finally:
        bar.done()
    return views, flanges, world


def _tcp_camera_guess(cfg):
    """Where the poses assume the camera is on the TCP: the configured hand-eye when recalibrating,
    else (no file yet) the TCP frame itself: the views pivot on the TCP's z axis."""
    from servocell.cell.devices import real_T_tcp_camera  # OpenCV, Zenoh: the drivers

    try:
        X = real_T_tcp_camera(cfg, required=False)
    except ConfigError as exc:
        if "no such hand-eye file" not in str(exc):
            raise _BadInput(str(exc)) from None
        X = None
    if X is None:
        log.info("no hand-eye calibration yet: the views pivot about the TCP's z axis")
        return np.eye(4)
    return X


def _cell_views(args, cfg, dev):
    """The arm visits --views poses around the board seen from the start pose: BoardData."""
    from servocell.calibration.board import detect_board  # OpenCV
    from servocell.calibration.live import board_distance, board_poses, board_views, fresh_frame, guess_intrinsics, paced  # OpenCV

    world = dev.truth.get("world")
    if world is not None:
        if args.board:
            raise _BadInput("--board: a simulated cell shows its scenario's board")
        board = _sim_board(world, cfg.sim.scenario)
    else:
        board = _parse_board(args.board or DEFAULT_BOARD)
    camera = paced(dev.camera)
    f = fresh_frame(camera)
    v0 = detect_board(f.mono(), board)
    if v0 is None:
        raise CalibrationRefused("the board is not in view at the start pose: jog the arm so that the camera sees the "
                                 "whole board, about at the working distance (is --board right?)")
    d = board_distance(v0, board, guess_intrinsics(camera, f.width, f.height))
    X0 = _tcp_camera_guess(cfg) if world is None else np.eye(4)
    n = args.views or 40
    T_start = dev.arm.state().T_base_tcp
    rng = np.random.default_rng(args.seed)
    targets = board_poses(n, T_start, d, X0, rng, max_tilt_deg=args.max_tilt)
    n1 = _first_stage_views(n, args.plan)
    log.info(f"board seen at {d:.3f} m from the start pose; visiting {n} poses"
             + (f", the first {n1} planned with the guessed camera pose" if n1 < n else ""))
    move = {k: v for k, v in (("max_linear_speed", args.speed), ("max_angular_speed", args.angular_speed)) if v}
    bar = _Bar("visiting poses")
    try:
        data = board_views(dev.arm, camera, board, targets[:n1], progress=bar, log=bar.warn, **move)
    finally:
        bar.done()
    if n1 < n:
        rest, note = _second_stage(args, cfg, dev, board, data, T_start, rng, n - n1)
        log.info(note)
        if rest is None:
            rest = targets[n1:]
        bar = _Bar("visiting poses")
        try:
            more = board_views(dev.arm, camera, board, rest, progress=bar, log=bar.warn, **move)
        finally:
            bar.done()
        data.views += more.views
        data.T_base_tcp += more.T_base_tcp
        data.skipped += [(k + n1, why) for k, why in more.skipped]
        data.size = more.size if more.size != (0, 0) else data.size
    for k, why in data.skipped:
        log.info(f"  pose {k + 1}: skipped: {why}")
    log.info(f"{data.seen} of {n} views show the board")
    _print_coverage_fraction(data.views, data.size)
    return data


def _first_stage_views(n: int, plan: str) -> int:
    """--plan two-stage: half of the views (at least 10, enough for a first intrinsics and hand-eye)
    when 6 or more are left for the second stage (16 views or more), else all of them. (Over 40
    simulated seeds of 40 views, a first third gave a principal point 0.88 px rms off the truth,
    against 0.75 px with the guess alone; a first half 0.78 px, the coverage 93 % against 85 %.)"""
    n1 = max(10, -(-n // 2))
    return n1 if plan == "two-stage" and n - n1 >= 6 else n


def _second_stage(args, cfg, dev, board, data, T_start, rng, m: int):
    """The rest of the views planned with a first estimate from the first views: (TCP targets, the log
    line), or (None, why) when the estimate cannot be made or looks absurd (the original plan is kept)."""
    import cv2  # OpenCV

    from servocell.calibration.live import aimed_board_poses, rough_hand_eye  # OpenCV

    keep = f"keeping the original plan for the last {m} views"
    try:
        intr, whence = _intrinsics_for(args, cfg, dev, data.views, data.size, rough=True)
        if not (0 < intr.cx < data.size[0] and 0 < intr.cy < data.size[1] and 0.8 < intr.fx / intr.fy < 1.25):
            return None, (f"first intrinsics ({whence}) look wrong (fx {intr.fx:.0f} fy {intr.fy:.0f} cx {intr.cx:.0f} "
                          f"cy {intr.cy:.0f} px): {keep}")
        X, centre, _ = rough_hand_eye(data.T_base_tcp, data.views, intr, board)
    except (CalibrationRefused, np.linalg.LinAlgError, ValueError, cv2.error) as exc:
        return None, f"no first estimate from the {data.seen} views ({str(exc).strip()}): {keep}"
    targets = aimed_board_poses(m, T_start, centre, X, intr, board, rng, max_tilt_deg=args.max_tilt)
    if not any(in_workspace(dev.arm, T) for T in targets):
        return None, f"the views planned with the first estimate all put the TCP outside the workspace: {keep}"
    t_mm = np.round(X[:3, 3] * 1000, 1).tolist()
    return targets, (f"first estimate from {data.seen} views: T_tcp_camera t = {t_mm} mm, "
                     f"fx {intr.fx:.1f} fy {intr.fy:.1f} px ({whence}); the last {m} views pivot about the board's "
                     "centre and put it near the image's edges and corners")


def _print_coverage_fraction(views, size, grid=(8, 6)) -> float:
    """The share of a grid's cells over the image holding at least one corner (printed)."""
    from servocell.calibration.board import coverage  # OpenCV

    views = [v for v in views if v is not None]
    if not views:
        return 0.0
    frac = float((coverage(views, size, grid) > 0).mean())
    print(f"coverage: {100 * frac:.0f} % of the image's {grid[0]}x{grid[1]} cells hold a corner")
    return frac


def _manual_views(args, cfg):
    """--manual: only the camera is opened (the arm is not touched); a file source is read at the
    configured fps, as the device would deliver it."""
    from servocell.calibration.live import manual_views  # OpenCV
    from servocell.cell.devices import make_camera, real_camera_spec  # OpenCV, Zenoh: the drivers

    if cfg.sim is not None:
        raise _BadInput("--manual: someone moves the board in front of a real camera; a [sim] cell's board does not "
                        "move (drop --manual: the arm visits the poses)")
    spec = real_camera_spec(cfg)
    try:
        if spec["camera"] == "usb" and not str(spec["source"]).startswith("/dev/") and not str(spec["source"]).isdigit():
            from servocell.drivers.usb_camera import USBCamera  # OpenCV

            camera = USBCamera(spec["source"], name=spec["name"], fps=spec["fps"], encoding="mono8", pace=True)
        else:
            camera = make_camera(spec)
        camera.start()
    except (RuntimeError, OSError, ValueError) as exc:
        raise _BadInput(f"{cfg.source}: cannot open the camera: {exc}") from None
    n = args.views or 25
    print(f"move the board in front of the camera: {n} views, one every {args.every:g} s at most, "
          "each unlike the others (nearer, farther, tilted, in the image's corners)", file=sys.stderr)
    bar = _Bar("views")
    try:
        data = manual_views(camera, _parse_board(args.board or DEFAULT_BOARD), n, every_s=args.every,
                            duration_s=args.duration, progress=bar)
    finally:
        bar.done()
        camera.stop()
    log.info(f"{data.seen} views kept")
    return data


def _print_coverage(cov) -> None:
    print("corners per image cell (a 0 is a part of the image no view covered):\n"
          + "\n".join(" ".join(f"{c:5d}" for c in row) for row in cov))


def _camera(args) -> int:
    given = [a for a in ("images", "config") if getattr(args, a)] + (["scenario"] if args.scenario and not args.config else [])
    if len(given) != 1:
        print("calibrate camera: give one of --config FILE, --scenario NAME, --images DIR", file=sys.stderr)
        return 2
    if args.manual and not args.config:
        print("calibrate camera: --manual goes with --config FILE (the cell's camera)", file=sys.stderr)
        return 2
    try:
        args.outputs = intrinsics_outputs(args.out, args.format)  # checked before the arm moves
    except ValueError as exc:
        print(f"calibrate camera: {exc}", file=sys.stderr)
        return 2
    return _run(_camera_run, args)


def intrinsics_outputs(out: Path, fmt: str | None) -> list[tuple[Path, str]]:
    """The files ``calibrate camera --out OUT --format FMT`` writes: (path, save_intrinsics format)."""
    suffix = out.suffix.lower()
    if suffix in (".yaml", ".yml"):
        fmt = fmt or "both"
        if fmt == "both":
            return [(out, "opencv"), (out.with_suffix(".ros" + out.suffix), "ros")]
        return [(out, fmt)]
    if suffix == ".xml":
        if fmt in (None, "opencv"):
            return [(out, "opencv")]
        raise ValueError(f"--format {fmt}: a ROS camera_info file is YAML: give --out a .yaml name ({out} is XML)")
    if suffix in (".toml", ".json"):
        if fmt is not None:
            raise ValueError(f"--format {fmt} is for a .yaml --out ({out} is servocell's plain {suffix[1:].upper()} "
                             "table)")
        return [(out, suffix[1:])]
    raise ValueError(f"--out {out}: use a .yaml, .yml, .xml, .toml or .json name")


def _camera_run(args) -> int:
    import cv2  # OpenCV

    from servocell.calibration.board import calibrate_intrinsics, detect_board, plot_intrinsics  # OpenCV

    truth = cfg = None
    if args.config:
        cfg = _cell_config(args)
        if cfg.sim is None and cfg.camera is not None and cfg.camera.intrinsics:
            # the file being calibrated may not exist yet: the camera opens without it
            cfg = cfg.model_copy(update={"camera": cfg.camera.model_copy(update={"intrinsics": None})})
        if args.manual:
            data = _manual_views(args, cfg)
        else:
            _check_scenario(cfg, "board")
            with _open_devices(cfg, T_tcp_camera=np.eye(4), laser=False) as dev:
                data = _cell_views(args, cfg, dev)
                if dev.truth:
                    truth = dev.truth["world"].camera.intrinsics
        views, size = data.views, data.size
    elif args.scenario:
        views, _, world = _sim_views(args.scenario, args.views or 60, args.seed)
        truth = world.camera.intrinsics
        size = (truth.width, truth.height)
    else:
        board = _parse_board(args.board or DEFAULT_BOARD)
        if not args.images.is_dir():
            raise _BadInput(f"{args.images}: no such folder")
        files = sorted(p for p in args.images.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
        if not files:
            raise _BadInput(f"{args.images}: no images (png, jpg, bmp)")
        images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in files]
        bad = [p.name for p, im in zip(files, images) if im is None or im.shape != images[0].shape]
        if images[0] is None or bad:
            raise _BadInput(f"{args.images}: unreadable or of another size than the first: {', '.join(bad[:5])}")
        size = (images[0].shape[1], images[0].shape[0])
        bar = _Bar("detecting the board")
        views = []
        for k, im in enumerate(images):
            views.append(detect_board(im, board))
            bar((k + 1) / len(images), f"{sum(v is not None for v in views)} views")
        bar.done()
    intr, rep = calibrate_intrinsics(views, size)
    camera_name = re.sub(r"[^A-Za-z0-9_]", "_", cfg.camera.name if cfg is not None and cfg.camera is not None
                         else "camera") or "camera"
    written = []
    for path, fmt in args.outputs:
        save_intrinsics(path, intr, fmt=fmt, camera_name=camera_name)
        written.append(f"{path} ({FORMAT_NAMES[fmt]})")
    print(f"fx {intr.fx:.2f} fy {intr.fy:.2f} cx {intr.cx:.2f} cy {intr.cy:.2f} px, distortion "
          f"{[round(c, 5) for c in intr.distortion]}; {rep['views']} views, {rep['corners']} corners, "
          f"reprojection {rep['rms_px']:.3f} px rms (worst view {max(rep['per_view_rms_px']):.3f}) -> "
          + ", ".join(written))
    _print_coverage(rep["coverage"])
    if truth is not None:
        t = truth
        print(f"(truth: fx {t.fx} fy {t.fy} cx {t.cx} cy {t.cy}: focal off by {100 * (intr.fx / t.fx - 1):+.3f} % (fx), "
              f"{100 * (intr.fy / t.fy - 1):+.3f} % (fy), principal point by {intr.cx - t.cx:+.2f}, {intr.cy - t.cy:+.2f} px)")
    if args.plot:
        plot_intrinsics(rep, size, args.plot)
        print(f"plot -> {args.plot}")
    return 0


# --- hand-eye ----------------------------------------------------------------------------------


def _hand_eye(args) -> int:
    if not args.config and not args.scenario:
        print("calibrate hand-eye: give --config FILE (a cell) or --scenario NAME (the simulated world)", file=sys.stderr)
        return 2
    return _run(_hand_eye_run, args)


def _intrinsics_for(args, cfg, dev, views, size, rough: bool = False):
    """--intrinsics, else the config's [camera] intrinsics, else a real camera's own, else calibrated
    from these views (in simulation the camera's own are the truth: never used). ``rough``: a first
    estimate to plan views with (the calibration from few views, without its coverage refusal)."""
    from servocell.calibration.board import calibrate_intrinsics  # OpenCV

    path = getattr(args, "intrinsics", None) or (cfg.resolve(cfg.camera.intrinsics) if cfg is not None
                                                 and cfg.camera is not None and cfg.sim is None
                                                 and cfg.camera.intrinsics else None)
    if path is not None:
        try:
            return load_intrinsics(path), f"from {path}"
        except (OSError, ValueError) as exc:
            raise _BadInput(f"{path}: cannot read the intrinsics: {exc}") from None
    if dev is not None and not dev.truth:
        try:
            if dev.camera.intrinsics is not None:
                return dev.camera.intrinsics, "the camera's own"
        except AttributeError:
            pass
    if rough:
        intr = calibrate_intrinsics(views, size, min_views=6, min_coverage=0.0, max_rms_px=3.0)[0]
        return intr, "calibrated from them"
    return calibrate_intrinsics(views, size)[0], "calibrated from the same views"


def _hand_eye_run(args) -> int:
    from servocell.calibration.board import HAND_EYE_METHODS, calibrate_hand_eye, plot_hand_eye, save_hand_eye  # OpenCV

    if args.config:
        cfg = _cell_config(args)
        _check_scenario(cfg, "board")
        with _open_devices(cfg, T_tcp_camera=np.eye(4), laser=False) as dev:
            data = _cell_views(args, cfg, dev)
            truth = dev.truth.get("T_flange_camera")
            intr, whence = _intrinsics_for(args, cfg, dev, data.views, data.size)
        T_flange_tcp = T_from_ur_pose(cfg.arm.tcp_offset) if cfg.arm is not None else np.eye(4)
        flanges = [T @ invert_T(T_flange_tcp) for T in data.T_base_tcp]
        views, source = data.views, f"cell {cfg.cell.name}"
    else:
        views, flanges, world = _sim_views(args.scenario, args.views or 60, args.seed)
        truth = world.T_flange_camera
        size = (world.camera.intrinsics.width, world.camera.intrinsics.height)
        intr, whence = _intrinsics_for(args, None, None, views, size)
        source = f"scenario {args.scenario}"
    log.info(f"intrinsics: {whence}")
    X, rep = calibrate_hand_eye(flanges, views, intr, method=args.method)
    save_hand_eye(args.out, X, args.method, source)
    tu = np.degrees(thetau_from_rotation(X[:3, :3]))
    print(f"T_flange_camera: t = {np.round(X[:3, 3] * 1000, 2).tolist()} mm, theta-u = {np.round(tu, 3).tolist()} deg "
          f"({rep['views']} views, rotations spread {rep['rotation_spread_deg']:.0f} deg) -> {args.out}")
    errors = None
    if truth is not None:
        errors = {n: (float(np.linalg.norm(T[:3, 3] - truth[:3, 3])), rotation_error_deg(T[:3, :3], truth[:3, :3]))
                  for n, T in rep["all"].items()}
    for name in HAND_EYE_METHODS:
        m = rep["methods"][name]
        line = (f"  {name:10s} board pose spread in the base frame: {m['board_spread_m'] * 1000:.2f} mm, "
                f"{m['board_spread_deg']:.3f} deg")
        if errors:
            line += f"; off the truth by {errors[name][0] * 1000:.2f} mm, {errors[name][1]:.3f} deg"
        print(line + (" <-" if name == args.method else ""))
    if errors:
        print(f"(truth: {args.method} off by {errors[args.method][0] * 1000:.2f} mm, {errors[args.method][1]:.3f} deg)")
    if args.plot:
        plot_hand_eye(rep, args.plot, errors)
        print(f"plot -> {args.plot}")
    return 0
