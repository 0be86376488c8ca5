"""Round-trip time of the laser's ``STATE?`` query over a pty, against a raw echo baseline.

Three figures from the same run, on fresh ptys:
  raw      os.write / os.read of an 11-byte line on the slave, echoed by a thread on the master
           (the floor: pty + thread wake-up);
  pyserial the same echo through serial.Serial write / read_until (pyserial's own overhead);
  driver   SerialLaser.state() against LaserFirmwareEmulator (flush, tag, parse, lock).

    /work/venv/bin/python bench/laser_roundtrip.py [--n 2000]
"""

from __future__ import annotations

import argparse
import os
import select
import sys
import threading
import time
import tty

import numpy as np


import serial  # noqa: E402

from servocell.drivers.interfaces import LaserStatus  # noqa: E402
from servocell.drivers.laser import SerialLaser  # noqa: E402
from servocell.sim.laser_firmware import LaserFirmwareEmulator  # noqa: E402

LINE = b"1 STATE?\n"


class Echo:
    """Echo every line on the master side of a new pty."""

    def __init__(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop:
            if select.select([self.master], [], [], 0.1)[0]:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    return
                os.write(self.master, data)

    def close(self):
        self._stop = True
        self._t.join(timeout=1)
        os.close(self.master)
        os.close(self.slave)


def stats(name, samples_s):
    a = np.asarray(samples_s) * 1e3
    p50, p99 = np.percentile(a, [50, 99])
    print(f"{name:9s} n={len(a):5d}  p50 {p50:.3f} ms  p99 {p99:.3f} ms  max {a.max():.3f} ms")
    return p50, p99


def bench_raw(n):
    e = Echo()
    fd = os.open(e.path, os.O_RDWR | os.O_NOCTTY)
    out = []
    try:
        for _ in range(n):
            t = time.perf_counter()
            os.write(fd, LINE)
            got = b""
            while not got.endswith(b"\n"):
                got += os.read(fd, 64)
            out.append(time.perf_counter() - t)
    finally:
        os.close(fd)
        e.close()
    return out


def bench_pyserial(n):
    e = Echo()
    s = serial.Serial(e.path, timeout=1.0, exclusive=True)
    out = []
    try:
        for _ in range(n):
            t = time.perf_counter()
            s.write(LINE)
            got = s.read_until(b"\n")
            out.append(time.perf_counter() - t)
            assert got == LINE, got
    finally:
        s.close()
        e.close()
    return out


def bench_driver(n):
    with LaserFirmwareEmulator() as emu:
        drv = SerialLaser(emu.link, timeout_s=0.5, off_on_close=False)
        out = []
        try:
            for _ in range(n):
                t = time.perf_counter()
                st = drv.state()
                out.append(time.perf_counter() - t)
                assert st.status is LaserStatus.OFF, st
        finally:
            drv.close()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="round trips per figure (default %(default)s)")
    args = ap.parse_args(argv)
    for f in (bench_raw, bench_pyserial, bench_driver):  # warm up
        f(50)
    print(f"laser round trip over a pty, {args.n} each, python {sys.version.split()[0]}, "
          f"pyserial {serial.VERSION}, {os.cpu_count()} cpus")
    raw = stats("raw", bench_raw(args.n))
    ps = stats("pyserial", bench_pyserial(args.n))
    drv = stats("driver", bench_driver(args.n))
    print(f"driver / raw: p50 x{drv[0] / raw[0]:.1f}, p99 x{drv[1] / raw[1]:.1f}; "
          f"driver - pyserial p50: {drv[0] - ps[0]:+.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
