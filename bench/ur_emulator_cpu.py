"""CPU share of the UR controller emulator's process, with the real ur-rtde client connected.

The emulator runs as the cell runs it (``sim.ur_controller.EmulatorProcess``: its own process); the
client (ur-rtde 1.6 RTDEReceiveInterface / RTDEControlInterface) runs in another process. The
emulator's CPU is read from /proc/<pid>/stat (utime + stime, all its threads) over a window of
``--seconds`` and given as a share of one core (CPU seconds per wall second x 100 %). States, in this
order on one emulator:

  receive    an RTDEReceiveInterface connected (streaming every variable ur-rtde asks for at the
             controller rate), nothing else;
  control    an RTDEControlInterface and an RTDEReceiveInterface connected, the control script
             playing, no command;
  speedl     the same client streaming speedL at the controller rate with initPeriod / waitPeriod
             (the arm moving, its direction reversed every second): Cartesian tracking every cycle.

Each state is measured on a CB3 (``3.15.0``: 125 Hz) and an e-Series (``5.11.1``: 500 Hz), ``--repeats``
times (a fresh emulator each time); the figure is the median. With ``--baseline REV`` the emulator
of that git revision (extracted with ``git archive`` into a temporary folder and started from it) is
measured the same way, interleaved with the current one (same machine, same load), and the ratio
current / baseline printed.

    python bench/ur_emulator_cpu.py [--seconds 5] [--repeats 3] [--versions 3.15.0,5.11.1]
                                    [--baseline REV] [--json OUT]

Also printed: the emulator's own cycle period (mean / p50 / p99 from its control channel; the p50 is
missing for a baseline older than it) and, under speedL,
the rate at which speedL packages arrived, so a cheaper emulator that missed cycles would show.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

from servocell.sim.ur_controller import EmulatorProcess

REPO = Path(__file__).resolve().parents[1]
STATES = ("receive", "control", "speedl")
CLK_TCK = os.sysconf("SC_CLK_TCK")

CLIENT = """
import math, sys, time
import rtde_control, rtde_receive
host, state, seconds = {host!r}, {state!r}, {seconds!r}
c = rtde_control.RTDEControlInterface(host) if state != "receive" else None
r = rtde_receive.RTDEReceiveInterface(host)
t = r.getTimestamp()
end = time.monotonic() + 5
while r.getTimestamp() == t and time.monotonic() < end:  # the stream runs
    time.sleep(0.01)
print("ready", r.getTimestamp() != t, flush=True)
end = time.monotonic() + seconds
if state == "speedl":
    t_start = time.monotonic()
    while time.monotonic() < end:
        t0 = c.initPeriod()
        s = 1.0 if int(time.monotonic() - t_start) % 2 == 0 else -1.0
        c.speedL([0.02 * s, 0.0, 0.01 * s, 0.0, 0.0, 0.05 * s], 0.5, 0.0)
        r.getActualTCPPose()
        c.waitPeriod(t0)
    c.speedStop(2.0)
else:
    time.sleep(seconds)
if c is not None:
    c.stopScript()
    c.disconnect()
r.disconnect()
print("done", flush=True)
"""


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (all its threads), in seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15 of proc(5), after pid and comm


def measure(emu: EmulatorProcess, state: str, seconds: float, warmup: float) -> dict:
    """Start a client in ``state``, wait until it streams, then the emulator's CPU over ``seconds``."""
    src = textwrap.dedent(CLIENT.format(host=emu.host, state=state, seconds=seconds + warmup + 1.0))
    client = subprocess.Popen([sys.executable, "-c", src], stdout=subprocess.PIPE, text=True)
    try:
        line = client.stdout.readline()
        if line.split() != ["ready", "True"]:
            raise RuntimeError(f"{state} client did not start streaming: {line!r}; emulator: {emu.output()[-2000:]}")
        time.sleep(warmup)
        emu.control("reset_stats")
        pid = emu.proc.pid
        c0, t0 = cpu_seconds(pid), time.monotonic()
        time.sleep(seconds)
        c1, t1 = cpu_seconds(pid), time.monotonic()
        cyc = emu.control("cycle_stats")
        cmd = emu.control("cmd_stats")
        out = {"cpu_pct": 100.0 * (c1 - c0) / (t1 - t0), "period_mean_ms": cyc.get("mean_ms"),
               "period_p50_ms": cyc.get("p50_ms"), "period_p99_ms": cyc.get("p99_ms"),
               "cycles": cyc["cycles"]}
        if state == "speedl":
            if cmd.get("count", 0) < 3:
                raise RuntimeError(f"no speedL arrived at the emulator: {cmd}")
            out["speedl_hz"] = cmd["rate_hz"]
            st = emu.state()
            out["moving"] = any(abs(x) > 1e-6 for x in st["tcp_twist"])
            if not out["moving"]:
                raise RuntimeError(f"the arm is not moving under speedL: {st['events'][-5:]}")
        client.wait(seconds + warmup + 30)
        if client.stdout.readline().strip() != "done":
            raise RuntimeError(f"{state} client did not end cleanly (rc {client.returncode})")
        return out
    finally:
        if client.poll() is None:
            client.kill()
            client.wait(5)


def baseline_tree(rev: str, into: Path) -> Path:
    """The package at git revision ``rev``, as ``into/servocell`` (run from ``into``, -m finds it first)."""
    pkg = into / "servocell"
    pkg.mkdir()
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(pkg)], input=archive, check=True)
    where = subprocess.run([sys.executable, "-c", "import servocell.sim.ur_controller as m; print(m.__file__)"],
                           cwd=into, capture_output=True, text=True, check=True).stdout.strip()
    if Path(where).resolve().parents[2] != into.resolve():
        raise RuntimeError(f"the baseline emulator would not be the one of {rev}: {where}")
    return into


def run_one(version: str, cwd: Path | None, seconds: float, warmup: float) -> dict:
    old = os.getcwd()
    if cwd is not None:
        os.chdir(cwd)  # EmulatorProcess runs `python -m servocell.sim.ur_controller`: the cwd's package first
    try:
        emu = EmulatorProcess(version=version)
    finally:
        os.chdir(old)
    with emu:
        return {state: measure(emu, state, seconds, warmup) for state in STATES}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0, help="measuring window per state (default 5)")
    ap.add_argument("--warmup", type=float, default=1.0, help="seconds between the client streaming and the window")
    ap.add_argument("--repeats", type=int, default=3, help="fresh emulators per state; the median is printed")
    ap.add_argument("--versions", default="3.15.0,5.11.1", help="controller versions (3.x: 125 Hz, 5.x: 500 Hz)")
    ap.add_argument("--baseline", metavar="REV", help="also measure the emulator of this git revision")
    ap.add_argument("--json", metavar="OUT", help="write every measurement to this file")
    args = ap.parse_args(argv)
    versions = args.versions.split(",")

    impls: dict[str, Path | None] = {"current": None}
    tmp = tempfile.TemporaryDirectory(prefix="ur_emulator_cpu_")
    try:
        if args.baseline:
            impls = {f"baseline {args.baseline}": baseline_tree(args.baseline, Path(tmp.name)), "current": None}
        runs: dict = {v: {name: [] for name in impls} for v in versions}
        for version in versions:
            for k in range(args.repeats):
                for name, cwd in impls.items():
                    r = run_one(version, cwd, args.seconds, args.warmup)
                    runs[version][name].append(r)
                    print(f"# {version} {name} run {k + 1}: " + ", ".join(
                        f"{s} {r[s]['cpu_pct']:.1f} %" for s in STATES), file=sys.stderr, flush=True)
    finally:
        tmp.cleanup()

    def med(rs: list, state: str, key: str) -> float:
        vals = [r[state][key] for r in rs if r[state].get(key) is not None]
        return statistics.median(vals) if vals else float("nan")

    print(f"emulator CPU share of one core: median of {args.repeats} windows of {args.seconds:.0f} s, "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    print(f"{'version':8s} {'state':8s} {'emulator':18s} {'CPU %':>6s} {'runs %':>18s} {'period ms':>9s} "
          f"{'p50 ms':>7s} {'p99 ms':>7s} {'speedL Hz':>9s} {'vs base':>7s}")
    for version in versions:
        for state in STATES:
            base = None
            for name in impls:
                rs = runs[version][name]
                cpu = med(rs, state, "cpu_pct")
                base = cpu if base is None else base
                ratio = f"{cpu / base:7.2f}" if args.baseline and name == "current" and base > 0 else ""
                each = "/".join(f"{r[state]['cpu_pct']:.1f}" for r in rs)
                hz = med(rs, state, "speedl_hz")
                hz_s = "" if math.isnan(hz) else f"{hz:9.1f}"
                print(f"{version:8s} {state:8s} {name:18s} {cpu:6.1f} {each:>18s} "
                      f"{med(rs, state, 'period_mean_ms'):9.3f} {med(rs, state, 'period_p50_ms'):7.3f} "
                      f"{med(rs, state, 'period_p99_ms'):7.3f} {hz_s:>9s} {ratio}")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "runs": runs}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
