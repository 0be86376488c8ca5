"""Latency of the cell runtime: frame capture -> features -> twist -> arm command, every node in its
own spawned process over Zenoh (loopback peers, shared memory on), against the same path called in
one process (the baseline) in the same run; the bus with mTLS and access control (the default cell's,
ephemeral keys) and without, one after the other in the same run (--security both, the default).

    python bench/latency.py [--task points|lines] [--frames 3000] [--rate 60] [--arm-rate 500]
                            [--security both|mtls|none] [--json OUT]

Frames: 640x480 mono renders along a path between the start pose and the goal, played back and forth
at --rate by a camera node (so the tracker keeps tracking): board12 (pure_rotation) for the points
task, the trihedron with the laser spot (lines_laser_generic) for the lines task; tracker and servo
core as in the cell; the arm node drives a NullArm (records commands) at --arm-rate.
Latency is taken at the arm node, from the frame's capture stamp to the moment the twist computed
from it is handed to the Arm (``p50_ms`` ...), and to its arrival (``arrival``); ``added`` is the
distributed figure minus the baseline's at the same percentile (it includes the CPU contention of
four processes on two cores); ``hops`` are the publish -> arrival times of each key (the publish
time travels as the Zenoh attachment), ``transport_sum`` their sum: the cost of the bus itself.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from servocell.cell.config import RuntimeSection, TaskSection
from servocell.cell.procedures.sim_teach import move_away_lines, teach_lines_in_world, teach_points_in_world
from servocell.cell.runtime.bus import BusConfig
from servocell.cell.runtime.plan import CellPlan
from servocell.cell.runtime.specs import ArmNodeSpec, CameraNodeSpec, ServoNodeSpec, TrackerNodeSpec
from servocell.cell.runtime.supervisor import Cell
from servocell.servo.line_laws import LineFeatures, LineLawConfig, LineServo
from servocell.servo.params import TwoHalfDParams
from servocell.servo.trihedron import trihedron_orientations
from servocell.servo.two_half_d import TwoHalfDServo
from servocell.sim.devices.null_arm import NullArm
from servocell.sim.devices.world_camera import interpolate_pose
from servocell.sim.scenario import build_world
from servocell.tracking.blobs import detect_blobs
from servocell.tracking.laser_spot import EpipolarLine, LaserSpotDetector
from servocell.tracking.lines import TrihedronTracker
from servocell.tracking.marks import MarkTracker


def _frames(n_path: int = 90):
    world = build_world("pure_rotation", auto_advance=False, record_history=False)
    intr = world.camera.intrinsics
    K_hat = np.array([[intr.fx * 1.2, 0, intr.width / 2], [0, intr.fy * 1.2, intr.height / 2], [0, 0, 1.0]])
    T_start = world.T_base_camera
    task = TaskSection()
    desired, start_points = teach_points_in_world(world, task.teach_frames, task.move_away_frames)
    imgs = []
    for k in range(n_path):
        world.set_camera_pose(interpolate_pose(T_start, world.T_base_goal, 0.5 * k / n_path))
        imgs.append(world.render().image)
    imgs = imgs + imgs[-2:0:-1]  # back and forth: consecutive frames stay close for the tracker
    return np.array(imgs), desired, start_points, K_hat


def _lines_frames(n_path: int = 90):
    """Trihedron renders (laser on) along half the path start -> goal, and the taught features."""
    world = build_world("lines_laser_generic", auto_advance=False, record_history=False)
    world.laser.on()
    T_start = world.T_base_camera
    taught = teach_lines_in_world(world, 10)
    move_away_lines(world, taught.tracker, T_start, 120)
    imgs = []
    for k in range(n_path):
        world.set_camera_pose(interpolate_pose(T_start, world.T_base_goal, 0.5 * k / n_path))
        imgs.append(world.render().image)
    imgs = imgs + imgs[-2:0:-1]
    intr = world.camera.intrinsics
    tracker = {"task": "lines", "junction_px": taught.tracker.J.tolist(), "ends_px": taught.tracker.E.tolist(),
               "epipolar_line": list(taught.epipolar_line), "image_size": [intr.width, intr.height]}
    servo = {"task": "lines", "u_star": taught.u_star.tolist(), "h_bar_star": taught.h_bar_star.tolist(),
             "s_star": taught.s_star, "laser_k": taught.laser_k, "K": world.camera.K.tolist(), "law": {}}
    return np.array(imgs), tracker, servo


def baseline_lines(imgs, tracker_spec: dict, servo_spec: dict, n: int, rate: float) -> dict:
    """The lines path in one process: edges + spot -> u_i, h_bar_i -> line law -> arm call."""
    tr = TrihedronTracker()
    tr.initialise(imgs[0], tracker_spec["junction_px"], tracker_spec["ends_px"])
    det = LaserSpotDetector(EpipolarLine(tracker_spec["epipolar_line"]), tuple(tracker_spec["image_size"]))
    K = np.asarray(servo_spec["K"])
    law = LineServo(np.asarray(servo_spec["u_star"]), np.asarray(servo_spec["h_bar_star"]), servo_spec["s_star"],
                    LineLawConfig(laser_k=servo_spec["laser_k"]))
    def step(img, t0):
        t = tr.update(img)
        spot = det.detect(img)
        o = trihedron_orientations(t.lines, t.junction, t.ends, K)
        return law.step(LineFeatures(o.u, o.h_bar, o.u_l, laser_s=spot.s, laser_confidence=spot.confidence), t0).twist

    return _paced(imgs, n, rate, step)


def _paced(imgs, n: int, rate: float, step) -> dict:
    """Latency of ``step(image, t0_ns) -> twist`` + the arm call, one frame every 1/rate s."""
    arm = NullArm()
    lat = []
    period = 1.0 / rate
    nxt = time.monotonic()
    for i in range(n):
        nxt += period
        time.sleep(max(0.0, nxt - time.monotonic()))
        t0 = time.monotonic_ns()
        arm.speed_camera(step(imgs[i % len(imgs)], t0))
        lat.append(time.monotonic_ns() - t0)
    return _stats(lat)


def _stats(a_ns) -> dict:
    a = np.asarray(a_ns, float) * 1e-6
    return {"count": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()), "mean_ms": float(a.mean())}


def baseline(imgs, desired, start_points, K_hat, n: int, rate: float, law: dict) -> dict:
    """The same path in one process: detect -> track -> law -> arm call, paced at the same rate."""
    tr = MarkTracker(desired)
    tr.start_at(start_points)
    servo = TwoHalfDServo(desired, K_hat, TwoHalfDParams.from_spec(law))
    return _paced(imgs, n, rate, lambda img, t0: servo.step(tr.update(detect_blobs(img).centroids).points).twist)


def distributed(imgs_path: str, tracker_spec: dict, servo_spec: dict, n: int, rate: float, arm_rate: float,
                base_port: int, secure: bool = True) -> dict:
    specs = [
        CameraNodeSpec({"camera": "replay", "images_path": imgs_path, "name": "cam0"}, rate, paced=True,
                       hold_until_running=True),
        TrackerNodeSpec(camera="cam0", frame_budget_s=1.0 / rate, **tracker_spec),
        ServoNodeSpec(camera="cam0", max_feature_age_s=0.05, rate_hz=rate, **servo_spec),
        ArmNodeSpec({"arm": "null"}, rate_hz=arm_rate, max_data_age_s=0.1, twist_timeout_s=0.1,
                    watch=("camera_cam0", "tracker", "servo")),
    ]
    plan = CellPlan(BusConfig("bench", base_port=base_port, secure=secure), specs, runtime=RuntimeSection())
    with Cell(plan) as cell:
        cell.arm()
        if not cell.wait_running(20.0):
            raise RuntimeError(f"arm node not running: {cell.node_health('arm')}")
        # the camera started before the arm: restart the count on the arm node's figures
        t_end = time.monotonic() + n / rate + 60.0
        cell.wait(lambda: cell.node_health("arm").get("latency", {}).get("count", 0) >= n, t_end - time.monotonic(),
                  poll_s=0.2)
        time.sleep(0.3)
        rep = cell.report(0.0)
        cell.stop("bench done")
    arm = rep["nodes"].get("arm", {})
    hops = {}
    for node in ("tracker", "servo", "arm"):
        hops.update(rep["nodes"].get(node, {}).get("hop", {}))
    return {"latency": arm.get("latency", {}), "arrival": arm.get("latency_arrival", {}), "hops": hops,
            "deadline_misses": rep["deadline_misses"], "loops": rep["loops"], "malformed": rep["malformed"],
            "cpu_pct": {k: v.get("cpu", {}).get("mean_pct") for k, v in rep["nodes"].items()},
            "frames_in_shared_memory": [rep["nodes"].get("tracker", {}).get("counters", {}).get(k, 0)
                                        for k in ("frames_in_shared_memory", "frames_received")]}


def _print_run(mode: str, dist: dict, base: dict) -> None:
    lat = dist["latency"]
    added = {k: lat.get(k, float("nan")) - base[k] for k in ("p50_ms", "p99_ms", "max_ms")}
    print(f"[{mode}] separate processes over Zenoh: p50 {lat.get('p50_ms', float('nan')):.2f} ms  "
          f"p99 {lat.get('p99_ms', float('nan')):.2f} ms  max {lat.get('max_ms', float('nan')):.2f} ms  "
          f"({lat.get('count', 0)} frames)")
    print(f"[{mode}] added by the runtime: p50 {added['p50_ms']:.2f} ms  p99 {added['p99_ms']:.2f} ms  "
          f"max {added['max_ms']:.2f} ms")
    for key, h in dist["hops"].items():
        print(f"[{mode}]   hop {key}: p50 {h.get('p50_ms', float('nan')):.2f} ms  p99 {h.get('p99_ms', float('nan')):.2f} ms  "
              f"max {h.get('max_ms', float('nan')):.2f} ms")
    shm, got = dist["frames_in_shared_memory"]
    print(f"[{mode}] frames that reached the tracker in Zenoh's shared memory: {shm} of {got}")
    iters = {k: v.get("iterations", 0) for k, v in dist["loops"].items()}
    print(f"[{mode}] deadline misses: " + ", ".join(
        f"{k} {n} of {iters.get(k, 0)} ({100.0 * n / max(iters.get(k, 0), 1):.2f} %)"
        for k, n in dist["deadline_misses"].items()))
    print(f"[{mode}] CPU, % of one core per node process (mean over the run): " + ", ".join(
        f"{k} {v:.1f}" for k, v in dist["cpu_pct"].items() if v is not None), flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", choices=["points", "lines"], default="points")
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--arm-rate", type=float, default=500.0)
    ap.add_argument("--base-port", type=int, default=28700)
    ap.add_argument("--security", choices=["both", "mtls", "none"], default="both",
                    help="the bus with mTLS + access control (the default cell's), without, or both in turn "
                         "(the difference is printed)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.task == "points":
        imgs, desired, start_points, K_hat = _frames()
        law = TwoHalfDParams(z_star_hat=0.5).spec()  # the law's defaults (servo/params.py)
        tracker_spec = {"desired": desired.tolist(), "start_points": start_points.tolist()}
        servo_spec = {"desired": desired.tolist(), "K_hat": K_hat.tolist(), "law": law}
    else:
        imgs, tracker_spec, servo_spec = _lines_frames()
    with tempfile.TemporaryDirectory() as d:
        path = str(Path(d) / "frames.npy")
        np.save(path, imgs)
        print(f"task {args.task}: {len(imgs)} frames {imgs.shape[2]}x{imgs.shape[1]} mono8, {args.frames} frames at {args.rate} Hz, "
              f"arm node at {args.arm_rate} Hz", flush=True)
        nb = min(args.frames, 1200)
        if args.task == "points":
            base = baseline(imgs, desired, start_points, K_hat, nb, args.rate, law)
        else:
            base = baseline_lines(imgs, tracker_spec, servo_spec, nb, args.rate)
        print(f"baseline (one process): p50 {base['p50_ms']:.2f} ms  p99 {base['p99_ms']:.2f} ms  max {base['max_ms']:.2f} ms",
              flush=True)
        modes = {"both": ["none", "mtls"], "mtls": ["mtls"], "none": ["none"]}[args.security]
        runs = {}
        for i, mode in enumerate(modes):
            runs[mode] = distributed(path, tracker_spec, servo_spec, args.frames, args.rate, args.arm_rate,
                                     args.base_port + 20 * i, secure=mode == "mtls")
            _print_run(mode, runs[mode], base)
    dist = runs[modes[-1]]
    lat = dist["latency"]
    out = {
        "task": args.task, "frames": lat.get("count", 0), "rate_hz": args.rate, "arm_rate_hz": args.arm_rate,
        "image": [int(imgs.shape[2]), int(imgs.shape[1])], "security": modes[-1],
        "p50_ms": lat.get("p50_ms"), "p99_ms": lat.get("p99_ms"), "max_ms": lat.get("max_ms"),
        "added": {k: lat.get(k, float("nan")) - base[k] for k in ("p50_ms", "p99_ms", "max_ms")},
        "arrival": dist["arrival"], "hops": dist["hops"],
        "transport_sum": {k: float(sum(h.get(k, 0.0) for h in dist["hops"].values())) for k in ("p50_ms", "p99_ms")},
        "baseline": base,
        "deadline_misses": dist["deadline_misses"], "loops": dist["loops"],
        "cpu_pct": dist["cpu_pct"],
        "runs": {m: {"latency": r["latency"], "hops": r["hops"], "deadline_misses": r["deadline_misses"],
                     "cpu_pct": r["cpu_pct"]}
                 for m, r in runs.items()},
    }
    if len(runs) == 2:
        a, b = runs["none"]["latency"], runs["mtls"]["latency"]
        out["mtls_minus_none"] = {k: b.get(k, float("nan")) - a.get(k, float("nan")) for k in ("p50_ms", "p99_ms")}
        print(f"mTLS + access control minus unauthenticated: p50 {out['mtls_minus_none']['p50_ms']:+.2f} ms  "
              f"p99 {out['mtls_minus_none']['p99_ms']:+.2f} ms  (ratio p50 {b['p50_ms'] / a['p50_ms']:.3f})")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
