"""Visual servoing from lines ([AEH01]) on rendered images: the issue's scenarios, one table.

    /work/venv/bin/python bench/servo_lines.py                 # all rows, 2 worker processes
    /work/venv/bin/python bench/servo_lines.py --rows sequential,simultaneous --plots docs/servo_lines
    /work/venv/bin/python bench/servo_lines.py --sweep         # complex motion: which gains keep it in view

Each row is one `servocell sim lines` run (cell.sim_lines.run_lines): the errors are ground truth
at the end (orientation: sum of the angles between u_i and u_i*; image: sum |h_i - h_i*|; laser:
s - s* in px; translation / rotation of the camera against the goal; "along view line" is what is
left without depth control). "in view": the junction and at least half of every edge stayed in the
image all along ("min edge in view": the smallest fraction of an edge seen); "2/3 in view": the
stricter check of tests/test_sim_scenario.py (junction and the point 10 cm along every 15 cm edge),
"border": their closest approach to the image border (px, negative: outside).
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


ROWS = {
    # name: (scenario, activation, laser, mu_u, mu_h)
    "sequential": ("lines_laser_generic", "sequential", True, 0.5, 0.5),
    "simultaneous": ("lines_laser_generic", "simultaneous", True, 0.5, 0.5),
    "pure_translation": ("lines_pure_translation", "simultaneous", False, 0.5, 0.5),
    "pure_translation_laser": ("lines_pure_translation", "simultaneous", True, 0.5, 0.5),
    "pure_rotation": ("lines_pure_rotation", "simultaneous", False, 0.5, 0.5),
    "pure_rotation_laser": ("lines_pure_rotation", "simultaneous", True, 0.5, 0.5),
    "complex_motion_default": ("lines_complex_motion", "simultaneous", False, 0.5, 0.5),
    "complex_motion": ("lines_complex_motion", "simultaneous", False, 0.25, 0.5, {"max_linear_speed": 0.25, "ramp_s": 2.0}),
    "complex_motion_laser": ("lines_complex_motion", "simultaneous", True, 0.25, 0.5,
                             {"max_linear_speed": 0.25, "ramp_s": 2.0}),
}
SWEEP = [(0.5, 0.5, {}), (0.4, 0.5, {}), (0.25, 0.5, {}), (0.1, 0.5, {}), (0.5, 1.0, {}), (1.0, 0.5, {}),
         (0.25, 0.5, {"max_linear_speed": 0.25}), (0.25, 0.5, {"max_linear_speed": 0.25, "ramp_s": 0.3}),
         (0.25, 0.5, {"max_linear_speed": 0.25, "ramp_s": 2.0}), (0.5, 0.5, {"ramp_s": 3.0})]


def _run(job):
    name, (scenario, activation, laser, mu_u, mu_h, *extra), plots = job
    extra = extra[0] if extra else {}
    from servocell.cell.loops.lines import LinesRunConfig, run_lines

    try:
        res = run_lines(LinesRunConfig(scenario=scenario, activation=activation, use_laser=laser, mu_u=mu_u,
                                       mu_h=mu_h, max_iterations=2400, **extra))
    except RuntimeError as exc:
        return name, {"error": str(exc), "scenario": scenario, "activation": activation, "laser": laser,
                      "gains": {"mu_u": mu_u, "mu_h": mu_h}}
    if plots:
        from servocell.cell.loops.plots_lines import plot_lines_run

        plot_lines_run(res, Path(plots) / f"{name}.png")
    s = res.summary
    s.pop("events", None)
    s["extra"] = extra
    return name, s


def _fmt(v, f):
    return "n/a" if v is None else format(v, f)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", help=f"comma-separated subset of {','.join(ROWS)}")
    ap.add_argument("--sweep", action="store_true", help="complex motion with several (mu_u, mu_h) instead")
    ap.add_argument("--plots", type=Path, help="write one PNG per row into this folder")
    ap.add_argument("--json", type=Path, help="write all summaries here")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    if args.sweep:
        from servocell.servo.params import LineLawParams

        law = LineLawParams()
        jobs = [(f"complex_mu_u{u}_mu_h{h}_vmax{e.get('max_linear_speed', law.max_linear_speed)}"
                 f"_ramp{e.get('ramp_s', law.ramp_s)}",
                 ("lines_complex_motion", "simultaneous", False, u, h, e), args.plots) for u, h, e in SWEEP]
    else:
        names = args.rows.split(",") if args.rows else list(ROWS)
        bad = [n for n in names if n not in ROWS]
        if bad:
            ap.error(f"unknown rows {bad}; choose from {list(ROWS)}")
        jobs = [(n, ROWS[n], args.plots) for n in names]
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as ex:
        results = dict(ex.map(_run, jobs))
    print("| run | scenario | activation | laser | mu_u | mu_h | converged | frames | orientation (deg) | "
          "image lines | laser (px) | translation (mm) | along view line (mm) | rotation (deg) | in view | min edge in view | 2/3 in view | border (px) |")
    print("|" + "---|" * 18)
    for name, s in results.items():
        if "error" in s:
            print(f"| {name} | {s['scenario']} | {s['activation']} | {s['laser']} | {s['gains']['mu_u']} | "
                  f"{s['gains']['mu_h']} | error: {s['error']} |" + " |" * 11)
            continue
        t_mm = s["final_translation_error_m"] * 1000
        off = s["final_translation_error_off_view_line_m"] * 1000
        along = (max(t_mm ** 2 - off ** 2, 0.0)) ** 0.5
        print(f"| {name} | {s['scenario']} | {s['activation']} | {s['laser']} | {s['gains']['mu_u']} | "
              f"{s['gains']['mu_h']} | {s['converged']} | {s['iterations']} | {s['final_orientation_error_deg']:.3f} | "
              f"{s['final_image_line_error']:.1e} | {_fmt(s['final_laser_error_px'], '.2f')} | {t_mm:.1f} | "
              f"{along:.1f} | {s['final_rotation_error_deg']:.3f} | {s['all_visible']} | {s['min_edge_fraction_in_view']:.2f} | "
              f"{s['two_thirds_of_every_edge_in_view']} | {s['min_border_distance_px']:.0f} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
