"""The arm node alone: its 500 Hz loop's CPU and lateness, fed twists like the cell's servo core.

The node runs in this process (a thread, as node_main runs it: nice -10, its loop thread SCHED_FIFO
when permitted), on its own Zenoh session; another process publishes a twist on arm/cmd at --rate
(stamped --age ms before sending, as a servo core's twist carries its frame's capture time) and
subscribes to arm/state (as the servo core does). The arm: a NullArm (--arm null, what
bench/latency.py drives) or URArm against the UR controller emulator (--arm ur; its client process
and the emulator are processes of their own, the client's CPU printed apart).

    python bench/arm_loop.py [--seconds 10] [--arm null|ur] [--arm-rate 500] [--rate 60] [--parts]

Figures over --seconds once 50 commands went to the Arm (after the enable): CPU of this process as a share of one core (process
time over wall time: the loop thread, Zenoh's threads, the callbacks), the loop thread's own share,
per-cycle CPU; the loop's deadline misses (a command out more than one period after its deadline),
wake-up lateness p50 / p99 / max and the counts beyond 0.1 / 0.5 / 1 / 2 / 5 ms; messages per second.
--parts: then what the parts of a cycle cost, called in a tight loop (warm caches: a cycle in the
running loop costs 2-4 times more) on a second node in the same session (NullArm, the feeder's
subscriber still on arm/state), and a bare loop that only sleeps to 500 Hz deadlines.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import threading
import time
import timeit

import numpy as np

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import BusConfig, Keys, command_publisher, open_session, put
from servocell.cell.runtime.nodes.arm import ArmNode
from servocell.cell.runtime.specs import ArmNodeSpec
from servocell.drivers.realtime import ARM_NICE, PIPELINE_NICE, raise_priority

KEYS = Keys("armloop")


def feeder(bus: BusConfig, seconds: float, rate: float, age_ms: float, got) -> None:
    """The servo core's side: twists at ``rate`` (the sign of v_x flips every second: an emulated arm
    goes back and forth), arm/state counted."""
    raise_priority(PIPELINE_NICE)
    with open_session(bus) as s:
        pub = command_publisher(s, KEYS.arm_cmd)
        sub = s.declare_subscriber(KEYS.arm_state, lambda _: got.__setitem__(0, got[0] + 1))
        seq, nxt = 0, time.monotonic()
        end = nxt + seconds
        while time.monotonic() < end:
            nxt += 1.0 / rate
            time.sleep(max(0.0, nxt - time.monotonic()))
            seq += 1
            v = 0.01 if int(time.monotonic()) % 2 else -0.01
            put(pub, msg.encode_twist(seq, time.monotonic_ns() - int(age_ms * 1e6), np.array([v, 0, 0, 0, 0, 0.0])))
        sub.undeclare()


def thread_cpu_s(tid: int) -> float:
    with open(f"/proc/self/task/{tid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def threads_cpu_s() -> dict[str, float]:
    """CPU seconds of this process's threads by name (Zenoh's runtime threads name themselves)."""
    out: dict[str, float] = {}
    for t in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{t}/comm") as f:
                name = f.read().strip()
            out[name] = out.get(name, 0.0) + thread_cpu_s(int(t))
        except OSError:  # a thread that ended
            pass
    return out


def process_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def parts(session) -> None:
    """Per-part costs of a cycle (us per call, best of 3), on a node that is not running its loop."""
    node = ArmNode(ArmNodeSpec({"arm": "null"}, rate_hz=500.0, max_data_age_s=5.0, twist_timeout_s=5.0), KEYS,
                   session)
    try:
        node.op.apply(msg.OperatorCommand.ARM, "bench")
        node._want_enable = True
        now = time.monotonic_ns()
        node._twist = (np.array([0.01, 0, 0, 0, 0, 0.0]), now, now, 1, msg.TwistStatus.RUNNING, "")
        node._cycle()
        st = node.arm.state()
        data = msg.encode_arm_state(1, st.timestamp_ns, st.T_base_tcp, st.tcp_twist, "ready", "")
        for i in range(3000):  # a bench run's worth of figures
            node.latencies.append(i * 1e4)
            node.arrivals.append(i * 1e4)
            node.hops.append(i)
        for i in range(4000):
            node.stats.cycle(i * 2_000_000, 20_000, 60_000)

        def us(f, n=5000) -> float:
            f()
            return min(timeit.repeat(f, number=n, repeat=3)) / n * 1e6

        print("parts of a cycle, us per call (warm):")
        node._state_period_ns = 0  # every cycle publishes (a new NullArm sample every read)
        print(f"  cycle, state published   {us(node._cycle):8.1f}")
        print(f"  cycle, no state          {us(lambda: node._cycle(False)):8.1f}")
        print(f"  NullArm.state()          {us(node.arm.state):8.1f}")
        print(f"  encode_arm_state         "
              f"{us(lambda: msg.encode_arm_state(1, st.timestamp_ns, st.T_base_tcp, st.tcp_twist, 'ready', '')):8.1f}")
        print(f"  put(arm/state)           {us(lambda: put(node.pub_state, data)):8.1f}")
        tw = node._twist[0]
        print(f"  np.all(np.isfinite(tw))  {us(lambda: np.all(np.isfinite(tw))):8.1f}   "
              f"np.isfinite(tw).all() {us(lambda: np.isfinite(tw).all()):.1f}")
        print(f"  health + publish         {us(lambda: node.maybe_health(True), 50):8.1f}   "
              f"(figures of 3 x 3000 latencies, 4000 cycles)")
        print(f"  one latency's figures    {us(lambda: (node.latencies.append(1e4), node.latencies.figures_ms()), 200):8.1f}"
              f"   (a new sample, then p50 / p99 / max / mean of 3000)")
        lock = threading.Lock()
        lock.acquire()
        cpu0, n = time.thread_time(), 1000
        deadline = time.monotonic_ns()
        for _ in range(n):
            deadline += 2_000_000
            left = deadline - time.monotonic_ns()
            if left > 0:
                lock.acquire(timeout=left * 1e-9)
        print(f"  a bare 500 Hz sleep       {1e6 * (time.thread_time() - cpu0) / n:8.1f}   (CPU per wake-up, "
              "this thread, normal policy)")
    finally:
        node.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--arm", choices=["null", "ur"], default="null")
    ap.add_argument("--arm-rate", type=float, default=500.0)
    ap.add_argument("--rate", type=float, default=60.0, help="twists per second")
    ap.add_argument("--age", type=float, default=8.0, help="the twists' data age on sending, ms")
    ap.add_argument("--base-port", type=int, default=29400)
    ap.add_argument("--parts", action="store_true", help="then the cost of each part of a cycle")
    args = ap.parse_args(argv)
    print(f"arm node alone: {args.arm} arm, loop {args.arm_rate:g} Hz, twists at {args.rate:g} Hz, "
          f"{args.seconds:g} s; process priority {raise_priority(ARM_NICE)}", flush=True)
    bus = BusConfig("armloop", base_port=args.base_port).with_free_ports(2)
    emu = None
    if args.arm == "ur":
        from servocell.sim.ur_controller import EmulatorProcess

        emu = EmulatorProcess(pose="0.4,0.0,0.4,0.0,3.14159,0.0")
        arm_spec = {"arm": "ur", "host": emu.host, "T_tcp_camera": np.eye(4).tolist(),
                    "limits": {"state_timeout_s": 0.15, "command_timeout_s": 0.1}}
    else:
        arm_spec = {"arm": "null"}
    ctx = mp.get_context("spawn")
    got = ctx.Array("l", 1, lock=False)
    try:
        with open_session(bus.for_node(0, 2)) as session:
            node = ArmNode(ArmNodeSpec(arm_spec, rate_hz=args.arm_rate, max_data_age_s=0.1, twist_timeout_s=0.1,
                                       enable_timeout_s=15.0), KEYS, session)
            node.op.apply(msg.OperatorCommand.ARM, "bench")
            node._want_enable = True  # as an ARM from the runtime does
            client = getattr(node.arm, "_proc", None)
            feed = ctx.Process(target=feeder, args=(bus.for_node(1, 2), args.seconds + 4.0, args.rate, args.age, got))
            feed.start()
            stop = threading.Event()
            loop = threading.Thread(target=node.run, args=(stop,), name="arm-loop")
            loop.start()
            end = time.monotonic() + 30.0  # the feeder's session, the enable (the emulator's), the first twists
            while node.counters["sent"] < 50 and time.monotonic() < end:
                time.sleep(0.05)
            time.sleep(0.5)
            tid, it0, sent0, st0, got0 = loop.native_id, node.stats.iterations, node.counters["sent"], \
                node._pubs_seq[KEYS.arm_state], got[0]
            by0 = threads_cpu_s()
            w0, c0, l0 = time.monotonic(), time.process_time(), thread_cpu_s(tid)
            k0 = process_cpu_s(client.pid) if client is not None else 0.0
            time.sleep(args.seconds)
            w1, c1, l1 = time.monotonic(), time.process_time(), thread_cpu_s(tid)
            by1 = threads_cpu_s()
            k1 = process_cpu_s(client.pid) if client is not None else 0.0
            n = node.stats.iterations - it0
            summary = node.stats.summary()
            sent, states, received = (node.counters["sent"] - sent0, node._pubs_seq[KEYS.arm_state] - st0,
                                      got[0] - got0)
            if args.parts:
                parts(session)
            if emu is not None:  # what the emulated controller saw during the run
                est = emu.state()
                print(f"emulator: watchdog trips {est['watchdog_trips']}, last events {est['events'][-4:]}")
            stop.set()
            loop.join(5.0)
            feed.join(10.0)
            node.close()
    finally:
        if emu is not None:
            emu.close()
    wall = w1 - w0
    # an arm node without the loop's lateness figures (the code before issue 18: run this file with
    # that checkout's interpreter for a before/after) prints nan for them
    nan = float("nan")
    summary = {"late_half_period": nan, "lateness_p50_ms": nan, "lateness_p99_ms": nan, "lateness_max_ms": nan,
               **summary}
    lateness = getattr(node.stats, "lateness", ())
    print(f"scheduling: {getattr(node, 'scheduling', 'n/a')}; arm status at the end: {node.arm_status}, stops {node.counters['stops']}")
    print(f"CPU, % of one core: process {100 * (c1 - c0) / wall:.2f} (loop thread {100 * (l1 - l0) / wall:.2f}, "
          f"other threads {100 * ((c1 - c0) - (l1 - l0)) / wall:.2f}); per cycle {1e6 * (c1 - c0) / max(n, 1):.0f} us"
          + (f"; URArm client process {100 * (k1 - k0) / wall:.2f}" if client is not None else ""))
    by = sorted(((k, v - by0.get(k, 0.0)) for k, v in by1.items()), key=lambda kv: -kv[1])
    print("  by thread name (the loop thread is one of the 'python'): "
          + ", ".join(f"{k} {100 * v / wall:.2f}" for k, v in by if v > 0))
    over = ", ".join(f"{k[len('late_over_'):]} {v}" for k, v in summary.items() if k.startswith("late_over_"))
    print(f"loop: {n / wall:.1f} cycles/s; deadline misses {summary['deadline_misses']} of {summary['iterations']} "
          f"({100.0 * summary['deadline_misses'] / max(summary['iterations'], 1):.2f} %), later than half a period "
          f"{summary['late_half_period']}; busy mean {summary.get('busy_mean_ms', float('nan')):.3f} ms, "
          f"p99 {summary.get('busy_p99_ms', float('nan')):.3f} ms")
    print(f"wake-up lateness (last {len(lateness)} cycles): p50 {summary['lateness_p50_ms']:.3f} ms  "
          f"p99 {summary['lateness_p99_ms']:.3f} ms  max {summary['lateness_max_ms']:.2f} ms; "
          f"cycles woken later than (whole run) {over}")
    print(f"per second: commands to the Arm {sent / wall:.0f}, arm/state published {states / wall:.0f} "
          f"(received {received / wall:.0f})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
