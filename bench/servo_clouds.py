#!/usr/bin/env python3
"""The 2 1/2 D loop on unknown objects: random clouds of marks (issue 16, deliverable 3).

Each case is a random cloud of 8-30 white discs (r = 5 mm) in a 10-40 cm cube seen from 70 cm (the
scene of sim/scenes/points.toml with other n, size and seed), a start displacement (small: up to
6 cm and 12 deg; large: up to 15 cm and 30 deg) whose start image keeps every mark in view, the
coarse calibration of `servocell sim points` (focal +20 %, principal point at the image centre, Z*
guessed 0.5 m) and 0.2 px feature noise. A case converges when the true feature error stays under
0.5 px for the last 2 s of the run (or the law declares convergence under it).

    python bench/servo_clouds.py --cases 50               # the issue's figure (about 1-2 min per case)
    python bench/servo_clouds.py --cases 2 --max-iterations 400   # a quick look

Prints one line per case, the convergence rate over the feasible starts and the distribution of the
final true feature error; writes a JSON file.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from servocell.cell.loops.points import PointsRunConfig, run_points
from servocell.sim.scenario import build_world

SCENE = """name = "cloud"
description = "random cloud for bench/servo_clouds.py"
clear_grey = 0

[goal]
position = [0.0, 0.0, 0.7]
look_at = [0.0, 0.0, 0.0]
up = [0.0, 1.0, 0.0]

[background]
point = [0.0, 0.0, -0.3]
normal = [0.0, 0.0, 1.0]
grey = 40

[[mark_cloud]]
kind = "cube"
n = {n}
size = {size}
radius = 0.005
seed = {seed}
"""

SCENARIO = """name = "cloud_{seed}"
description = "random cloud for bench/servo_clouds.py"
scene = "{scene}"
seed = {seed}

[camera]
fx = 800.0
fy = 800.0
cx = 320.0
cy = 240.0
width = 640
height = 480
fps = 60.0
encoding = "mono8"

[start]
translation = [{tx}, {ty}, {tz}]
rotation_deg = [{rx}, {ry}, {rz}]

[effects]
noise_sigma = 1.0
"""

HOLD_S = 2.0  # the error must stay under the threshold this long
THRESHOLD_PX = 0.5


def draw_case(rng, large: bool) -> dict:
    t_max, r_max = (0.15, 30.0) if large else (0.06, 12.0)
    return {"n": int(rng.integers(8, 31)), "size": float(rng.uniform(0.1, 0.4)), "seed": int(rng.integers(1, 10**6)),
            "t": rng.uniform(-t_max, t_max, 3).round(4).tolist(), "r": rng.uniform(-r_max, r_max, 3).round(2).tolist(),
            "large": large}


def write_case(case: dict, folder: Path) -> Path:
    scene = folder / f"cloud_{case['seed']}_scene.toml"
    scene.write_text(SCENE.format(n=case["n"], size=case["size"], seed=case["seed"]))
    scenario = folder / f"cloud_{case['seed']}.toml"
    tx, ty, tz = case["t"]
    rx, ry, rz = case["r"]
    scenario.write_text(SCENARIO.format(seed=case["seed"], scene=scene.as_posix(), tx=tx, ty=ty, tz=tz,
                                        rx=rx, ry=ry, rz=rz))
    return scenario


def start_in_view(scenario: Path, margin_px: float = 10.0) -> bool:
    """Every mark in front of the camera and at least margin_px inside the image at the start."""
    world = build_world(scenario)
    m = world.truth().marks
    w, h = world.camera.intrinsics.width, world.camera.intrinsics.height
    px = m.centroid_px
    inside = (px[:, 0] > margin_px) & (px[:, 0] < w - margin_px) & (px[:, 1] > margin_px) & (px[:, 1] < h - margin_px)
    return bool(np.all(m.visible & m.in_image & inside))


def run_case(scenario: Path, max_iterations: int, noise_px: float) -> dict:
    res = run_points(PointsRunConfig(scenario=str(scenario), feature_noise_px=noise_px,
                                     max_iterations=max_iterations, seed=1))
    s, hist = res.summary, res.history
    fe = np.asarray(hist["feature_error_px"])
    t = np.asarray(hist["t"])
    last = t >= t[-1] - HOLD_S if len(t) else np.zeros(0, bool)
    held = bool(len(fe) and (t[-1] - t[0]) >= HOLD_S and np.all(fe[last] < THRESHOLD_PX))
    return {"converged": held or (s["converged"] and s["final_feature_error_px"] < THRESHOLD_PX),
            "law_converged": s["converged"], "final_feature_error_px": s["final_feature_error_px"],
            "final_translation_error_m": s["final_translation_error_m"],
            "final_rotation_error_deg": s["final_rotation_error_deg"], "iterations": s["iterations"],
            "all_visible": s["all_visible"], "reason": s["reason"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=50, help="random clouds (default 50; half small, half large starts)")
    ap.add_argument("--max-iterations", type=int, default=1500, help="frames per run (default 1500, 25 s at 60 fps)")
    ap.add_argument("--feature-noise", type=float, default=0.2, help="px (default 0.2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("out/bench/servo_clouds.json"))
    args = ap.parse_args(argv)
    if args.cases < 1:
        ap.error("--cases must be >= 1")
    if args.max_iterations < 10:
        ap.error("--max-iterations must be >= 10")
    rng = np.random.default_rng(args.seed)
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for k in range(args.cases):
            large = k % 2 == 1
            for _ in range(50):  # redraw until the start keeps every mark in view
                case = draw_case(rng, large)
                scenario = write_case(case, folder)
                try:
                    if start_in_view(scenario):
                        break
                except ValueError:  # marks that cannot be placed in that cube
                    continue
            else:
                rows.append({**case, "feasible": False})
                continue
            try:
                out = run_case(scenario, args.max_iterations, args.feature_noise)
            except RuntimeError as exc:  # teach found too few marks, and the like
                out = {"converged": False, "error": str(exc)}
            rows.append({**case, "feasible": True, **out})
            r = rows[-1]
            print(f"case {k:3d} n={case['n']:2d} cube {100 * case['size']:4.1f} cm {'large' if large else 'small'}: "
                  + (f"{'converged' if r['converged'] else 'NOT converged'}, final {r['final_feature_error_px']:.2f} px, "
                     f"{1000 * r['final_translation_error_m']:.1f} mm, {r['final_rotation_error_deg']:.2f} deg"
                     if "error" not in r else f"failed: {r['error']}")
                  + f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    feasible = [r for r in rows if r["feasible"]]
    conv = [r for r in feasible if r["converged"]]
    fe = np.array([r["final_feature_error_px"] for r in feasible if "final_feature_error_px" in r])
    print(f"\nconverged (true feature error < {THRESHOLD_PX} px held {HOLD_S} s): {len(conv)} of {len(feasible)} "
          f"feasible starts ({len(rows) - len(feasible)} infeasible draws)")
    for label, sel in (("small", False), ("large", True)):
        f = [r for r in feasible if r["large"] is sel]
        print(f"  {label} starts: {sum(r['converged'] for r in f)} of {len(f)}")
    if fe.size:
        q = np.percentile(fe, [0, 25, 50, 75, 90, 100])
        print("final true feature error (px): min {:.2f}, 25 % {:.2f}, median {:.2f}, 75 % {:.2f}, 90 % {:.2f}, "
              "max {:.2f}".format(*q))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "cases": rows}, indent=1))
    print(f"json: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
