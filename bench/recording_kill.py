"""How much of a recording a SIGKILL loses: the time between the kill and the last message the killed
file still holds (its log times are the recorder's time.time_ns() at arrival), over several kills.

    .venv/bin/python bench/recording_kill.py [--kills 5] [--mode run|small|both] [--json OUT]

- ``run``: ``servocell run --duration 30 --record F`` (the simulated cell: 640 x 480 frames at 30 Hz,
  about 9 MB/s before compression, 18 MB/s with the frames' Foxglove RawImage copies, so chunks fill up
  to Recorder.CHUNK_BYTES every ~0.07 s; ~0.13 s before the Foxglove channels), SIGKILLed
  0.5-3 s after it starts servoing;
- ``small``: servocell's Recorder alone in a process, fed 200 small messages a second (no frames: a
  chunk never fills up, only Recorder.FLUSH_PERIOD_S closes it), SIGKILLed 1-4 s after the first.

Each kill: what the standard reader says (it refuses the file), what inspect_recording recovers, the
loss. Measured figures are in docs/runtime.md ("Recordings that survive").
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from servocell.cell.runtime.recording_file import has_footer, inspect_recording

SERVOCELL = [sys.executable, "-c", "import sys; from servocell.cell.cli import main; sys.exit(main(sys.argv[1:]))"]

_SMALL = r"""
import sys, time
import numpy as np
from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.record import Recorder

class S:
    def declare_subscriber(self, key, cb):
        self.cb = cb
        return self
    def undeclare(self):
        pass

class Sample:
    def __init__(self, key, data):
        self.key_expr, self.payload, self._d = key, self, data
    def to_bytes(self):
        return self._d

s = S()
Recorder(s, "sim", sys.argv[1], {"cell": "sim"})
print("recording", flush=True)
i = 0
while True:
    s.cb(Sample("servocell/sim/arm/state", msg.encode_arm_state(i, time.monotonic_ns(), np.eye(4), np.zeros(6))))
    i += 1
    time.sleep(0.005)
"""


def _kill_run(path: Path, port: int, wait_s: float) -> int:
    p = subprocess.Popen([*SERVOCELL, "run", "--duration", "30", "--record", str(path), "--base-port", str(port)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    running = threading.Event()

    def read() -> None:
        for line in p.stderr:
            if "cell running" in line:
                running.set()

    threading.Thread(target=read, daemon=True).start()
    if not running.wait(60.0):
        p.kill()
        raise RuntimeError("servocell run did not start servoing within 60 s")
    time.sleep(wait_s)
    t_kill = time.time_ns()
    p.send_signal(signal.SIGKILL)
    p.wait()
    time.sleep(1.0)  # its nodes and emulator go (their orphan watches): not measured
    return t_kill


def _kill_small(path: Path, wait_s: float) -> int:
    p = subprocess.Popen([sys.executable, "-c", _SMALL, str(path)], stdout=subprocess.PIPE, text=True)
    if p.stdout.readline().strip() != "recording":
        p.kill()
        raise RuntimeError("the recorder process did not start")
    time.sleep(wait_s)
    t_kill = time.time_ns()
    p.send_signal(signal.SIGKILL)
    p.wait()
    return t_kill


def measure(mode: str, kills: int, seed: int = 0) -> dict:
    rnd = random.Random(seed)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(kills):
            path = Path(tmp) / f"{mode}{k}.mcap"
            if mode == "run":
                t_kill = _kill_run(path, 26500 + (os.getpid() % 20) * 100 + 20 * k, rnd.uniform(0.5, 3.0))
            else:
                t_kill = _kill_small(path, rnd.uniform(1.0, 4.0))
            info = inspect_recording(path)
            lost = (t_kill - info.last_log_time) * 1e-9 if info.last_log_time is not None else None
            rows.append({"lost_s": lost, "recovered_messages": info.messages, "span_s": info.span_s,
                         "chunks": info.chunks, "discarded_bytes": info.discarded_bytes, "size": info.size,
                         "footer": has_footer(path), "lost_chunk": info.lost_chunk_log_times is not None})
            print(f"{mode} kill {k + 1}/{kills}: lost {'everything' if lost is None else f'{lost:.3f} s'}; recovered {info.messages} messages over "
                  f"{info.span_s:.2f} s in {info.chunks} chunks; {info.discarded_bytes} of {info.size} bytes "
                  f"discarded{' (a cut chunk)' if info.lost_chunk_log_times else ''}", flush=True)
    lost = [r["lost_s"] for r in rows if r["lost_s"] is not None]
    summary = {"min": min(lost), "median": statistics.median(lost), "max": max(lost)} if lost else None
    return {"mode": mode, "kills": kills, "nothing_recovered": kills - len(lost), "lost_s": summary, "rows": rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=5)
    ap.add_argument("--mode", choices=["run", "small", "both"], default="both")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    out = [measure(m, args.kills, seed=i) for i, m in enumerate(["run", "small"] if args.mode == "both" else [args.mode])]
    for r in out:
        s = r["lost_s"]
        print(f"{r['mode']}: {r['kills']} kills" + (f", data lost min {s['min']:.3f} s, median {s['median']:.3f} s, "
                                                    f"max {s['max']:.3f} s" if s else "")
              + (f", {r['nothing_recovered']} with no message recovered" if r["nothing_recovered"] else ""))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
