"""The recorder's CPU cost with and without the Foxglove channels (cell/runtime/foxglove_channels.py).

    .venv/bin/python bench/recorder_cost.py [--input RUN.mcap | --duration 12] [--noise 0 2] [--repeats 3]
                                             [--json OUT]

The messages of a real ``servocell run --record`` (made first with ``--duration`` seconds unless
``--input`` names one; the simulated cell: 640 x 480 mono8 frames at 30 Hz, features, twists, arm states
at 125 Hz, health) are fed, in their recorded order and as fast as the writer takes them, to a
Recorder on a stand-in session (no Zenoh: the subscriber callback is called directly), once writing
the raw ``servocell.v1`` channels only (``foxglove=False``) and once with the Foxglove and JSON
channels. The figure is the process CPU time from the recorder's start to its closed file (the
writer thread, its zstd compression, and the feeding loop, which is the same in both modes: shown
on its own as ``feeding only``), per recorded frame and as a share of one core at the recording's
frame rate. ``--noise S`` re-encodes the frames with Gaussian noise of S grey levels first (the
simulated camera renders noise-free images, which zstd compresses far better than a real camera's).
The derived messages' own cost (decode + build + encode, no writing) is shown per message type, and
the image message alone as RawImage (what the recorder writes) or a JPEG / PNG CompressedImage.

CPU time, not wall time, and the least of ``--repeats`` interleaved passes, so other jobs on the machine
change it less; still, they do (caches, a shared core): run it a few times, on a quiet machine.
Figures measured are in docs/runtime.md ("Recording and replay").
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.record import Recorder, read_recording

SERVOCELL = [sys.executable, "-c", "import sys; from servocell.cell.cli import main; sys.exit(main(sys.argv[1:]))"]


class _Sample:
    __slots__ = ("_d", "key_expr", "payload")

    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr, self.payload, self._d = key, self, data

    def to_bytes(self) -> bytes:
        return self._d


class _Session:
    """What the Recorder uses of a Zenoh session: one subscriber, called by the feeding loop."""

    def declare_subscriber(self, _key, callback):
        self.callback = callback
        return self

    def undeclare(self) -> None:
        pass


def _make_recording(path: Path, duration: float, base_port: int) -> None:
    cmd = [*SERVOCELL, "run", "--duration", str(duration), "--record", str(path), "--base-port", str(base_port),
           "--quiet", "--no-exit-on-convergence"]
    print("recording:", " ".join(cmd[3:]), flush=True)
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=duration + 180, check=False)
    if p.returncode not in (0, 1) or not path.exists():
        raise SystemExit(f"servocell run failed (exit {p.returncode}):\n{p.stderr[-3000:]}")


def _with_noise(msgs: list, sigma: float, seed: int = 0) -> list:
    """The frames re-encoded with Gaussian noise (same headers: sequence numbers, stamps, ids)."""
    if sigma <= 0:
        return msgs
    rng = np.random.default_rng(seed)
    out = []
    for k, t, d in msgs:
        if k.endswith("/frame"):
            m = msg.decode(d)
            img = np.clip(m.body.image + rng.normal(0.0, sigma, m.body.image.shape), 0, 255).astype(np.uint8)
            d = msg.encode_frame(m.header.seq, m.header.stamp_ns, img, m.body.frame_id, m.body.encoding)
        out.append((k, t, d))
    return out


def _feed(callback, samples: list, queue_of=None) -> None:
    for s in samples:
        if queue_of is not None:
            while queue_of.qsize() > 1000:  # the recorder drops what its queue cannot hold: keep it below
                time.sleep(0.0005)
        callback(s)


def _run(mode: str, cell: str, meta: dict, samples: list, out: Path) -> dict:
    t0, w0 = time.process_time(), time.perf_counter()
    if mode == "feeding only":
        _feed(lambda s: s.payload.to_bytes(), samples)
        return {"cpu_s": time.process_time() - t0, "wall_s": time.perf_counter() - w0, "bytes": 0, "dropped": 0}
    session = _Session()
    rec = Recorder(session, cell, str(out), meta, foxglove=(mode == "foxglove"))
    try:
        _feed(session.callback, samples, rec._q)
    finally:
        rec.close()
    return {"cpu_s": time.process_time() - t0, "wall_s": time.perf_counter() - w0, "bytes": out.stat().st_size,
            "dropped": rec.dropped, "messages": rec.count, "derived": rec.derived, "derive_errors": rec.derive_errors}


def _derive_costs(cell: str, meta: dict, msgs: list) -> dict:
    from servocell.cell.runtime.foxglove_channels import FoxgloveChannels

    fox = FoxgloveChannels(cell, meta)
    per = collections.defaultdict(list)
    for k, _t, d in msgs:
        t0 = time.thread_time_ns()  # CPU time of this thread: other jobs on the machine change it less
        try:
            m = msg.decode(d)
        except msg.MessageError:
            continue
        fox.derive(k, m)
        per[m.header.type.name].append(time.thread_time_ns() - t0)
    return {name: {"count": len(v), "median_us": statistics.median(v) * 1e-3,
                   "p99_us": float(np.percentile(v, 99)) * 1e-3} for name, v in sorted(per.items())}


def _image_formats(frames: list[bytes], repeats: int) -> dict:
    """Each frame written raw to an mcap Writer (the recorder's settings), then as its Foxglove image:
    nothing, a RawImage copy, a JPEG (quality 90) or PNG (level 1) CompressedImage; process CPU per
    frame and file bytes per frame. (The recorder writes RawImage: see the module's docstring.)"""
    import io

    import cv2
    import foxglove.messages as fm
    from mcap.writer import Writer

    out: dict[str, dict] = {}
    decoded = [msg.decode(d).body for d in frames]
    for fmt in [f for _ in range(repeats) for f in ("none", "RawImage", "JPEG", "PNG")]:  # interleaved
        f = io.BytesIO()
        w = Writer(f, chunk_size=Recorder.CHUNK_BYTES)
        w.start()
        raw = w.register_channel("frame", "servocell.v1", 0)
        cls = fm.RawImage if fmt == "RawImage" else fm.CompressedImage
        img_ch = w.register_channel("image", "protobuf", w.register_schema(cls.get_schema().name, "protobuf",
                                                                            cls.get_schema().data))
        t0 = time.process_time()
        for i, (d, b) in enumerate(zip(frames, decoded)):
            w.add_message(raw, i, d, i)
            if fmt == "RawImage":
                h, wd = b.image.shape[:2]
                ch = 1 if b.image.ndim == 2 else 3
                data = fm.RawImage(width=wd, height=h, encoding=b.encoding, step=wd * ch,
                                   data=b.image.tobytes()).encode()
            elif fmt == "JPEG":
                jpeg = cv2.imencode(".jpg", b.image, [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
                data = fm.CompressedImage(format="jpeg", data=jpeg.tobytes()).encode()
            elif fmt == "PNG":
                png = cv2.imencode(".png", b.image, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1]
                data = fm.CompressedImage(format="png", data=png.tobytes()).encode()
            else:
                continue
            w.add_message(img_ch, i, data, i)
        w.finish()
        cpu = (time.process_time() - t0) / len(frames) * 1e3
        prev = out.get(fmt, {}).get("cpu_ms_per_frame", float("inf"))
        out[fmt] = {"cpu_ms_per_frame": min(cpu, prev), "kB_per_frame": f.tell() / len(frames) / 1e3}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--input", help="a `servocell run --record` file (default: make one)")
    ap.add_argument("--duration", type=float, default=12.0, help="seconds of `servocell run` to record (default 12)")
    ap.add_argument("--base-port", type=int, default=28700)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 2.0],
                    help="Gaussian noise (grey levels) added to the frames, one pass per value (default 0 2)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = Path(args.input) if args.input else tmp / "run.mcap"
        if not args.input:
            _make_recording(src, args.duration, args.base_port)
        meta, msgs = read_recording(str(src))
        cell = meta.get("cell", "sim")
        frame_times = [t for k, t, _ in msgs if k.endswith("/frame")]
        frames = len(frame_times)
        if frames < 2:
            raise SystemExit(f"{src}: fewer than 2 frames recorded")
        span = (msgs[-1][1] - msgs[0][1]) * 1e-9
        fps = (frames - 1) / ((frame_times[-1] - frame_times[0]) * 1e-9)
        what = src if args.input else f"servocell run --duration {args.duration:g}"
        print(f"input: {what}: {len(msgs)} messages in "
              f"{span:.1f} s, {frames} frames at {fps:.1f} Hz (cell {cell!r}); CPU: {os.cpu_count()} cores, load "
              f"average {os.getloadavg()[0]:.1f}")
        results = {"input": {"messages": len(msgs), "frames": frames, "span_s": span, "frame_rate_hz": fps},
                   "passes": []}
        for sigma in args.noise:
            data = _with_noise(msgs, sigma)
            samples = [_Sample(k, d) for k, _t, d in data]
            runs: dict[str, list[dict]] = collections.defaultdict(list)
            for r in range(args.repeats):  # interleaved; the least CPU of the passes: the least disturbed one
                for mode in ("feeding only", "raw", "foxglove"):
                    runs[mode].append(_run(mode, cell, meta, samples, tmp / f"out-{mode}-{r}.mcap"))
            med = {mode: {k: min(x[k] for x in v) for k in ("cpu_s", "wall_s", "bytes")} for mode, v in runs.items()}
            dropped = {mode: sum(x["dropped"] for x in v) for mode, v in runs.items()}
            print(f"\nframes {'as rendered' if sigma <= 0 else f'+ noise sigma {sigma:g} grey levels'}; "
                  f"least of {args.repeats} passes")
            # the share of a core: the CPU per frame (all messages included) at the frames' own rate
            print(f"  {'mode':14s} {'CPU s':>7s} {'ms/frame':>9s} {f'core @{fps:.0f} Hz':>12s} {'file MB':>8s} "
                  f"{'kB/frame':>9s}")
            for mode in ("feeding only", "raw", "foxglove"):
                m = med[mode]
                print(f"  {mode:14s} {m['cpu_s']:7.2f} {m['cpu_s'] / frames * 1e3:9.3f} "
                      f"{100 * m['cpu_s'] / frames * fps:11.1f}% {m['bytes'] / 1e6:8.2f} "
                      f"{m['bytes'] / frames / 1e3:9.1f}")
            feed = med["feeding only"]["cpu_s"]
            ratio = med["foxglove"]["cpu_s"] / med["raw"]["cpu_s"]
            ratio_net = (med["foxglove"]["cpu_s"] - feed) / max(med["raw"]["cpu_s"] - feed, 1e-9)
            extra = (med["foxglove"]["cpu_s"] - med["raw"]["cpu_s"]) / frames * 1e3
            print(f"  foxglove / raw CPU: {ratio:.2f} ({ratio_net:.2f} without the feeding loop); "
                  f"+{extra:.3f} ms per frame; file x{med['foxglove']['bytes'] / med['raw']['bytes']:.2f}; "
                  f"dropped {dropped['raw']} / {dropped['foxglove']}")
            fmts = _image_formats([d for k, _t, d in data if k.endswith("/frame")], args.repeats)
            base = fmts["none"]
            print("  the image message alone (raw frame + it, an mcap Writer): " + "; ".join(
                f"{n} +{v['cpu_ms_per_frame'] - base['cpu_ms_per_frame']:.2f} ms "
                f"+{v['kB_per_frame'] - base['kB_per_frame']:.1f} kB"
                for n, v in fmts.items() if n != "none") + " per frame")
            results["passes"].append({"image_formats": fmts, "noise_sigma": sigma, "least": med, "ratio_cpu": ratio,
                                      "ratio_cpu_net": ratio_net,
                                      "extra_ms_per_frame": extra, "dropped": dropped, "runs": runs})
        costs = _derive_costs(cell, meta, msgs)
        print("\nderived messages, decode + build + encode (no writing), CPU per bus message:")
        for name, c in costs.items():
            print(f"  {name:12s} {c['count']:6d} x  median {c['median_us']:7.1f} us  p99 {c['p99_us']:7.1f} us")
        results["derive_us"] = costs
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
