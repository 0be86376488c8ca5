#!/usr/bin/env python3
"""Reproduce section 6.2 of Malis & Chaumette: 2 1/2 D servoing closed-loop on rendered images.

Runs the paper's experiments as scenarios (pure rotation, pure translation with the epipole on a
reference point, generic displacement, planar object, the large displacement of Fig. 14) with coarse
calibration (focal +20 %, principal point at the image centre), Z* guessed 0.5 m (true about 0.6 m)
and Gaussian noise on the mark centroids; prints a table of the ground-truth outcome, and the
paper's comparison: the command's standard deviation over the last 20 iterations with VP and HL.

    python bench/servo_points.py                  # 0.2 px, the law's defaults (HL), plus HL vs VP
    python bench/servo_points.py --noise 0.3 --refine   # with the ML refinement
    python bench/servo_points.py --defaults       # the candidates for the law's defaults (docs/servo-points.md)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


from servocell.cell.loops.points import PointsRunConfig, run_points  # noqa: E402
from servocell.servo.params import TwoHalfDParams  # noqa: E402

SCENARIOS = ("pure_rotation", "pure_translation", "generic_displacement", "planar", "large_displacement")
DEFAULTS_SCENARIOS = ("generic_displacement", "pure_rotation", "large_displacement", "planar", "board12_noisy")
GAINS = {"adaptive (0.8, 0.3, 4.0)": (0.8, 0.3, 4.0), "constant (0.8, 0.8, 1.0)": (0.8, 0.8, 1.0)}
CRITERIA = [(px, frames) for px in (0.3, 0.5) for frames in (10, 20)]


def compare_defaults(scenarios, noise: float, seed: int, frames: int) -> dict:
    """Each (refine, gain) candidate runs ``frames`` frames without stopping; each convergence
    criterion (converged_px, converged_frames) is then replayed on the error vectors the law saw:
    when it would have stopped the loop (simulated time), the true feature error then, and the
    command's smoothness (std of the twist over the 20 frames before the stop, mean |twist change|
    per frame over the run)."""
    import servocell.cell.loops.points as loop
    from servocell.servo.control import ConvergenceCriterion

    seen: list[np.ndarray] = []

    class RecordingServo(loop.TwoHalfDServo):  # the loop's law, recording the image errors it is given
        def step(self, points_px):
            p = np.asarray(points_px, float)
            seen.append(np.where(np.all(np.isfinite(p), axis=1)[:, None], p - self.p_star, np.nan))
            return super().step(points_px)

    loop.TwoHalfDServo = RecordingServo
    rows = []
    print("| scenario | refine | gain | converged_px | converged_frames | stop (s) | true error at stop (px) | "
          "final true error (px) | std v last 20 (mm/s) | std w last 20 (deg/s) | mean |dv| (mm/s/frame) | wall (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in scenarios:
        for refine in (True, False):
            for gname, gain in GAINS.items():
                seen.clear()
                res = loop.run_points(loop.PointsRunConfig(scenario=name, feature_noise_px=noise, refine=refine,
                                                           gain=gain, seed=seed, max_iterations=frames,
                                                           converged_px=1e-9, converged_frames=1))
                h = res.history
                tw = h["twist"]
                dv = float(np.mean(np.linalg.norm(np.diff(tw[:, :3], axis=0), axis=1)) * 1000)
                for px, nf in CRITERIA:
                    crit = ConvergenceCriterion(px, nf)
                    stop = next((k for k, e in enumerate(seen) if crit.update(e)), None)
                    row = {"scenario": name, "refine": refine, "gain": gain, "converged_px": px,
                           "converged_frames": nf, "stop_s": None if stop is None else float(h["t"][stop] - h["t"][0]),
                           "true_error_at_stop_px": None if stop is None else float(h["feature_error_px"][stop]),
                           "final_true_error_px": float(h["feature_error_px"][-1]),
                           "mean_dv_mm_s_per_frame": dv, "wall_s": res.summary["wall_time_s"]}
                    if stop is not None and stop >= 20:
                        last = tw[stop - 19:stop + 1]
                        row["std_v_mm_s"] = float(np.linalg.norm(last[:, :3].std(0)) * 1000)
                        row["std_w_deg_s"] = float(np.degrees(np.linalg.norm(last[:, 3:].std(0))))
                    rows.append(row)
                    f = lambda v, fmt: "-" if v is None else format(v, fmt)  # noqa: E731
                    print(f"| {name} | {refine} | {gname} | {px} | {nf} | {f(row['stop_s'], '.2f')} | "
                          f"{f(row['true_error_at_stop_px'], '.3f')} | {row['final_true_error_px']:.3f} | "
                          f"{f(row.get('std_v_mm_s'), '.2f')} | {f(row.get('std_w_deg_s'), '.3f')} | {dv:.3f} | "
                          f"{row['wall_s']:.0f} |", flush=True)
    return {"noise_px": noise, "seed": seed, "frames": frames, "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--noise", type=float, default=0.2, help="feature noise, px (default 0.2)")
    ap.add_argument("--refine", action=argparse.BooleanOptionalAction, default=TwoHalfDParams().refine,
                    help="the ML refinement after HL (default: the law's, servo.params.TwoHalfDParams)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("out/servo_points"), help="JSON and plots (default out/servo_points)")
    ap.add_argument("--no-compare", action="store_true", help="skip the HL / VP command-noise comparison")
    ap.add_argument("--defaults", action="store_true",
                    help="compare the candidate defaults (refine, gain, converged_px, converged_frames) instead")
    ap.add_argument("--frames", type=int, default=900, help="--defaults: frames per run (default 900 = 15 s)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.defaults:
        names = DEFAULTS_SCENARIOS if args.scenarios == ",".join(SCENARIOS) else args.scenarios.split(",")
        out = compare_defaults(names, args.noise, args.seed, args.frames)
        (args.out / "defaults.json").write_text(json.dumps(out, indent=1, default=float))
        print(f"\njson: {args.out / 'defaults.json'}")
        return 0
    rows = {}
    print("| scenario | converged | frames | feature error (px) | translation (mm) | rotation (deg) | all visible | closest to border (px) |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.scenarios.split(","):
        res = run_points(PointsRunConfig(scenario=name, feature_noise_px=args.noise, refine=args.refine,
                                         seed=args.seed))
        s = res.summary
        rows[name] = s
        from servocell.cell.loops.plots import plot_points_run

        plot_points_run(res, args.out / f"{name}.png")
        print(f"| {name} | {s['converged']} | {s['iterations']} | {s['final_feature_error_px']:.3f} | "
              f"{s['final_translation_error_m'] * 1000:.2f} | {s['final_rotation_error_deg']:.3f} | {s['all_visible']} | "
              f"{s['min_border_distance_px']:.0f} |", flush=True)
    out = {"noise_px": args.noise, "refine": args.refine, "runs": rows}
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
