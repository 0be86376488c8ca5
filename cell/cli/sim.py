"""``servocell sim ...``: closed loops in the simulated workcell.

    servocell sim points --scenario generic_displacement --json out/run.json --plot out/run.png
    servocell sim list
"""

from __future__ import annotations

import argparse
import logging
import sys

from servocell.cell.cli import sim_lines
from servocell.cell.cli.args import add_output, add_quiet, add_seed, vector
from servocell.cell.cli.closed_loop import finish, run_and_write
from servocell.cell.loops.plots import plot_points_run
from servocell.servo.params import TwoHalfDParams

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    law = TwoHalfDParams()  # the law's defaults
    sim = subparsers.add_parser("sim", description="Closed loops on rendered images: render -> track -> estimate -> "
                                            "control -> move the simulated arm. Ground truth is used only for the summary.")
    sub = sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    sub.add_parser("list", help="list the shipped scenarios").set_defaults(func=_list)

    pts = sub.add_parser("points", help="2 1/2 D visual servoing from points (Malis & Chaumette)",
                         description="2 1/2 D visual servoing from the marks of a scene, with the HL (or VP / EL) "
                                     "displacement estimate, coarse calibration and a rough Z*.")
    pts.add_argument("--scenario", default="generic_displacement",
                     help="scenario name (see `servocell sim list`) or a TOML file (default generic_displacement)")
    pts.add_argument("--start-translation", type=vector("X,Y,Z"), metavar="X,Y,Z",
                     help="start camera centre in the goal camera frame, m (overrides the scenario)")
    pts.add_argument("--start-rotation-deg", type=vector("RX,RY,RZ"), metavar="RX,RY,RZ",
                     help="start camera orientation in the goal frame, theta-u in degrees (overrides the scenario)")
    pts.add_argument("--focal-error", type=float, default=20.0, metavar="PCT",
                     help="coarse calibration: focal length off by PCT %% (default 20); the principal point is "
                          "always taken at the image centre")
    pts.add_argument("--zstar", type=float, default=law.z_star_hat, metavar="Z",
                     help=f"operator's guess of the reference point's depth at the goal, m (default {law.z_star_hat})")
    pts.add_argument("--method", choices=["hl", "vp", "el"], default=law.method,
                     help=f"displacement estimator (default {law.method})")
    pts.add_argument("--refine", action=argparse.BooleanOptionalAction, default=law.refine,
                     help="the ML refinement of servo.refine after the displacement estimate; --no-refine: the "
                          f"paper's linear estimate only (default: {'--refine' if law.refine else '--no-refine'})")
    pts.add_argument("--feature-noise", type=float, default=0.2, metavar="PX",
                     help="Gaussian noise added to the measured mark centroids, px (default 0.2)")
    add_seed(pts, "image and feature noise")
    pts.add_argument("--max-iterations", type=int, default=1500, help="frame limit (default 1500 = 25 s at 60 Hz)")
    pts.add_argument("--matching", choices=["track", "static"], default="track",
                     help="how marks are matched to the taught ones: 'track' follows them while the arm moves "
                          "from the goal to the start (default), 'static' matches the start image directly")
    add_output(pts, "--json", "write the JSON summary here", required=True)
    add_output(pts, "--plot", "write the plots (velocities, estimates, image trajectories)")
    add_quiet(pts)
    pts.set_defaults(func=_points)

    sim_lines.add_parser(sub)


def _list(args) -> int:
    from servocell.sim.scenario import list_scenarios, load_scenario  # OpenCV

    for name in list_scenarios():
        sc = load_scenario(name)
        print(f"{name:28s} {sc.scene:20s} {sc.description}")
    return 0


def _points(args) -> int:
    from servocell.cell.loops.points import PointsRunConfig, run_points  # OpenCV

    if not 0.05 <= args.zstar <= 5.0:
        print(f"--zstar must be in metres, between 0.05 and 5 (got {args.zstar})", file=sys.stderr)
        return 2
    if args.feature_noise < 0:
        print("--feature-noise must be >= 0", file=sys.stderr)
        return 2
    cfg = PointsRunConfig(scenario=args.scenario, start_translation=args.start_translation,
                          start_rotation_deg=args.start_rotation_deg, focal_error_pct=args.focal_error,
                          z_star=args.zstar, method=args.method, refine=args.refine, seed=args.seed,
                          max_iterations=args.max_iterations, matching=args.matching,
                          feature_noise_px=args.feature_noise)

    def progress(it, fe, cmd):
        if not args.quiet:
            log.info(f"  frame {it:5d}  true feature error {fe:8.2f} px  |v| {float((cmd.twist[:3] ** 2).sum() ** 0.5):.4f} m/s"
                     f"  |w| {float((cmd.twist[3:] ** 2).sum() ** 0.5):.4f} rad/s  {cmd.status.value}")

    res, code = run_and_write("points", run_points, cfg, progress, args.json)
    if res is None:
        return code
    s = res.summary
    return finish(res, f"{'converged' if s['converged'] else 'NOT converged'} after {s['iterations']} frames: "
                  f"feature error {s['final_feature_error_px']:.3f} px, translation {s['final_translation_error_m'] * 1000:.1f} mm, "
                  f"rotation {s['final_rotation_error_deg']:.2f} deg, all marks visible: {s['all_visible']} "
                  f"(closest to the border {s['min_border_distance_px']:.0f} px) -> {args.json}",
                  plot_points_run, args.plot)
