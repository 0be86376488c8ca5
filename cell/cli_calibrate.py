"""``servocell calibrate ...``: calibration procedures.

    servocell calibrate laser-line --scenario lines_laser_generic --out laser_line.toml --plot laser_line.png
    servocell calibrate laser-line --scenario lines_laser_generic --check laser_line.toml
"""

from __future__ import annotations

import sys
from pathlib import Path


def register(subparsers) -> None:
    cal = subparsers.add_parser("calibrate", help="calibrate the laser's epipolar line (camera and hand-eye: to come)",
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
