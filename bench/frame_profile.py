"""Per-frame compute, stage by stage, on the pre-rendered frames of bench/latency.py (its baseline
path, "one process"): each stage timed on its own per frame, the current implementation against
the reference one (the previous code path) in the same process, run after run interleaved.

    python bench/frame_profile.py [--task points|lines|both] [--frames 600] [--repeats 3] [--clock cpu|wall]
                                  [--json OUT]

points (board12, pure_rotation): detect_blobs -> MarkTracker.update -> TwoHalfDServo.step.
lines (trihedron + laser spot, lines_laser_generic): TrihedronTracker.update, LaserSpotDetector.detect,
trihedron_orientations, LineServo.step.
Reference: detect_blobs_per_blob (one Python iteration per blob, the implementation before issue 18)
and TrihedronTracker(impl="reference") (the numpy bilinear gather before issue 18). Figures: p50 /
p99 ms over every timed frame; "sum" is the per-frame sum of the stages; ratio = current / reference.
The frames play back and forth along the path so the trackers keep tracking, unpaced (no sleep).
--clock cpu (the default) times each stage in CPU time of the process (every thread: OpenCV's too),
which other jobs on a shared machine perturb far less than wall time (--clock wall).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

# bench/latency.py's frames: run as a script, this file's directory is first on the import path
from latency import _frames, _lines_frames
from servocell.servo.line_laws import LineFeatures, LineLawConfig, LineServo
from servocell.servo.params import TwoHalfDParams
from servocell.servo.trihedron import trihedron_orientations
from servocell.servo.two_half_d import TwoHalfDServo
from servocell.tracking import blobs as blobs_mod
from servocell.tracking.laser_spot import EpipolarLine, LaserSpotDetector
from servocell.tracking.lines import TrihedronTracker
from servocell.tracking.marks import MarkTracker

CLOCKS = {"cpu": time.process_time_ns, "wall": time.perf_counter_ns}
clock = CLOCKS["cpu"]


def points_run(data, n: int, reference: bool) -> tuple[dict, np.ndarray]:
    imgs, desired, start_points, K_hat = data
    detect = blobs_mod.detect_blobs_per_blob if reference else blobs_mod.detect_blobs
    tr = MarkTracker(desired)
    tr.start_at(start_points)
    servo = TwoHalfDServo(desired, K_hat, TwoHalfDParams.from_spec(TwoHalfDParams(z_star_hat=0.5).spec()))
    t = {k: [] for k in ("detect_blobs", "MarkTracker.update", "TwoHalfDServo.step")}
    twists = []
    for i in range(n):
        img = imgs[i % len(imgs)]
        a = clock()
        b = detect(img)
        c = clock()
        st = tr.update(b.centroids)
        d = clock()
        tw = servo.step(st.points).twist
        e = clock()
        t["detect_blobs"].append(c - a)
        t["MarkTracker.update"].append(d - c)
        t["TwoHalfDServo.step"].append(e - d)
        twists.append(np.asarray(tw, float))
    return t, np.array(twists)


def lines_run(data, n: int, reference: bool) -> tuple[dict, np.ndarray]:
    imgs, ts, ss = data
    tr = TrihedronTracker(impl="reference" if reference else "fast")
    tr.initialise(imgs[0], ts["junction_px"], ts["ends_px"])
    det = LaserSpotDetector(EpipolarLine(ts["epipolar_line"]), tuple(ts["image_size"]))
    K = np.asarray(ss["K"])
    law = LineServo(np.asarray(ss["u_star"]), np.asarray(ss["h_bar_star"]), ss["s_star"],
                    LineLawConfig(laser_k=ss["laser_k"]))
    t = {k: [] for k in ("TrihedronTracker.update", "LaserSpotDetector.detect", "trihedron_orientations",
                         "LineServo.step")}
    twists = []
    for i in range(n):
        img = imgs[i % len(imgs)]
        a = clock()
        track = tr.update(img)
        b = clock()
        spot = det.detect(img)
        c = clock()
        o = trihedron_orientations(track.lines, track.junction, track.ends, K)
        d = clock()
        tw = law.step(LineFeatures(o.u, o.h_bar, o.u_l, laser_s=spot.s, laser_confidence=spot.confidence),
                      time.monotonic_ns()).twist
        e = clock()
        for k, v in zip(t, (b - a, c - b, d - c, e - d)):
            t[k].append(v)
        twists.append(np.asarray(tw, float))
    return t, np.array(twists)


def _pct(a_ns) -> dict:
    a = np.asarray(a_ns, float) * 1e-6
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


def profile(run, data, n: int, repeats: int) -> dict:
    """``repeats`` runs of each variant, interleaved (reference, current, reference, ...)."""
    acc = {"reference": {}, "current": {}}
    twists = {}
    for _ in range(repeats):
        for name in ("reference", "current"):
            t, tw = run(data, n, name == "reference")
            twists[name] = tw
            for k, v in t.items():
                acc[name].setdefault(k, []).extend(v)
    out = {}
    for name, t in acc.items():
        stages = {k: _pct(v) for k, v in t.items()}
        stages["sum"] = _pct(np.sum([np.asarray(v) for v in t.values()], axis=0))
        out[name] = stages
    out["twist_max_abs_diff"] = float(np.abs(twists["current"] - twists["reference"]).max())
    return out


def print_table(task: str, res: dict) -> None:
    print(f"\n{task}: per-frame stages, ms of {res['clock']} time (reference = the previous code path, same process)")
    print(f"{'stage':28s} {'ref p50':>8s} {'ref p99':>8s} {'now p50':>8s} {'now p99':>8s} {'p50 ratio':>9s} {'p99 ratio':>9s}")
    for k in res["current"]:
        r, c = res["reference"][k], res["current"][k]
        print(f"{k:28s} {r['p50_ms']:8.3f} {r['p99_ms']:8.3f} {c['p50_ms']:8.3f} {c['p99_ms']:8.3f} "
              f"{c['p50_ms'] / r['p50_ms']:9.2f} {c['p99_ms'] / r['p99_ms']:9.2f}")
    print(f"twist, current vs reference: max |difference| {res['twist_max_abs_diff']:.3g}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", choices=["points", "lines", "both"], default="both")
    ap.add_argument("--frames", type=int, default=600, help="frames per run")
    ap.add_argument("--repeats", type=int, default=3, help="runs of each variant, interleaved")
    ap.add_argument("--clock", choices=sorted(CLOCKS), default="cpu")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    global clock
    clock = CLOCKS[args.clock]
    out = {"frames": args.frames, "repeats": args.repeats, "clock": args.clock}
    tasks = ["points", "lines"] if args.task == "both" else [args.task]
    for task in tasks:
        data = _frames() if task == "points" else _lines_frames()
        imgs = data[0]
        print(f"task {task}: {len(imgs)} frames {imgs.shape[2]}x{imgs.shape[1]} mono8, {args.frames} per run, "
              f"{args.repeats} runs per variant", flush=True)
        out[task] = profile(points_run if task == "points" else lines_run, data, args.frames, args.repeats)
        out[task]["clock"] = args.clock
        print_table(task, out[task])
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
