"""``servocell sim lines ...``: visual servoing from lines ([AEH01]) closed-loop on rendered images.

    servocell sim lines --scenario lines_laser_generic --activation simultaneous --json out/l.json --plot out/l.png
"""

from __future__ import annotations

import argparse
import logging
import sys

from servocell.cell.cli.args import add_output, add_quiet, add_seed, vector
from servocell.cell.cli.closed_loop import finish, run_and_write
from servocell.cell.loops.plots_lines import plot_lines_run
from servocell.servo.params import LineLawParams

log = logging.getLogger(__name__)


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def add_parser(sub) -> None:
    law = LineLawParams()  # the law's defaults
    p = sub.add_parser("lines", help="visual servoing from lines with laser depth control (Andreff, Espiau & Horaud)",
                       description="Line alignment in binormalized Plücker coordinates on the orthogonal trihedron: "
                                   "moving-edges tracking, u_i from one image, rotation (43) + translation (49) "
                                   "+ laser depth (53), sequential or simultaneous activation.")
    p.add_argument("--scenario", default="lines_laser_generic",
                   help="scenario name or TOML file with a trihedron scene (default lines_laser_generic)")
    p.add_argument("--start-translation", type=vector("X,Y,Z"), metavar="X,Y,Z",
                   help="start camera centre in the goal camera frame, m (overrides the scenario)")
    p.add_argument("--start-rotation-deg", type=vector("RX,RY,RZ"), metavar="RX,RY,RZ",
                   help="start camera orientation in the goal frame, theta-u in degrees (overrides the scenario)")
    p.add_argument("--activation", choices=["sequential", "simultaneous"], default=None,
                   help="rotation then translation then depth (steps), or rotation + translation with a smooth "
                        f"transition and depth after the partial pose (default: the scenario's, else {law.activation})")
    p.add_argument("--no-laser", action="store_true", help="no depth control (the laser is switched off)")
    # the law's flags default to None: the scenario's [lines_law] value, else servo.params.LineLawParams'
    p.add_argument("--mu-u", type=_positive, help=f"rotation gain (default: the scenario's, else {law.mu_u})")
    p.add_argument("--mu-h", type=_positive, help=f"translation gain (default: the scenario's, else {law.mu_h})")
    p.add_argument("--mu-l", type=_positive, help=f"depth gain (default: the scenario's, else {law.mu_l})")
    p.add_argument("--max-linear-speed", type=_positive, metavar="M_S",
                   help=f"saturation of |v|, m/s (default: the scenario's, else {law.max_linear_speed})")
    p.add_argument("--ramp-s", type=_positive, metavar="S",
                   help="duration of the smooth transition (simultaneous activation), s (default: the scenario's, "
                        f"else {law.ramp_s})")
    p.add_argument("--translation-law", choices=["trihedron", "general"],
                   help=f"eq. (49) (depth independent) or eq. (47) with h_i = {law.h_hat} m (default: the scenario's, "
                        f"else {law.translation_law})")
    p.add_argument("--max-iterations", type=int, default=1500, help="frame limit (default 1500 = 25 s at 60 Hz)")
    add_seed(p, "image noise, the operator's clicks")
    add_output(p, "--json", "write the JSON summary here", required=True)
    add_output(p, "--plot", "write the plots (controls, errors, image trajectory)")
    add_quiet(p)
    p.set_defaults(func=_lines)


def _lines(args) -> int:
    from servocell.cell.loops.lines import LinesRunConfig, run_lines  # OpenCV

    if args.max_iterations < 1:
        print("--max-iterations must be >= 1", file=sys.stderr)
        return 2
    cfg = LinesRunConfig(scenario=args.scenario, start_translation=args.start_translation,
                         start_rotation_deg=args.start_rotation_deg, activation=args.activation,
                         use_laser=False if args.no_laser else None, mu_u=args.mu_u, mu_h=args.mu_h, mu_l=args.mu_l,
                         translation_law=args.translation_law, max_linear_speed=args.max_linear_speed,
                         ramp_s=args.ramp_s, max_iterations=args.max_iterations, seed=args.seed)

    def progress(it, h, cmd):
        if not args.quiet:
            le = h["true_laser_error_px"][-1]
            log.info(f"  frame {it:5d}  {h['phase'][-1]:11s} orientation {h['true_orientation_error_deg'][-1]:8.3f} deg"
                     f"  lines {h['true_image_error'][-1]:.2e}  laser {le:7.2f} px  {cmd.status.value}")

    res, code = run_and_write("lines", run_lines, cfg, progress, args.json)
    if res is None:
        return code
    s = res.summary
    le = s["final_laser_error_px"]
    return finish(res, f"{'converged' if s['converged'] else 'NOT converged'} after {s['iterations']} frames: orientation "
                  f"{s['final_orientation_error_deg']:.3f} deg, image lines {s['final_image_line_error']:.2e}, laser "
                  f"{'n/a' if le is None else f'{le:.2f} px'}, translation {s['final_translation_error_m'] * 1000:.1f} mm, "
                  f"rotation {s['final_rotation_error_deg']:.2f} deg, trihedron in view: {s['all_visible']} -> {args.json}",
                  plot_lines_run, args.plot)
