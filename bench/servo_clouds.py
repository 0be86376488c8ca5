#!/usr/bin/env python3
"""The 2 1/2 D loop on unknown objects: random clouds of marks (issue 16, deliverable 3).

Each case is a random cloud of 8-30 white discs (r = 5 mm) in a 10-40 cm cube seen from 70 cm (the
scene of sim/scenes/points.toml with other n, size and seed), a start displacement (small: up to
6 cm and 12 deg; large: up to 15 cm and 30 deg) whose start image keeps every mark in view, the
coarse calibration of `servocell sim points` (focal +20 %, principal point at the image centre, Z*
guessed 0.5 m) and 0.2 px feature noise. A case converges when the true feature error (ground
truth) stays under 0.5 px for 2 s (the run then stops), or when the law declares convergence with
the true error under 0.5 px (the arm then stops there).

Starts: for each cloud a start is drawn until every mark is in front of the camera and at least
10 px inside the image (at most 20 draws); the rejected draws are the infeasible starts, listed
with the mark out of view. A cloud whose taught marks leave fewer than 8 apart from the others
(merged or crowded at the goal) cannot be servoed by the 2 1/2 D law: listed apart.

    python bench/servo_clouds.py --clouds 50 --seed 0 --json out/bench/servo_clouds.json   # the issue's figure
    python bench/servo_clouds.py --clouds 2 --max-iterations 400                          # a quick look

Prints one line per cloud as it runs, then the convergence rate over the feasible starts, the
distribution of the final errors (px, mm, deg) and the infeasible starts; writes a JSON file.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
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


def out_of_view(scenario: Path, margin_px: float = 10.0) -> list[str]:
    """The marks behind the camera, hidden or less than margin_px inside the image at the start."""
    world = build_world(scenario)
    m = world.truth().marks
    w, h = world.camera.intrinsics.width, world.camera.intrinsics.height
    px = m.centroid_px
    inside = (px[:, 0] > margin_px) & (px[:, 0] < w - margin_px) & (px[:, 1] > margin_px) & (px[:, 1] < h - margin_px)
    bad = ~(m.visible & m.in_image & inside)
    return [f"mark {i} at ({px[i, 0]:.0f}, {px[i, 1]:.0f}) px" for i in np.flatnonzero(bad)]


def run_case(scenario: Path, max_iterations: int, noise_px: float, refine: bool | None = None) -> dict:
    law = {} if refine is None else {"refine": refine}
    res = run_points(PointsRunConfig(scenario=str(scenario), feature_noise_px=noise_px, **law,
                                     max_iterations=max_iterations, seed=1, hold_true_px=THRESHOLD_PX,
                                     hold_true_s=HOLD_S))
    s = res.summary
    return {"converged": s["true_error_held"] or (s["converged"] and s["final_feature_error_px"] < THRESHOLD_PX),
            "law_converged": s["converged"], "final_feature_error_px": s["final_feature_error_px"],
            "final_translation_error_m": s["final_translation_error_m"],
            "final_rotation_error_deg": s["final_rotation_error_deg"], "iterations": s["iterations"],
            "sim_time_s": s["sim_time_s"], "all_visible": s["all_visible"], "reason": s["reason"],
            "set_aside": [e for e in s["events"] if e.startswith("teach:")]}


def draw_feasible(rng, large: bool, folder: Path, tries: int = 20):
    """(case, infeasible draws, scenario path or None): a cloud, then starts for it until every mark
    is in view (another cloud if its marks cannot be placed)."""
    case = draw_case(rng, large)
    infeasible = []
    for _ in range(tries):
        scenario = write_case(case, folder)
        try:
            bad = out_of_view(scenario)
        except ValueError as exc:  # marks that cannot be placed in that cube: another cloud
            infeasible.append({"t": case["t"], "r": case["r"], "why": str(exc)})
            case = draw_case(rng, large)
            continue
        if not bad:
            return case, infeasible, scenario
        infeasible.append({"t": case["t"], "r": case["r"], "why": "; ".join(bad[:3])})
        redraw = draw_case(rng, large)
        case = {**case, "t": redraw["t"], "r": redraw["r"]}
    return case, infeasible, None


def _run_job(job):
    k, scenario, max_iterations, noise_px, refine = job
    try:
        return k, run_case(Path(scenario), max_iterations, noise_px, refine)
    except RuntimeError as exc:  # teach found too few marks, and the like
        return k, {"converged": False, "error": str(exc)}


def _line(k: int, r: dict) -> str:
    head = f"cloud {k:3d} n={r['n']:2d} cube {100 * r['size']:4.1f} cm {'large' if r['large'] else 'small'}: "
    if not r["feasible"]:
        return head + f"no feasible start in {len(r['infeasible_starts'])} draws"
    if "error" in r:
        return head + f"not servoable: {r['error']}"
    return head + (f"{'converged' if r['converged'] else 'NOT converged'} ({r['iterations']} frames), final "
                   f"{r['final_feature_error_px']:.2f} px, {1000 * r['final_translation_error_m']:.1f} mm, "
                   f"{r['final_rotation_error_deg']:.2f} deg")


def _spread(label: str, v: np.ndarray, unit: str) -> str:
    q = np.percentile(v, [0, 50, 90, 100])
    return f"  {label}: min {q[0]:.3g}, median {q[1]:.3g}, 90 % {q[2]:.3g}, max {q[3]:.3g} {unit}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clouds", type=int, default=50, help="random clouds (default 50; even: small, odd: large start)")
    ap.add_argument("--max-iterations", type=int, default=1500, help="frames per run (default 1500, 25 s at 60 fps)")
    ap.add_argument("--feature-noise", type=float, default=0.2, help="px (default 0.2)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the clouds and starts (default 0)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None,
                    help="the ML refinement after HL (default: the law's, servo.params.TwoHalfDParams)")
    ap.add_argument("--json", type=Path, default=Path("out/bench/servo_clouds.json"), metavar="OUT",
                    help="write every case here (default out/bench/servo_clouds.json)")
    args = ap.parse_args(argv)
    if args.clouds < 1:
        ap.error("--clouds must be >= 1")
    if args.jobs < 1:
        ap.error("--jobs must be >= 1")
    if args.max_iterations < 10:
        ap.error("--max-iterations must be >= 10")
    if not (np.isfinite(args.feature_noise) and args.feature_noise >= 0):
        ap.error("--feature-noise must be a finite number >= 0")
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        drawn = [draw_feasible(rng, k % 2 == 1, folder) for k in range(args.clouds)]  # even: small, odd: large
        rows: list[dict | None] = [None] * len(drawn)
        jobs = [(k, str(scen), args.max_iterations, args.feature_noise, args.refine) for k, (_, _, scen) in enumerate(drawn)
                if scen is not None]
        for k, (case, infeasible, scen) in enumerate(drawn):
            if scen is None:
                rows[k] = {**case, "feasible": False, "infeasible_starts": infeasible}
                print(_line(k, rows[k]), flush=True)
        def done(k: int, out: dict) -> None:
            case, infeasible, _ = drawn[k]
            rows[k] = {**case, "feasible": True, "infeasible_starts": infeasible, **out}
            print(_line(k, rows[k]) + f"  [{time.perf_counter() - t0:.0f} s]", flush=True)

        if args.jobs == 1:  # in this process
            for j in jobs:
                done(*_run_job(j))
        else:
            with ProcessPoolExecutor(max_workers=args.jobs) as pool:
                for fut in as_completed([pool.submit(_run_job, j) for j in jobs]):  # progress as they end
                    done(*fut.result())
    feasible = [r for r in rows if r["feasible"] and "error" not in r]
    conv = [r for r in feasible if r["converged"]]
    print(f"\nconverged (true feature error < {THRESHOLD_PX} px held {HOLD_S} s): {len(conv)} of {len(feasible)} "
          f"feasible starts ({100.0 * len(conv) / max(len(feasible), 1):.0f} %)")
    for label, sel in (("small", False), ("large", True)):
        f = [r for r in feasible if r["large"] is sel]
        print(f"  {label} starts: {sum(r['converged'] for r in f)} of {len(f)}")
    not_servoable = [r for r in rows if r["feasible"] and "error" in r]
    if not_servoable:
        print(f"not servoable ({len(not_servoable)}): " + "; ".join(f"n={r['n']} cube {100 * r['size']:.0f} cm: "
                                                                  f"{r['error']}" for r in not_servoable))
    if feasible:
        print("final errors over the feasible starts:")
        print(_spread("feature", np.array([r["final_feature_error_px"] for r in feasible]), "px"))
        print(_spread("translation", 1000 * np.array([r["final_translation_error_m"] for r in feasible]), "mm"))
        print(_spread("rotation", np.array([r["final_rotation_error_deg"] for r in feasible]), "deg"))
    for r in feasible:
        if not r["converged"]:
            print(f"  not converged: n={r['n']} cube {100 * r['size']:.1f} cm, start t={r['t']} m, r={r['r']} deg, "
                  f"{r['final_feature_error_px']:.2f} px, {r['reason'] or 'frame limit'}")
    draws = [(r, d) for r in rows for d in r["infeasible_starts"]]
    print(f"infeasible starts (a mark out of view; redrawn): {len(draws)}")
    for r, d in draws:
        print(f"  n={r['n']} cube {100 * r['size']:.1f} cm {'large' if r['large'] else 'small'}: t={d['t']} m, "
              f"r={d['r']} deg: {d['why']}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "cases": rows}, indent=1))
    print(f"json: {args.json}  ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
