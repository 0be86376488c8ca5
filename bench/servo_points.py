#!/usr/bin/env python3
"""Reproduce section 6.2 of Malis & Chaumette: 2 1/2 D servoing closed-loop on rendered images.

Runs the paper's experiments as scenarios (pure rotation, pure translation with the epipole on a
reference point, generic displacement, planar object, the large displacement of Fig. 14) with coarse
calibration (focal +20 %, principal point at the image centre), Z* guessed 0.5 m (true about 0.6 m)
and Gaussian noise on the mark centroids; prints a table of the ground-truth outcome, and the
paper's comparison: the command's standard deviation over the last 20 iterations with VP and HL.

    python bench/servo_points.py                  # 0.2 px, HL with ML refinement, plus HL vs VP
    python bench/servo_points.py --noise 0.3 --no-refine
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


from servocell.cell.loops.points import PointsRunConfig, run_points  # noqa: E402

SCENARIOS = ("pure_rotation", "pure_translation", "generic_displacement", "planar", "large_displacement")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--noise", type=float, default=0.2, help="feature noise, px (default 0.2)")
    ap.add_argument("--no-refine", action="store_true", help="the paper's HL without the ML refinement")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("out/servo_points"), help="JSON and plots (default out/servo_points)")
    ap.add_argument("--no-compare", action="store_true", help="skip the HL / VP command-noise comparison")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = {}
    print("| scenario | converged | frames | feature error (px) | translation (mm) | rotation (deg) | all visible | closest to border (px) |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.scenarios.split(","):
        res = run_points(PointsRunConfig(scenario=name, feature_noise_px=args.noise, refine=not args.no_refine,
                                         seed=args.seed))
        s = res.summary
        rows[name] = s
        from servocell.cell.loops.plots import plot_points_run

        plot_points_run(res, args.out / f"{name}.png")
        print(f"| {name} | {s['converged']} | {s['iterations']} | {s['final_feature_error_px']:.3f} | "
              f"{s['final_translation_error_m'] * 1000:.2f} | {s['final_rotation_error_deg']:.3f} | {s['all_visible']} | "
              f"{s['min_border_distance_px']:.0f} |", flush=True)
    out = {"noise_px": args.noise, "refine": not args.no_refine, "runs": rows}
    if not args.no_compare:
        print("\nHL against VP (paper's estimators, no refinement): std of the command over the last 20 iterations")
        print("| scenario | method | std v (mm/s) | std w (deg/s) |")
        print("|---|---|---|---|")
        comp = {}
        for name in ("pure_rotation", "generic_displacement"):
            for method in ("hl", "vp"):
                res = run_points(PointsRunConfig(scenario=name, method=method, feature_noise_px=args.noise,
                                                 seed=args.seed, converged_frames=10**6, max_iterations=700))
                tw = res.history["twist"][-20:]
                sv = float(np.linalg.norm(tw[:, :3].std(0)) * 1000)
                sw = float(np.degrees(np.linalg.norm(tw[:, 3:].std(0))))
                comp[f"{name}/{method}"] = {"std_v_mm_s": sv, "std_w_deg_s": sw,
                                            "final_feature_error_px": res.summary["final_feature_error_px"]}
                print(f"| {name} | {method} | {sv:.2f} | {sw:.3f} |", flush=True)
        out["hl_vs_vp"] = comp
    (args.out / "summary.json").write_text(json.dumps(out, indent=1, default=float))
    print(f"\njson: {args.out / 'summary.json'}; plots in {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
