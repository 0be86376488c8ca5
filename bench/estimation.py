#!/usr/bin/env python3
"""Reproduce section 5 of Malis & Chaumette ([MC00]): accuracy of the displacement estimators.

Four simulations with 1 px Gaussian noise on both images, random objects and displacements
(sim/two_view.py): planar object, final position (R = I, t = 0), pure 10 deg rotation, generic
displacement; for 8 to 30 points; for the methods

    hl     the paper's HL (virtual-plane homography, servo.estimation)
    hl+ml  the servo's default: HL followed by the maximum-likelihood refinement (servo.refine; not
           in the paper), the rotation-only model kept when the general one is not significantly better
    vp     virtual parallax (Boufama & Mohr)
    el     normalised eight-point + essential matrix
    cv-E   OpenCV findEssentialMat (5-point, RANSAC) + recoverPose
    cv-H   OpenCV findHomography (all points, least squares) + decomposeHomographyMat
    cv-H-R OpenCV findHomography, the nearest rotation to K^-1 G K (the baseline at t = 0)

Prints a table of mean / std / max rotation error (deg, angle of R R_hat^T) and translation
direction error (deg), the paper's figures where the text gives them, the timing of each method
(median microseconds per call on 16 points, same run), and writes figures like the paper's
Figures 6-9 (PNG) and a JSON file with every number.

    python bench/estimation.py --samples 30 --refine-scenes 30 --points 8,16 --no-plots  # quick look
    python bench/estimation.py                 # 200 samples per point count
    python bench/estimation.py --samples 2000  # closer to the paper's 10000
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from servocell.drivers.realtime import single_threaded_blas

single_threaded_blas()  # as the servocell command runs the estimator: one BLAS thread, before numpy loads

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from servocell.servo.estimation import EstimationError, estimate_displacement, kernels_cached, warm_up  # noqa: E402
from servocell.servo.geometry import angle_between_deg, rotation_error_deg  # noqa: E402
from servocell.sim.two_view import SCENARIOS, random_sample  # noqa: E402

METHODS = ("hl", "hl+ml", "vp", "el", "cv-E", "cv-H", "cv-H-R")
# Numbers the paper's text gives (section 5.1, 16 points); the rest is only in its figures.
PAPER = {("planar", "hl"): (6.0, 15.0), ("planar", "el"): (18.0, 40.0)}


def _cv_essential(p, p_star, K):
    E, _ = cv2.findEssentialMat(p_star, p, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
    if E is None or E.shape[0] < 3:
        raise EstimationError("findEssentialMat failed")
    _, R, t, _ = cv2.recoverPose(E[:3], p_star, p, K)
    return R, t.ravel()


def _cv_homography(p, p_star, K):
    G, _ = cv2.findHomography(p_star, p, 0)
    if G is None:
        raise EstimationError("findHomography failed")
    _, Rs, ts, ns = cv2.decomposeHomographyMat(G, K)
    ps_n = cv2.undistortPoints(p_star.reshape(-1, 1, 2), K, None).astype(np.float32)
    p_n = cv2.undistortPoints(p.reshape(-1, 1, 2), K, None).astype(np.float32)
    keep = cv2.filterHomographyDecompByVisibleRefpoints(Rs, ns, ps_n, p_n)
    idx = [int(i) for i in np.asarray(keep).ravel()] if keep is not None else []
    idx = idx or list(range(len(Rs)))
    # among the visible solutions, the plane facing the desired camera (what a user would pick)
    best = max(idx, key=lambda i: float(ns[i].ravel()[2]))
    return Rs[best], ts[best].ravel()


def _cv_homography_rotation(p, p_star, K):
    G, _ = cv2.findHomography(p_star, p, 0)
    if G is None:
        raise EstimationError("findHomography failed")
    U, _, Vt = np.linalg.svd(np.linalg.inv(K) @ G @ K)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt, np.zeros(3)


def run_method(method, p, p_star, K):
    if method == "cv-H-R":
        return _cv_homography_rotation(p, p_star, K)
    if method == "cv-E":
        return _cv_essential(p, p_star, K)
    if method == "cv-H":
        return _cv_homography(p, p_star, K)
    if method == "hl+ml":
        d = estimate_displacement(p, p_star, K, "hl", refine=True)
    else:
        d = estimate_displacement(p, p_star, K, method)
    return d.R, d.t


def accuracy(samples: int, points: list[int], noise: float, seed: int, progress=True, methods=METHODS) -> dict:
    """errors[scenario][method][n] = {'rot': [...], 'trans': [...], 'failures': k}"""
    rng = np.random.default_rng(seed)
    out: dict = {}
    total = len(SCENARIOS) * len(points)
    done = 0
    t0 = time.perf_counter()
    for kind in SCENARIOS:
        out[kind] = {m: {} for m in methods}
        for n in points:
            acc = {m: {"rot": [], "trans": [], "failures": 0} for m in methods}
            for _ in range(samples):
                s = random_sample(kind, n, rng)
                p = s.p + rng.normal(0.0, noise, s.p.shape)
                ps = s.p_star + rng.normal(0.0, noise, s.p.shape)
                for m in methods:
                    try:
                        R, t = run_method(m, p, ps, s.K)
                    except (EstimationError, cv2.error):
                        acc[m]["failures"] += 1
                        continue
                    acc[m]["rot"].append(rotation_error_deg(s.R, R))
                    if np.linalg.norm(s.t) > 0 and np.linalg.norm(t) > 1e-12 and m != "cv-H-R":
                        acc[m]["trans"].append(angle_between_deg(s.t, t))
            for m in methods:
                out[kind][m][n] = acc[m]
            done += 1
            if progress:
                el = time.perf_counter() - t0
                print(f"\r  {kind:15s} n={n:2d}  [{done}/{total}]  {el:5.0f} s elapsed, "
                      f"~{el / done * (total - done):4.0f} s left", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return out


def _stats(v):
    if not v:
        return None
    a = np.asarray(v)
    return {"mean": float(a.mean()), "std": float(a.std()), "max": float(a.max())}


def timing(n: int, seed: int, repeats: int) -> dict:
    """Median microseconds per call, all methods on the same generic samples, interleaved: (wall clock,
    this thread's CPU time). The CPU time is what a loaded machine (other jobs on the 2 cores) does
    not inflate. The servo loop's call gets ``previous`` = the estimate of the frame before (same
    scene, fresh noise)."""
    rng = np.random.default_rng(seed)
    cases, prevs, prevs_ml = [], [], []
    for _ in range(20):
        s = random_sample("generic", n, rng)
        ps = s.p_star + rng.normal(0, 1, s.p.shape)
        before = s.p + rng.normal(0, 1, s.p.shape)
        cases.append((s.p + rng.normal(0, 1, s.p.shape), ps, s.K))
        prevs.append(estimate_displacement(before, ps, s.K, "hl"))
        prevs_ml.append(estimate_displacement(before, ps, s.K, "hl", refine=True))

    def cv_8point(p, ps, K):
        F, _ = cv2.findFundamentalMat(ps, p, cv2.FM_8POINT)
        cv2.recoverPose(K.T @ F @ K, ps, p, K)

    fns = {
        BASELINE: lambda i: cv_8point(*cases[i]),
        DEFAULT_FIRST: lambda i: estimate_displacement(*cases[i], "hl", refine=True),
        DEFAULT_LOOP: lambda i: estimate_displacement(*cases[i], "hl", previous=prevs_ml[i], refine=True),
        "hl (first call: 4 planes for disambiguation)": lambda i: estimate_displacement(*cases[i], "hl"),
        "hl (servo loop: previous=)": lambda i: estimate_displacement(*cases[i], "hl", previous=prevs[i]),
        "vp": lambda i: estimate_displacement(*cases[i], "vp"),
        "el": lambda i: estimate_displacement(*cases[i], "el"),
        "cv-E": lambda i: _cv_essential(*cases[i]),
        "cv-H": lambda i: _cv_homography(*cases[i]),
        "cv-H-R": lambda i: _cv_homography_rotation(*cases[i]),
    }
    times = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for r in range(repeats):
        for k, f in fns.items():
            i = r % len(cases)
            c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
            f(i)
            times[k].append((time.perf_counter_ns() - t0) / 1e3)
            cpu[k].append((time.thread_time_ns() - c0) / 1e3)
    return {k: (float(np.median(times[k])), float(np.median(cpu[k]))) for k in fns}


BASELINE = "cv 8-point + recoverPose (baseline)"
DEFAULT_FIRST = "hl+ml, the default (first call)"
DEFAULT_LOOP = "hl+ml, the default (servo loop: previous=)"


def refinement_convergence(scenes: int, seed: int, noise: float = 1.0) -> dict:
    """servo.refine from HL's start against scipy's least_squares (trf, analytic Jacobian, w >= 0) on
    generic scenes: cost ratio, iterations, stop reasons."""
    from servocell.servo.estimation import _rho_beta
    from servocell.servo.geometry import homogeneous
    from servocell.servo.refine import refine_two_view, refine_two_view_scipy

    rng = np.random.default_rng(seed + 1)
    ratios, iters, reasons, rot_gap = [], [], {}, []
    for _ in range(scenes):
        s = random_sample("generic", 16, rng)
        p, ps = s.p + rng.normal(0, noise, s.p.shape), s.p_star + rng.normal(0, noise, s.p.shape)
        d = estimate_displacement(p, ps, s.K, "hl")
        Kinv = np.linalg.inv(s.K)
        m, ms = homogeneous(p) @ Kinv.T, homogeneous(ps) @ Kinv.T
        _, beta = _rho_beta(d.H, d.R, d.t, d.n, m, ms)
        w0 = np.maximum(ms @ d.n + beta, 1e-3 * max(float(np.median(ms @ d.n)), 1e-6))
        R1, *_, a = refine_two_view(p, ps, s.K, d.R, d.t, w0)
        R2, *_, b = refine_two_view_scipy(p, ps, s.K, d.R, d.t, w0)
        ratios.append(a["cost"] / b["cost"])
        iters.append(a["iterations"])
        reasons[a["reason"]] = reasons.get(a["reason"], 0) + 1
        rot_gap.append(rotation_error_deg(s.R, R1) - rotation_error_deg(s.R, R2))
    r = np.array(ratios)
    return {"scenes": scenes, "within_1pct": float(np.mean(r <= 1.01)), "worst_ratio": float(r.max()),
            "better_than_scipy_by_1pct": float(np.mean(r < 0.99)), "iterations_median": float(np.median(iters)),
            "iterations_max": int(max(iters)), "reasons": reasons,
            "rotation_error_minus_scipy_mean_deg": float(np.mean(rot_gap))}


def default_table(samples: int, noise: float, seed: int, n: int = 16) -> dict:
    """Rotation error (deg) of hl, the default (hl+ml), cv-H-R and el in the four scenarios."""
    res = accuracy(samples, [n], noise, seed, progress=False, methods=("hl", "hl+ml", "cv-H-R", "el"))
    return {kind: {m: res[kind][m][n]["rot"] for m in ("hl", "hl+ml", "cv-H-R", "el")} for kind in SCENARIOS}


def print_default_table(tables: dict) -> list[str]:
    """The issue's table at each noise level, and the verdict on each target."""
    verdicts = []
    for noise, tab in tables.items():
        print(f"\n### {noise} px noise: rotation error mean (median), deg, 16 points\n")
        print("| scenario | hl | hl+ml (default) | cv-H-R (OpenCV DLT homography, nearest rotation) | el |")
        print("|---|---|---|---|---|")
        for kind in SCENARIOS:
            cells = [f"{np.mean(tab[kind][m]):.3f} ({np.median(tab[kind][m]):.3f})" if tab[kind][m] else "n/a"
                     for m in ("hl", "hl+ml", "cv-H-R", "el")]
            print(f"| {kind} | " + " | ".join(cells) + " |")
        mean = {k: {m: float(np.mean(v)) for m, v in tab[k].items() if v} for k in tab}
        med = {k: {m: float(np.median(v)) for m, v in tab[k].items() if v} for k in tab}
        for kind in ("final_position", "pure_rotation"):
            r = mean[kind]["hl+ml"] / mean[kind]["cv-H-R"]
            verdicts.append(f"{noise} px, {kind}: default / cv-H-R = {r:.2f} (target <= 1.2: {'met' if r <= 1.2 else 'MISSED'})")
        g = mean["generic"]["hl+ml"] <= mean["generic"]["el"] and med["generic"]["hl+ml"] <= med["generic"]["el"]
        verdicts.append(f"{noise} px, generic: default {mean['generic']['hl+ml']:.3f} (median {med['generic']['hl+ml']:.3f}) "
                        f"vs el {mean['generic']['el']:.3f} ({med['generic']['el']:.3f}) (target <= el: {'met' if g else 'MISSED'})")
        verdicts.append(f"{noise} px, planar: default {mean['planar']['hl+ml']:.3f} (target < 6, the paper's HL: "
                        f"{'met' if mean['planar']['hl+ml'] < 6 else 'MISSED'})")
    return verdicts


def plot(results: dict, points: list[int], out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    markers = {"hl": "o", "hl+ml": "*", "vp": "s", "el": "^", "cv-E": "v", "cv-H": "D", "cv-H-R": "x"}
    files = []
    titles = {"planar": "Fig. 6: planar object", "final_position": "Fig. 7: final position (R=I, t=0)",
              "pure_rotation": "Fig. 8: pure 10 deg rotation", "generic": "Fig. 9: generic displacement"}
    for kind in SCENARIOS:
        has_t = kind in ("planar", "generic")
        fig, axes = plt.subplots(1, 2 if has_t else 1, figsize=(11 if has_t else 6, 4.2), squeeze=False)
        for col, key in enumerate(["rot", "trans"] if has_t else ["rot"]):
            ax = axes[0, col]
            for m in METHODS:
                st = [_stats(results[kind][m][n][key]) for n in points]
                mean = [s["mean"] if s else np.nan for s in st]
                std = [s["std"] if s else np.nan for s in st]
                ax.errorbar(points, mean, yerr=std, marker=markers[m], capsize=3, label=m, alpha=0.85)
            ax.set_xlabel("number of points")
            ax.set_ylabel(("rotation" if key == "rot" else "translation direction") + " error (deg)")
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
        fig.suptitle(titles[kind] + ", 1 px noise (mean, bars: std)")
        fig.tight_layout()
        path = out_dir / f"estimation_{kind}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        files.append(path)
    return files


def print_timing(repeats: int, seed: int) -> tuple[str, dict]:
    """The timing table at 16 and 64 points, and the verdict on the speed targets (and the times)."""
    print(f"\n## Time per call (median of {repeats}, same run; wall clock / CPU time of the thread)\n", flush=True)
    times = {n: timing(n, seed, repeats) for n in (16, 64)}
    print("| method | 16 points, wall / CPU (us) | 64 points, wall / CPU (us) | 16 points vs baseline, wall / CPU "
          "| 64 points vs baseline, wall / CPU |")
    print("|---|---|---|---|---|")
    base, base64 = times[16][BASELINE], times[64][BASELINE]
    for k in times[16]:
        a, b = times[16][k], times[64][k]
        print(f"| {k} | {a[0]:.0f} / {a[1]:.0f} | {b[0]:.0f} / {b[1]:.0f} | {a[0] / base[0]:.2f}x / {a[1] / base[1]:.2f}x | "
              f"{b[0] / base64[0]:.2f}x / {b[1] / base64[1]:.2f}x |")
    verdicts = []
    for j, clock in enumerate(("wall clock", "CPU time")):
        loop, first, loop64, b = (times[16][DEFAULT_LOOP][j], times[16][DEFAULT_FIRST][j], times[64][DEFAULT_LOOP][j],
                                  base[j])
        verdicts.append(f"speed ({clock}): servo-loop call {loop:.0f} us vs baseline {b:.0f} us = {loop / b:.2f}x "
                        f"(target <= 1: {'met' if loop <= b else 'MISSED'}); first call {first:.0f} us = "
                        f"{first / b:.2f}x (target <= 2: {'met' if first <= 2 * b else 'MISSED'}); 64 points in "
                        f"the loop {loop64:.0f} us (target < 1000: {'met' if loop64 < 1000 else 'MISSED'})")
    return "\n- ".join(verdicts), times


_COMPILE_PROBE = """
import json, time
c0, t0 = time.process_time(), time.perf_counter()
import servocell.servo.estimation as est
c1, t1 = time.process_time(), time.perf_counter()
cached = est.kernels_cached()
est.warm_up()
c2, t2 = time.process_time(), time.perf_counter()
print(json.dumps({"cached": cached, "import": [t1 - t0, c1 - c0], "warm_up": [t2 - t1, c2 - c1]}))
"""


def compile_times() -> list[str]:
    """The estimator's start-up in fresh processes: the import of servo.estimation, then warm_up, on an
    empty numba cache (a fresh machine: every kernel compiled) and again on the cache that left (a
    later start). Lines of the table."""
    import os
    import subprocess
    import tempfile

    rows = []
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("cold (empty cache)", "warm (cached)"):
            out = subprocess.run([sys.executable, "-c", _COMPILE_PROBE], env=env, check=True, capture_output=True,
                                 text=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            rows.append(f"| {label} | {r['cached']} | {r['import'][0]:.2f} / {r['import'][1]:.2f} | "
                        f"{r['warm_up'][0]:.1f} / {r['warm_up'][1]:.1f} |")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=200, help="random samples per scenario and point count (default 200)")
    ap.add_argument("--points", default="8,10,12,16,20,25,30", help="point counts (default 8,10,12,16,20,25,30)")
    ap.add_argument("--noise", type=float, default=1.0, help="image noise standard deviation, px (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--table-noise", default="1,0.2,0.05",
                    help="noise levels (px) of the default-estimator table (default 1,0.2,0.05)")
    ap.add_argument("--refine-scenes", type=int, default=200,
                    help="generic scenes of the refinement-vs-scipy comparison (default 200)")
    ap.add_argument("--timing-repeats", type=int, default=400, help="calls per method for the timing (default 400)")
    ap.add_argument("--out", type=Path, default=Path("out/bench"), help="folder for figures and JSON (default out/bench)")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--timing", action="store_true",
                    help="only the timing table and the speed targets (no accuracy runs)")
    ap.add_argument("--compile", action="store_true",
                    help="only the start-up: import and warm_up of the estimator on an empty and a full numba cache")
    args = ap.parse_args(argv)
    if args.compile:
        print("| numba cache | kernels_cached() | import servo.estimation, wall / CPU (s) | warm_up, wall / CPU (s) |")
        print("|---|---|---|---|")
        for row in compile_times():
            print(row, flush=True)
        return 0
    try:
        points = [int(v) for v in args.points.split(",")]
    except ValueError:
        ap.error(f"--points must be comma-separated integers, got {args.points!r}")
    if min(points) < 8:
        ap.error("--points: every count must be >= 8 (the methods need 8 points)")
    if args.samples < 1:
        ap.error("--samples must be >= 1")
    try:
        table_noise = [float(v) for v in args.table_noise.split(",")]
    except ValueError:
        ap.error(f"--table-noise must be comma-separated numbers, got {args.table_noise!r}")
    if args.refine_scenes < 1:
        ap.error("--refine-scenes must be >= 1")
    args.out.mkdir(parents=True, exist_ok=True)
    cached = kernels_cached()
    c0 = time.process_time()
    print(f"estimator kernels: {'loaded from the cache' if cached else 'compiled (cold cache)'} in "
          f"{warm_up():.1f} s ({time.process_time() - c0:.1f} s CPU)", file=sys.stderr, flush=True)
    if args.timing:
        print("\n## Targets (issue 16)\n\n- " + print_timing(args.timing_repeats, args.seed)[0])
        return 0

    print(f"accuracy: {args.samples} samples x {len(points)} point counts x {len(SCENARIOS)} scenarios, "
          f"noise {args.noise} px", file=sys.stderr)
    res = accuracy(args.samples, points, args.noise, args.seed)

    n_ref = 16 if 16 in points else points[len(points) // 2]
    print(f"\n## Accuracy at {n_ref} points ({args.samples} samples, {args.noise} px noise)\n")
    print("| scenario | method | rotation mean / std / max (deg) | translation dir. mean / std / max (deg) | failures | paper (rot / trans mean) |")
    print("|---|---|---|---|---|---|")
    table = {}
    for kind in SCENARIOS:
        for m in METHODS:
            a = res[kind][m][n_ref]
            r, t = _stats(a["rot"]), _stats(a["trans"])
            table[f"{kind}/{m}"] = {"rot": r, "trans": t, "failures": a["failures"]}
            fmt = lambda s: f"{s['mean']:.2f} / {s['std']:.2f} / {s['max']:.1f}" if s else "n/a"  # noqa: E731
            paper = PAPER.get((kind, m))
            print(f"| {kind} | {m} | {fmt(r)} | {fmt(t)} | {a['failures']} | "
                  f"{f'{paper[0]:.0f} / {paper[1]:.0f}' if paper else ''} |")
    print("\n## Rotation error ratio el / hl (mean), by number of points\n")
    print("| scenario | " + " | ".join(str(n) for n in points) + " |")
    print("|---|" + "---|" * len(points))
    ratios = {}
    for kind in SCENARIOS:
        row = []
        for n in points:
            h, e = _stats(res[kind]["hl"][n]["rot"]), _stats(res[kind]["el"][n]["rot"])
            ratio = e["mean"] / h["mean"] if (h and e) else float("nan")
            row.append(ratio)
        ratios[kind] = row
        print(f"| {kind} | " + " | ".join(f"{v:.1f}" for v in row) + " |")

    print(f"\n## The default estimator against the baselines ({args.samples} samples per case)", flush=True)
    tables = {noise: default_table(args.samples, noise, args.seed) for noise in table_noise}
    verdicts = print_default_table(tables)

    print(f"\n## The refinement against scipy's least_squares ({args.refine_scenes} generic scenes, 1 px, "
          "from HL's start)\n", flush=True)
    conv = refinement_convergence(args.refine_scenes, args.seed)
    print(f"cost within 1 % of scipy's: {100 * conv['within_1pct']:.1f} % (target >= 95 %); more than 1 % below "
          f"it: {100 * conv['better_than_scipy_by_1pct']:.1f} %; worst ratio {conv['worst_ratio']:.3f}; "
          f"iterations median {conv['iterations_median']:.0f}, max {conv['iterations_max']}; stopped by {conv['reasons']}; "
          f"rotation error minus scipy's, mean {conv['rotation_error_minus_scipy_mean_deg']:+.3f} deg")
    verdicts.append(f"refinement: {100 * conv['within_1pct']:.1f} % within 1 % of scipy "
                    f"(target >= 95 %: {'met' if conv['within_1pct'] >= 0.95 else 'MISSED'}); "
                    f"iteration cap hit {conv['reasons'].get('max_iterations', 0)} times")

    verdict, times = print_timing(args.timing_repeats, args.seed)
    verdicts.append(verdict)
    print("\n## Targets (issue 16)\n")
    for v in verdicts:
        print(f"- {v}")

    summary = {"args": {k: str(v) for k, v in vars(args).items()}, "table_at_points": n_ref, "table": table,
               "el_over_hl_rotation": ratios, "points": points, "timing_us": {str(k): v for k, v in times.items()},
               "default_tables": {str(k): {kind: {m: _stats(v) for m, v in t.items()} for kind, t in tab.items()}
                                  for k, tab in tables.items()},
               "refinement_vs_scipy": conv, "targets": verdicts,
               "per_point_count": {kind: {m: {str(n): {"rot": _stats(res[kind][m][n]["rot"]),
                                                         "trans": _stats(res[kind][m][n]["trans"]),
                                                         "failures": res[kind][m][n]["failures"]}
                                              for n in points} for m in METHODS} for kind in SCENARIOS}}
    (args.out / "estimation.json").write_text(json.dumps(summary, indent=1))
    if not args.no_plots:
        files = plot(res, points, args.out)
        print("\nfigures: " + ", ".join(str(f) for f in files))
    print(f"json: {args.out / 'estimation.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
