"""Per-frame compute, stage by stage, on the pre-rendered frames of bench/latency.py (its baseline
path, "one process"): each stage timed on its own per frame, the current implementation against
the reference one (the previous code path) in the same process, run after run interleaved.

    python bench/frame_profile.py [--task points|lines|both] [--frames 600] [--repeats 3] [--clock cpu|wall]
                                  [--json OUT]

points (board12, pure_rotation): detect_blobs -> MarkTracker.update -> TwoHalfDServo.step.
lines (trihedron + laser spot, lines_laser_generic): TrihedronTracker.update, LaserSpotDetector.detect,
trihedron_orientations, LineServo.step.
Reference: detect_blobs_per_blob (one Python iteration per blob, the implementation before issue 18)
for points; for lines every stage's impl="reference" (TrihedronTracker, LaserSpotDetector,
trihedron_orientations, LineServo: the code paths before issue 18). Figures: p50 / p99 ms over every
timed frame; "sum" is the per-frame sum of the stages; ratio = current / reference. The frames play
back and forth along the path so the trackers keep tracking, unpaced (no sleep); the line law's
clock advances 1/60 s per frame. --clock cpu (the default) times each stage in CPU time of the
process (every thread: OpenCV's too), which other jobs on a shared machine perturb far less than
wall time (--clock wall). The load average is printed before and after (other jobs slow every
stage: compare the ratios). lines also prints the Python-heap memory of one frame (tracemalloc).
"""

from __future__ import annotations

import argparse
import json
import os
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


def _lines_pipeline(data, reference: bool):
    """The lines path's objects, the current or the reference implementation of every stage."""
    imgs, ts, ss = data
    impl = "reference" if reference else "fast"
    tr = TrihedronTracker(impl=impl)
    tr.initialise(imgs[0], ts["junction_px"], ts["ends_px"])
    det = LaserSpotDetector(EpipolarLine(ts["epipolar_line"]), tuple(ts["image_size"]), impl=impl)
    K = np.asarray(ss["K"])
    law = LineServo(np.asarray(ss["u_star"]), np.asarray(ss["h_bar_star"]), ss["s_star"],
                    LineLawConfig(laser_k=ss["laser_k"]), impl=impl)
    return tr, det, K, law, impl


def lines_run(data, n: int, reference: bool) -> tuple[dict, np.ndarray]:
    imgs = data[0]
    tr, det, K, law, impl = _lines_pipeline(data, reference)
    t = {k: [] for k in ("TrihedronTracker.update", "LaserSpotDetector.detect", "trihedron_orientations",
                         "LineServo.step")}
    twists = []
    t_ns = 0
    for i in range(n):
        img = imgs[i % len(imgs)]
        t_ns += 16_666_667  # the law's clock: a 60 Hz camera (the same for both variants)
        a = clock()
        track = tr.update(img)
        b = clock()
        spot = det.detect(img)
        c = clock()
        o = trihedron_orientations(track.lines, track.junction, track.ends, K, impl=impl)
        d = clock()
        tw = law.step(LineFeatures(o.u, o.h_bar, o.u_l, laser_s=spot.s, laser_confidence=spot.confidence),
                      t_ns).twist
        e = clock()
        for k, v in zip(t, (b - a, c - b, d - c, e - d)):
            t[k].append(v)
        twists.append(np.asarray(tw, float))
    return t, np.array(twists)


def lines_allocations(data, frames: int = 60) -> dict:
    """Python-heap memory of one frame of the lines path (numpy's array buffers included; OpenCV's own
    are not seen), by tracemalloc after a warm-up: the peak above the frame's start (the frame's
    working memory: every temporary array alive at once) and what is still held at its end."""
    import tracemalloc

    imgs = data[0]
    out = {}
    for name in ("reference", "current"):
        tr, det, K, law, impl = _lines_pipeline(data, name == "reference")
        peak, kept = [], []
        tracemalloc.start()
        for i in range(frames + 5):
            img = imgs[i % len(imgs)]
            tracemalloc.reset_peak()
            c0 = tracemalloc.get_traced_memory()[0]
            track = tr.update(img)
            spot = det.detect(img)
            o = trihedron_orientations(track.lines, track.junction, track.ends, K, impl=impl)
            law.step(LineFeatures(o.u, o.h_bar, o.u_l, laser_s=spot.s, laser_confidence=spot.confidence),
                     (i + 1) * 16_666_667)
            c1, p1 = tracemalloc.get_traced_memory()
            if i >= 5:
                peak.append(p1 - c0)
                kept.append(c1 - c0)
        tracemalloc.stop()
        out[name] = {"peak_kB_p50": float(np.median(peak)) / 1e3, "peak_kB_max": float(np.max(peak)) / 1e3,
                     "kept_kB_p50": float(np.median(kept)) / 1e3}
    return out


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
    out = {"frames": args.frames, "repeats": args.repeats, "clock": args.clock,
           "load_before": list(os.getloadavg())}
    print("load average before: " + " ".join(f"{x:.2f}" for x in out["load_before"]), flush=True)
    tasks = ["points", "lines"] if args.task == "both" else [args.task]
    for task in tasks:
        data = _frames() if task == "points" else _lines_frames()
        imgs = data[0]
        print(f"task {task}: {len(imgs)} frames {imgs.shape[2]}x{imgs.shape[1]} mono8, {args.frames} per run, "
              f"{args.repeats} runs per variant", flush=True)
        out[task] = profile(points_run if task == "points" else lines_run, data, args.frames, args.repeats)
        out[task]["clock"] = args.clock
        print_table(task, out[task])
        if task == "lines":
            out[task]["allocations"] = al = lines_allocations(data)
            for name, a in al.items():
                print(f"allocations per frame, {name:9s}: Python heap peak {a['peak_kB_p50']:.0f} kB "
                      f"(max {a['peak_kB_max']:.0f}), still held after the frame {a['kept_kB_p50']:.1f} kB "
                      "(tracemalloc)")
    out["load_after"] = list(os.getloadavg())
    print("load average after: " + " ".join(f"{x:.2f}" for x in out["load_after"]), "(1, 5, 15 min; 2 cores)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
