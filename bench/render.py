"""Rendering speed of the synthetic camera at 640x480 mono, on one core.

Cases (same run, same machine):
  baseline       np.zeros((480, 640), uint8) + cv2.GaussianBlur(sigma 1): the floor of any frame;
  board12        the 12-mark board (scenario pure_rotation), clean, then with noise 2 + blur 0.8;
  trihedron      the trihedron with the laser spot (scenario lines_laser_generic), clean / noisy;
  *_loop         a closed-loop iteration: camera.read() (world stepped one frame period at 500 Hz
                 physics, frame rendered) + truth() + speed_camera(): what a 60 fps loop pays;
  board12 320x240  the fast cell's camera (deploy/sim-fast.toml: image_scale 0.5).
Each render case runs with the fast path (renderer="fast", the default) and the reference renderer,
interleaved (fast, reference, fast, reference: --repeats pairs), and prints the ratio of their CPU
times; the trihedron and the board have no texture, so both paths draw them (the same image:
tests/test_sim_render_fast.py).

OpenCV is limited to one thread (cv2.setNumThreads(1)) so that the figures are single-core.

    python bench/render.py [--frames 300] [--threads 1] [--repeats 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np


import cv2  # noqa: E402

from servocell.sim.scenario import build_world  # noqa: E402


def timeit(fn, n: int) -> tuple[np.ndarray, float]:
    """Wall-clock time of each call (s), and the mean CPU time of this thread per call (s)."""
    for _ in range(min(10, n)):  # warm-up
        fn()
    out = np.empty(n)
    c0 = time.thread_time()
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out, (time.thread_time() - c0) / n


def report(name: str, res: tuple[np.ndarray, float]) -> None:
    dt, cpu = res
    ms = dt * 1e3
    print(f"{name:28s} {1.0 / dt.mean():7.1f} frames/s  wall mean {ms.mean():6.2f} ms  median {np.median(ms):6.2f} ms"
          f"  p95 {np.percentile(ms, 95):6.2f} ms  | cpu {cpu * 1e3:6.2f} ms = {1.0 / cpu:6.1f} frames/s")


def stages(w, n: int) -> None:
    """The fast path's stages on one frame of the world, each called n times (CPU ms per call)."""
    cam, scene, T = w.camera, w.scene, w.T_camera_object
    cam.renderer = "fast"
    cam.render(scene, T)  # its buffers
    faces, _ = cam._prepare_faces_fast(scene, T)
    canvas = np.full((cam.intrinsics.height, cam.intrinsics.width), 110.0, np.float32)
    parts = {"face geometry + painter's order": lambda: cam._prepare_faces_fast(scene, T),
             f"{len(faces)} faces drawn": lambda: [cam._draw_face_fast(canvas, d) for d in faces],
             f"{len(scene.marks)} marks drawn": lambda: cam._draw_marks_fast(canvas, scene.marks, T[:3, :3],
                                                                         T[:3, 3], faces),
             "whole render": lambda: cam.render(scene, T)}
    print(f"fast path stages, {cam.intrinsics.width}x{cam.intrinsics.height}: " + ", ".join(
        f"{k} {timeit(f, n)[1] * 1e3:.2f} ms" for k, f in parts.items()), flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Synthetic camera rendering speed (640x480 mono, one core).")
    ap.add_argument("--frames", type=int, default=300, help="frames per case (default 300)")
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1: single core)")
    ap.add_argument("--repeats", type=int, default=2, help="fast / reference pairs per case (default 2)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(args.threads)
    n = args.frames
    print(f"synthetic camera, 640x480 mono8, {n} frames per case, OpenCV threads = {args.threads}, "
          f"OpenCV {cv2.__version__}, numpy {np.__version__}, load average {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} cores (wall times suffer from other load; cpu = this thread's CPU time)")

    def baseline():
        img = np.zeros((480, 640), np.uint8)
        cv2.GaussianBlur(img, (0, 0), 1.0)

    report("baseline zeros+GaussianBlur", timeit(baseline, n))
    noisy = {"effects": {"noise_sigma": 2.0, "blur_sigma": 0.8}}
    half = {"camera": {"fx": 400.0, "fy": 400.0, "cx": 160.0, "cy": 120.0, "width": 320, "height": 240}}
    cases = [("board12", "pure_rotation", None), ("board12 noisy", "pure_rotation", noisy),
             ("board12 320x240", "pure_rotation", half),
             ("trihedron+laser", "lines_laser_generic", None),
             ("trihedron+laser noisy", "lines_laser_generic", noisy)]
    for label, scen, ov in cases:
        w = build_world(scen, overrides=ov)
        cpu = {"fast": [], "reference": []}
        for _ in range(args.repeats):
            for r in ("fast", "reference"):
                w.camera.renderer = r
                res = timeit(w.render, n)
                cpu[r].append(res[1])
                report(f"{label} [{r}]", res)
        f, ref = np.median(cpu["fast"]), np.median(cpu["reference"])
        print(f"{label}: fast {f * 1e3:.2f} ms / reference {ref * 1e3:.2f} ms CPU per frame = {f / ref:.2f}",
              flush=True)
    stages(build_world("pure_rotation", overrides=half), n)
    for label, scen in (("board12", "pure_rotation"), ("trihedron+laser", "lines_laser_generic")):
        w = build_world(scen, overrides=noisy)
        twist = np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.02])

        def loop(w=w):
            f = w.camera.read()
            w.truth()
            w.speed_camera(twist)
            return f

        report(f"{label} noisy loop", timeit(loop, n))
    print("a closed loop at 60 frames/s needs < 16.7 ms per frame in total (render + tracking + control)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
