"""Achieved speedL command rate and period jitter against the UR controller emulator.

Three loops at the same rate in the same run, each for --seconds:
  baseline  a bare Python sleep-until-deadline loop (periods measured in the loop itself);
  ur-rtde   the ur-rtde client alone, initPeriod/waitPeriod + speedL, in a subprocess;
  URArm     drivers.ur.URArm streaming (its client process runs the fixed-rate loop).
For the two RTDE loops the periods are those between speedL packages as they arrive at the
emulator (what the controller sees). Figures: mean / std / p99 / max period in ms, rate in Hz.

Then the emulator's own cost: its controller cycle period (p99, max) and the CPU share of its
process (CPU seconds per wall second, 1.0 = one core), idle with a receive client, and while a
ur-rtde client streams speedL (Cartesian: Jacobian tracking every cycle) or speedJ.

    python bench/ur_rate.py [--seconds 5] [--version 5.11.1]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import textwrap
import time

import numpy as np



def stats(periods_ms: np.ndarray) -> dict:
    return {"n": int(periods_ms.size), "rate_hz": 1e3 / float(periods_ms.mean()), "mean_ms": float(periods_ms.mean()),
            "std_ms": float(periods_ms.std()), "p99_ms": float(np.percentile(periods_ms, 99)),
            "max_ms": float(periods_ms.max())}


def baseline(rate: float, seconds: float) -> dict:
    period = 1.0 / rate
    n = int(rate * seconds)
    t = np.empty(n)
    deadline = time.monotonic()
    for i in range(n):
        t[i] = time.monotonic()
        deadline += period
        d = deadline - time.monotonic()
        if d > 0:
            time.sleep(d)
    return stats(np.diff(t) * 1e3)


RAW_CLIENT = """
import time, rtde_control
c = rtde_control.RTDEControlInterface({host!r})
c.setWatchdog(10.0)
end = time.monotonic() + {seconds}
while time.monotonic() < end:
    t0 = c.initPeriod()
    {command}
    c.waitPeriod(t0)
c.speedStop(1.0)
c.stopScript()
"""


def emulator_stats(emu) -> dict:
    r = emu.control("cmd_stats")
    if r.get("count", 0) < 3:
        raise RuntimeError(f"too few speedL packages arrived: {r}")
    return {"n": r["count"] - 1, "rate_hz": r["rate_hz"], "mean_ms": r["mean_ms"], "std_ms": r["std_ms"],
            "p99_ms": r["p99_ms"], "max_ms": r["max_ms"]}


SPEEDL_ZERO = "c.speedL([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], 1.0, 0.0)"
SPEEDL_MOVING = "c.speedL([0.01, 0.0, 0.0, 0.0, 0.0, 0.02], 1.0, 0.0)"
SPEEDJ_MOVING = "c.speedJ([0.02, -0.02, 0.02, 0.0, 0.0, 0.02], 1.0, 0.0)"


def raw_urrtde(emu, seconds: float, command: str = SPEEDL_ZERO, cycle: bool = False) -> dict:
    src = textwrap.dedent(RAW_CLIENT.format(host=emu.host, seconds=seconds, command=command))
    proc = subprocess.Popen([sys.executable, "-c", src])
    try:
        # measure only the streaming part: reset once the first speedL packages arrive
        end = time.monotonic() + 20
        while emu.control("cmd_stats").get("count", 0) < 10 and time.monotonic() < end:
            time.sleep(0.01)
        emu.control("reset_stats")
        if cycle:
            time.sleep(seconds * 0.8)  # while streaming
            return emu.control("cycle_stats")
        proc.wait(seconds + 20)
        return emulator_stats(emu)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def driver(emu, seconds: float) -> dict:
    from servocell.drivers.interfaces import ArmLimits
    from servocell.drivers.ur import URArm

    arm = URArm(emu.host, ArmLimits(state_timeout_s=0.1))
    try:
        if not arm.enable(15.0):
            raise RuntimeError(f"arm not ready: {arm.state().reason}")
        emu.control("reset_stats")
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            arm.speed_base(np.zeros(6) + np.array([1e-4, 0, 0, 0, 0, 0]))  # tiny motion: speedL every cycle
            time.sleep(0.01)
        out = emulator_stats(emu)
        out["overruns"] = arm.controller_info()["overruns"]
        arm.stop()
        return out
    finally:
        arm.close()


IDLE_RECEIVER = """
import time, rtde_receive
r = rtde_receive.RTDEReceiveInterface({host!r})
time.sleep({seconds})
"""


def idle_cycle(emu, seconds: float) -> dict:
    proc = subprocess.Popen([sys.executable, "-c", IDLE_RECEIVER.format(host=emu.host, seconds=seconds + 5)])
    try:
        time.sleep(2.0)  # connected and streaming
        emu.control("reset_stats")
        time.sleep(seconds)
        return emu.control("cycle_stats")
    finally:
        proc.kill()
        proc.wait(5)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0, help="duration of each loop (default 5)")
    ap.add_argument("--version", default="5.11.1", help="emulated controller version (3.x: 125 Hz, 5.x: 500 Hz)")
    args = ap.parse_args(argv)

    from servocell.sim.ur_controller import EmulatorProcess

    rate = 125.0 if int(args.version.split(".")[0]) <= 3 else 500.0
    rows = []
    with EmulatorProcess(version=args.version) as emu:
        rows.append(("baseline sleep loop", baseline(rate, args.seconds)))
        rows.append(("ur-rtde initPeriod/waitPeriod", raw_urrtde(emu, args.seconds)))
        rows.append(("URArm (drivers.ur)", driver(emu, args.seconds)))
    cycles = []
    with EmulatorProcess(version=args.version) as emu:
        cycles.append(("idle, one receive client", idle_cycle(emu, args.seconds)))
        cycles.append(("ur-rtde speedL (moving)", raw_urrtde(emu, args.seconds, SPEEDL_MOVING, cycle=True)))
    with EmulatorProcess(version=args.version) as emu:
        cycles.append(("ur-rtde speedJ (moving)", raw_urrtde(emu, args.seconds, SPEEDJ_MOVING, cycle=True)))
    print(f"target rate {rate:.0f} Hz (period {1e3 / rate:.3f} ms), {args.seconds:.1f} s per loop, "
          f"emulator {args.version}, {os.cpu_count()} CPUs")
    print(f"{'loop':32s} {'n':>6s} {'rate Hz':>8s} {'mean ms':>8s} {'std ms':>7s} {'p99 ms':>7s} {'max ms':>7s}")
    for name, s in rows:
        extra = f"  (client loop overruns: {s['overruns']})" if "overruns" in s else ""
        print(f"{name:32s} {s['n']:6d} {s['rate_hz']:8.1f} {s['mean_ms']:8.3f} {s['std_ms']:7.3f} "
              f"{s['p99_ms']:7.3f} {s['max_ms']:7.3f}{extra}")
    print(f"\nthe emulator's own controller cycle (target period {1e3 / rate:.3f} ms) and its CPU share")
    print(f"{'while':32s} {'cycles':>7s} {'mean ms':>8s} {'p99 ms':>7s} {'max ms':>7s} {'CPU %':>6s}")
    for name, c in cycles:
        print(f"{name:32s} {c['cycles']:7d} {c.get('mean_ms', float('nan')):8.3f} {c.get('p99_ms', float('nan')):7.3f} "
              f"{c.get('max_ms', float('nan')):7.3f} {100 * c['cpu_share']:6.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
