"""The fast simulated cell (issue 18, deliverable 3): a whole cell from a config (deploy/sim-fast.toml:
camera at 200 Hz, 320x240), every node in its own process as `servocell run` starts it, run until it
converges; against a baseline in the same run: the same per-frame path in one process (render ->
blobs -> marks -> the 2 1/2 D law), paced at the camera's rate, on the same world.

    python bench/fast_cell.py [--config sim-fast] [--camera-rate HZ] [--image-scale S] [--runs N]
                              [--duration S] [--baseline-frames N] [--json OUT]
    python bench/fast_cell.py --config sim --camera-rate 60      # the default cell at 60 Hz

Printed: the camera's achieved rate against the asked one, capture -> arm p50 / p99 (the arm node's
figure: from the frame's capture stamp to the twist computed from it handed to the Arm), the busy time
per frame and the CPU (% of one core) of each node process, deadline misses, whether and how fast it
converged; what saturates (a node whose busy time per frame exceeds the camera period, or whose CPU
is near a whole core); the load average before and after (other jobs share the 2 cores).
Baseline: per frame, the render (fast path; the reference renderer too, for the ratio), the blob
detection, the mark tracking and the law's step, each in CPU time of this thread, and their sum.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from servocell.cell.config import config_from_dict, load_config
from servocell.cell.procedures.sim_teach import teach_points_in_world
from servocell.cell.runtime.plan import plan_cell
from servocell.cell.runtime.supervisor import Cell
from servocell.servo.two_half_d import TwoHalfDServo
from servocell.sim.devices.world_camera import interpolate_pose
from servocell.sim.scenario import build_world, load_scenario
from servocell.tracking.blobs import detect_blobs
from servocell.tracking.marks import MarkTracker

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


def cell_config(name: str, camera_rate: float | None, image_scale: float | None):
    """The config ``name`` (a file or a shipped name), with the camera rate / image scale replaced."""
    src = load_config(name).source
    data = tomllib.loads(Path(src).read_text())
    if camera_rate is not None:
        data.setdefault("runtime", {})["camera_rate_hz"] = camera_rate
    if image_scale is not None:
        data.setdefault("sim", {})["image_scale"] = image_scale
    return config_from_dict(data, src)


def _pct(a, q) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def baseline(cfg, frames: int, rate: float) -> dict:
    """The cell's per-frame path in one process on the cell's world (scenario, image scale), along
    the path start -> goal: per stage CPU time (ms) of this thread, paced at ``rate``."""
    sc = cfg.sim
    scenario = load_scenario(sc.scenario)
    world = build_world(
        scenario, sc.camera_overrides(scenario.camera), seed=sc.seed, auto_advance=False, record_history=False
    )
    desired, start_points = teach_points_in_world(world, cfg.task.teach_frames, cfg.task.move_away_frames)
    intr = world.camera.intrinsics
    f_hat = 1.0 + cfg.servo.focal_error_pct / 100.0
    K_hat = np.array(
        [[intr.fx * f_hat, 0, intr.width / 2.0], [0, intr.fy * f_hat, intr.height / 2.0], [0, 0, 1.0]]
    )
    tracker = MarkTracker(desired)
    tracker.start_at(start_points)
    servo = TwoHalfDServo(desired, K_hat, cfg.servo.params())
    T_start, T_goal = world.T_base_camera.copy(), world.T_base_goal
    stages = {
        k: []
        for k in ("render", "render_reference", "detect_blobs", "MarkTracker.update", "TwoHalfDServo.step")
    }
    total = []
    cam = world.camera
    period = 1.0 / rate
    nxt = time.monotonic()
    for i in range(frames):
        nxt += period
        time.sleep(max(0.0, nxt - time.monotonic()))
        s = 0.5 * (1.0 - abs(1.0 - 2.0 * (i % 200) / 200.0))  # back and forth along half the path
        world.set_camera_pose(interpolate_pose(T_start, T_goal, s))
        c0 = time.thread_time_ns()
        cam.renderer = "fast"
        img = world.render().image
        c1 = time.thread_time_ns()
        blobs = detect_blobs(img)
        c2 = time.thread_time_ns()
        pts = tracker.update(blobs.centroids).points
        c3 = time.thread_time_ns()
        servo.step(pts)
        c4 = time.thread_time_ns()
        cam.renderer = "reference"
        world.render()
        c5 = time.thread_time_ns()
        for k, v in zip(stages, (c1 - c0, c5 - c4, c2 - c1, c3 - c2, c4 - c3)):
            stages[k].append(v * 1e-6)
        total.append((c4 - c0) * 1e-6)
    cam.renderer = "fast"
    out = {
        k: {"p50_ms": _pct(v, 50), "p99_ms": _pct(v, 99), "mean_ms": float(np.mean(v))}
        for k, v in stages.items()
    }
    out["sum"] = {"p50_ms": _pct(total, 50), "p99_ms": _pct(total, 99), "mean_ms": float(np.mean(total))}
    out["image"] = [intr.width, intr.height]
    out["frames"] = frames
    return out


def run_cell(cfg, duration: float, base_port: int | None) -> dict:
    plan = plan_cell(cfg, base_port=base_port)
    with Cell(plan) as cell:
        rep = cell.run(duration, True, None, 5.0)
    return rep


def summarise(rep: dict, rate: float) -> dict:
    nodes = rep.get("nodes", {})
    loops = rep.get("loops", {})
    per_node = {}
    for name, h in nodes.items():
        lp = loops.get(name, h.get("loop", {}))
        per_node[name] = {
            "cpu_pct": h.get("cpu", {}).get("mean_pct"),
            "rate_hz": lp.get("rate_hz"),
            "busy_mean_ms": lp.get("busy_mean_ms"),
            "busy_p99_ms": lp.get("busy_p99_ms"),
            "iterations": lp.get("iterations"),
            "deadline_misses": lp.get("deadline_misses"),
        }
    cam = next((k for k in per_node if k.startswith("camera")), None)
    lat = rep.get("latency", {})
    f = rep.get("final", {})
    period_ms = 1e3 / rate
    saturated = [
        k
        for k, v in per_node.items()
        if k != "arm" and ((v["busy_mean_ms"] or 0.0) > 0.9 * period_ms or (v["cpu_pct"] or 0.0) > 90.0)
    ]
    return {
        "converged": bool(rep.get("converged")),
        "elapsed_s": rep.get("elapsed_s"),
        "camera_rate_asked_hz": rate,
        "camera_rate_hz": per_node.get(cam, {}).get("rate_hz"),
        "latency": lat,
        "nodes": per_node,
        "deadline_misses": rep.get("deadline_misses"),
        "final": {
            k: f.get(k) for k in ("image_error_px", "translation_error_m", "rotation_error_deg") if k in f
        },
        "saturated": saturated,
    }


def _f(v, fmt=".2f") -> str:
    return "?" if v is None else format(v, fmt)


def print_run(tag: str, s: dict) -> None:
    lat = s["latency"]
    print(f"[{tag}] converged: {s['converged']} after {_f(s['elapsed_s'], '.1f')} s  final {s['final']}")
    print(
        f"[{tag}] camera: {_f(s['camera_rate_hz'], '.1f')} Hz achieved of {s['camera_rate_asked_hz']:g} Hz asked "
        f"({_f((s['camera_rate_hz'] or 0) / s['camera_rate_asked_hz'], '.2f')})"
    )
    print(
        f"[{tag}] capture -> arm: p50 {_f(lat.get('p50_ms'))} ms  p99 {_f(lat.get('p99_ms'))} ms  "
        f"max {_f(lat.get('max_ms'))} ms  ({lat.get('count', 0)} twists)"
    )
    for name, v in s["nodes"].items():
        print(
            f"[{tag}]   {name:12s} CPU {_f(v['cpu_pct'], '5.1f')} %  loop {_f(v['rate_hz'], '6.1f')} Hz  busy "
            f"{_f(v['busy_mean_ms'])} ms/iteration (p99 {_f(v['busy_p99_ms'])})  deadline misses "
            f"{v['deadline_misses']} of {v['iterations']}"
        )
    print(
        f"[{tag}] saturated (busy > 0.9 camera period or CPU > 90 %): {', '.join(s['saturated']) or 'none'}",
        flush=True,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--config", default="sim-fast", help="a cell config file or shipped name (default sim-fast)"
    )
    ap.add_argument("--camera-rate", type=float, default=None, help="replace [runtime] camera_rate_hz")
    ap.add_argument("--image-scale", type=float, default=None, help="replace [sim] image_scale")
    ap.add_argument("--runs", type=int, default=1, help="cell runs, one after the other (default 1)")
    ap.add_argument("--duration", type=float, default=60.0, help="longest servoing per run, s (default 60)")
    ap.add_argument(
        "--baseline-frames", type=int, default=600, help="frames of the one-process baseline (default 600)"
    )
    ap.add_argument("--base-port", type=int, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    cfg = cell_config(args.config, args.camera_rate, args.image_scale)
    if cfg.sim is None or (cfg.task is not None and cfg.task.kind != "points"):
        print(f"{cfg.source}: bench/fast_cell.py runs a simulated points cell", file=sys.stderr)
        return 2
    rate = cfg.runtime.camera_rate_hz if cfg.runtime and cfg.runtime.camera_rate_hz else 60.0
    load0 = os.getloadavg()
    print(
        f"cell {cfg.cell.name} from {cfg.source}: camera {rate:g} Hz, image scale {cfg.sim.image_scale:g}, "
        f"arm node {cfg.runtime.arm_rate_hz:g} Hz, controller {cfg.sim.controller_version}; load average "
        f"{load0[0]:.2f} on {os.cpu_count()} cores",
        flush=True,
    )
    base = baseline(cfg, args.baseline_frames, rate)
    print(
        f"baseline, one process, {base['frames']} frames {base['image'][0]}x{base['image'][1]} at {rate:g} Hz "
        "(CPU time of the thread, ms p50 / p99):"
    )
    for k, v in base.items():
        if isinstance(v, dict):
            print(f"  {k:20s} {v['p50_ms']:6.2f} / {v['p99_ms']:6.2f}")
    r = base["render"]["p50_ms"] / base["render_reference"]["p50_ms"]
    print(f"  render fast / reference p50: {r:.2f}   (the sum excludes the reference render)", flush=True)
    runs = []
    for i in range(args.runs):
        rep = run_cell(cfg, args.duration, None if args.base_port is None else args.base_port + 20 * i)
        s = summarise(rep, rate)
        print_run(f"run {i + 1}", s)
        lat = s["latency"]
        if lat.get("p50_ms") is not None:
            print(
                f"[run {i + 1}] capture -> arm p50 / baseline sum p50: "
                f"{lat['p50_ms'] / base['sum']['p50_ms']:.2f}",
                flush=True,
            )
        runs.append(s)
    load1 = os.getloadavg()
    print(f"load average {load0[0]:.2f} -> {load1[0]:.2f} (1 min)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(
            json.dumps(
                {
                    "config": cfg.source,
                    "camera_rate_hz": rate,
                    "baseline": base,
                    "runs": runs,
                    "load": [load0[0], load1[0]],
                },
                indent=1,
                default=str,
            )
        )
    return 0 if all(s["converged"] for s in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
