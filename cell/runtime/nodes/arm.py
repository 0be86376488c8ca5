"""The arm node: the last line of defence; streams the newest fresh twist to the Arm at its own rate."""

from __future__ import annotations

import collections
import contextlib
import threading
import time

import numpy as np
import zenoh

from servocell.cell.devices import make_arm
from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import Keys, command_publisher, data_publisher, put, sent_ns
from servocell.cell.runtime.nodes.base import LoopStats, Node, OperatorMode, OperatorState
from servocell.cell.runtime.specs import ArmNodeSpec
from servocell.drivers.interfaces import ArmStatus
from servocell.drivers.realtime import normal_thread, realtime_thread


def quantiles(a: np.ndarray, qs) -> list[float]:
    """np.percentile's default ("linear") quantiles ``qs`` (fractions, ascending) of a 1-D array:
    the same numbers, from one in-place partition per quantile on a copy, each on the part above the
    previous one (np.percentile took 0.15-0.9 ms on 20000 samples here, np.partition with several
    indices 0.6 ms, with one 0.07 ms)."""
    work = np.array(a, dtype=float)
    n = work.size
    out, start = [], 0
    for q in qs:
        pos = q * (n - 1)
        i = min(int(pos), n - 1)
        work[start:].partition(i - start)  # work[:i] <= work[i] <= work[i + 1:]
        lo, t = float(work[i]), pos - i
        if t > 0:
            hi = float(work[i + 1:].min())  # the next order statistic
            # numpy's lerp: from the nearer end, so that t = 1 gives hi exactly
            out.append(hi - (hi - lo) * (1 - t) if t >= 0.5 else lo + (hi - lo) * t)
        else:
            out.append(lo)
        start = i
    return out


class Samples:
    """The newest ``keep`` samples in a preallocated float64 ring: an append stores one number, and
    the figures are computed on the array itself (converting a deque of 20000 numbers took 1.1 ms,
    in the loop's thread, five times a second)."""

    def __init__(self, keep: int) -> None:
        self.buf = np.zeros(int(keep))
        self.count = 0  # appended so far (the ring holds the newest min(count, keep))
        self._figures: tuple = (None, None)  # ((count, scale), figures) of the last figures_ms

    def append(self, value: float) -> None:
        self.buf[self.count % self.buf.size] = value
        self.count += 1

    def __len__(self) -> int:
        return min(self.count, self.buf.size)

    def values(self) -> np.ndarray:
        """The samples held (a view, oldest first only until the ring wraps)."""
        return self.buf[:len(self)]

    def figures_ms(self, scale: float = 1e-6) -> dict:
        """count, p50, p99, max, mean in ms of samples in ns (``scale`` 1e3: samples in s); the keys
        of base.percentiles_ms. Computed again only after a new sample."""
        if self._figures[0] == (self.count, scale):
            return dict(self._figures[1])
        a = self.values()
        if a.size == 0:
            return {"count": 0}
        p50, p99 = quantiles(a, (0.5, 0.99))
        out = {"count": int(a.size), "p50_ms": float(p50) * scale, "p99_ms": float(p99) * scale,
               "max_ms": float(a.max()) * scale, "mean_ms": float(a.mean()) * scale}
        self._figures = ((self.count, scale), out)
        return dict(out)


class ArmLoopStats(LoopStats):
    """LoopStats of the arm node's fixed-rate loop, in rings (cheap to summarise at 500 Hz), with the
    lateness of every cycle: how long after its deadline it woke up. A deadline miss is a cycle whose
    command reached the Arm more than one period after its deadline (lateness + busy > period): by
    then the next cycle's deadline has passed, and a controller cycle at the loop's rate ran on the
    previous command. ``late_half_period`` counts the wake-ups later than half a period (the miss of
    the other nodes' RateLoop), for comparison; ``late_over_<t>ms`` the wake-ups later than t ms since
    the start (the lateness quantiles are those of the last ``keep`` cycles)."""

    LATE_MS = (0.1, 0.5, 1.0, 2.0, 5.0)  # lateness thresholds counted over the whole run

    def __init__(self, period_s: float, keep: int = 4000) -> None:
        super().__init__(period_s, keep)
        self.periods, self.busy, self.lateness = Samples(keep), Samples(keep), Samples(keep)
        self.late_half_period = 0
        self._late_ns = [int(t * 1e6) for t in self.LATE_MS]
        self.late_over = [0] * len(self.LATE_MS)

    def cycle(self, t_ns: int, late_ns: int, busy_ns: int) -> None:
        """A cycle that woke at ``t_ns``, ``late_ns`` after its deadline, and worked ``busy_ns``."""
        if self._last is not None:
            self.periods.append((t_ns - self._last) * 1e-9)
        self._last = t_ns
        self.iterations += 1
        self.lateness.append(late_ns)
        self.busy.append(busy_ns * 1e-9)
        if late_ns * 2e-9 > self.period_s:
            self.late_half_period += 1
        if (late_ns + busy_ns) * 1e-9 > self.period_s:
            self.misses += 1
        for i, t in enumerate(self._late_ns):
            if late_ns <= t:
                break
            self.late_over[i] += 1

    def summary(self) -> dict:
        out = {"iterations": self.iterations, "deadline_misses": self.misses,
               "late_half_period": self.late_half_period,
               **{f"late_over_{t:g}ms": n for t, n in zip(self.LATE_MS, self.late_over)}}
        p, b, late = self.periods.values(), self.busy.values(), self.lateness.figures_ms()
        if p.size:
            mean = float(p.mean())
            out.update(rate_hz=1.0 / mean if mean > 0 else 0.0, period_mean_ms=mean * 1e3,
                       jitter_ms=float(p.std()) * 1e3, period_max_ms=float(p.max()) * 1e3)
        if b.size:
            out.update(busy_mean_ms=float(b.mean()) * 1e3, busy_p99_ms=quantiles(b, (0.99,))[0] * 1e3)
        if late["count"]:
            out.update(lateness_p50_ms=late["p50_ms"], lateness_p99_ms=late["p99_ms"], lateness_max_ms=late["max_ms"])
        return out


class ArmNode(Node):
    """Streams the newest fresh twist to the Arm at its own rate; stops on stale twists, on pause /
    stop and on a law that stops; publishes .../arm/state (each new sample of the Arm's, at most
    STATE_RATE_HZ)."""

    kind = "arm"
    # arm/state is published at most at this rate (every sample of a CB3's 125 Hz, every 4th of an
    # e-Series' 500 Hz; the servo core's frozen-image watch and the recordings need no more), and at
    # once when the status or the reason changes. At the loop's 500 Hz a state message cost about 50 us
    # of CPU (encode, put, Zenoh's tx thread): 2.5 % of a core, plus a decode in every subscriber.
    STATE_RATE_HZ = 125.0

    def __init__(self, spec: ArmNodeSpec, keys: Keys, session) -> None:
        super().__init__(spec.name, keys, session)
        self.watch = set(spec.watch)  # upstream nodes whose loss (liveliness DELETE) stops the cell
        self.lost_nodes: list[str] = []
        self.arm = make_arm(spec.arm_spec)
        self.rate_hz = spec.rate_hz
        self.max_age_ns = int(spec.max_data_age_s * 1e9)
        self.twist_timeout_ns = int(spec.twist_timeout_s * 1e9)
        self.enable_timeout_s = spec.enable_timeout_s
        self.op = OperatorState()
        self._lock = threading.Lock()
        self._twist = None  # (twist, stamp_ns, arrival_ns, seq, status, reason)
        self._want_enable = False
        self.pub_state = data_publisher(session, keys.arm_state)
        self._state_key = keys.arm_state
        self.pub_op = command_publisher(session, keys.operator_of(spec.name), realtime=True)  # to broadcast a latched stop
        self.stats = ArmLoopStats(1.0 / spec.rate_hz)
        self.latencies = Samples(20000)  # capture -> command sent to the Arm (ns)
        self.arrivals = Samples(20000)  # capture -> twist arrived here
        self.hops = Samples(20000)  # servo publish -> twist arrived here
        # a new twist wakes the loop: a lock used as a binary semaphore (held: nothing new; released by
        # the twist callback), waited on with a timeout, in C (an Event's wait is a Condition in Python)
        self._new_twist = threading.Lock()
        self._new_twist.acquire()
        self.scheduling = "not started"
        self._last_sent_seq = -1
        self._last_state_published = None  # (timestamp, status, reason) of the last state published
        self._state_due_ns = 0  # a new sample is published from then on (STATE_RATE_HZ)
        # the next one is due a period after; half a loop period early is on time (the loop's jitter)
        self._state_period_ns = int(1e9 / self.STATE_RATE_HZ - 0.5e9 / self.rate_hz)
        self.moving = False
        self.stop_events = collections.deque(maxlen=20)
        self.last_motion = None  # the newest motion command sent: when, and the capture time of its data
        self.enabled = False
        self.arm_status = "unknown"
        # subscriptions last: their callbacks may run at once
        self.subscribe(keys.arm_cmd, self._on_twist)
        self.subscribe(keys.operator, self._on_operator)
        if self.watch:
            self._subs.append(session.liveliness().declare_subscriber(keys.alive("*"), self._on_alive))

    def _on_twist(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.TWIST, self.keys.arm_cmd)
        if m is None:
            return
        now = time.monotonic_ns()
        # newest by arrival (a sender's stamp orders nothing); the data's age is the stricter of its
        # capture stamp and its arrival (decode refused stamps beyond MAX_FUTURE_NS ahead)
        stamp = min(m.header.stamp_ns, now)
        with self._lock:
            self._twist = (m.body.twist, stamp, now, m.header.seq, m.body.status, m.body.reason)
            self.arrivals.append(now - stamp)
            sent = sent_ns(sample)
            if sent:
                self.hops.append(now - sent)
        with contextlib.suppress(RuntimeError):  # released already: the loop has not taken the last one yet
            self._new_twist.release()

    def _on_operator(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.OPERATOR, self.keys.operator)
        if m is None:
            return
        prev = self.op.mode
        v = self.op.apply_message(m, str(sample.key_expr))
        if m.body.command in (msg.OperatorCommand.ARM, msg.OperatorCommand.STOP) and v is not prev:
            with self._lock:  # a new run starts from no twist: nothing received before it can move the arm
                self._twist = None
        if v is OperatorMode.STOPPED:
            if prev is not OperatorMode.STOPPED or self.moving:
                self._stop(f"operator stop ({self.op.source}): {m.body.reason}", None)  # at once, from the callback
        elif v is OperatorMode.RUNNING and m.body.command is msg.OperatorCommand.ARM and prev is not OperatorMode.RUNNING:
            self._want_enable = True  # on the transition only (the runtime repeats the operator state)

    def _latch_stop(self, reason: str, data_ns) -> None:
        """Stop here and tell the whole cell (an operator STOP with the reason): latched until ARM."""
        self.op.apply(msg.OperatorCommand.STOP, reason)
        self._stop(reason, data_ns)
        with contextlib.suppress(Exception):
            put(self.pub_op, msg.encode_operator(self.next_seq("operator"), time.monotonic_ns(),
                                                msg.OperatorCommand.STOP, f"arm node: {reason}"))

    def _on_alive(self, sample) -> None:
        node = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE and node in self.watch:
            self.lost_nodes.append(node)
            with self._lock:
                tw = self._twist
            self._latch_stop(f"node {node} went away", tw[1] if tw else None)

    def _stop(self, reason: str, data_ns) -> None:
        with contextlib.suppress(Exception):
            self.arm.stop()
        if self.moving or not self.stop_events or self.stop_events[-1]["reason"] != reason:
            self.stop_events.append({"t_ns": time.monotonic_ns(), "data_stamp_ns": data_ns, "reason": reason})
        self.moving = False
        self.reason = reason
        self.counters["stops"] += 1

    def run(self, stop: threading.Event) -> None:
        """Fixed-rate cycles to absolute deadlines; a new twist is also forwarded at once (woken early,
        not a tick). The loop's thread asks for SCHED_FIFO (drivers/realtime.py): it sleeps most of
        each period, and a woken real-time thread runs at once instead of after the pipeline's slice."""
        self.scheduling = realtime_thread()
        period = int(1e9 / self.rate_hz)
        deadline = time.monotonic_ns()
        self.state = "running"
        try:
            while not stop.is_set():
                deadline += period
                now = time.monotonic_ns()
                while now < deadline:  # until the deadline, forwarding new twists as they arrive
                    if not self._new_twist.acquire(timeout=(deadline - now) * 1e-9):
                        now = time.monotonic_ns()
                        break
                    if stop.is_set():
                        break
                    self._cycle(publish_state=False)
                    now = time.monotonic_ns()
                if stop.is_set():
                    break
                late = now - deadline
                if 2 * late > period:  # re-based: no burst of catch-up cycles after a late wake-up
                    deadline = now
                self._cycle()
                self.stats.cycle(now, late, time.monotonic_ns() - now)
                self.maybe_health()
        finally:
            with contextlib.suppress(Exception):
                self.arm.stop()
            with contextlib.suppress(Exception):
                self.arm.close()
            normal_thread()

    def _cycle(self, publish_state: bool = True) -> None:
        if self._want_enable:
            self._want_enable = False
            ok = self.arm.enable(self.enable_timeout_s)
            self.enabled = bool(ok)
            if not ok:
                st = self.arm.state()
                self._latch_stop(f"enable failed: {st.status.value} {st.reason}", None)
        st = self.arm.state()
        # a state once: the driver's sample advances at the controller's rate (125 Hz on a CB3), this
        # loop may run faster; at most STATE_RATE_HZ, but a change of status or reason at once
        seen = (st.timestamp_ns, st.status, st.reason)
        last = self._last_state_published
        if seen != last:
            self.arm_status = st.status.value
            t = time.monotonic_ns()
            if publish_state and (t >= self._state_due_ns or last is None or seen[1:] != last[1:]):
                self._last_state_published = seen
                self._state_due_ns = t + self._state_period_ns
                put(self.pub_state, msg.encode_arm_state(self.next_seq(self._state_key), st.timestamp_ns,
                                                         st.T_base_tcp, st.tcp_twist, self.arm_status, st.reason))
        now = time.monotonic_ns()
        with self._lock:
            tw = self._twist
        op = self.op.mode
        if op is OperatorMode.RUNNING and self.enabled and st.status is not ArmStatus.READY:
            # the driver disarmed itself (a fault, a stopped program, a stale stream): nothing moves
            # until an operator enable, so the whole cell stops and says why instead of idling
            self.enabled = False
            self._latch_stop(f"arm {st.status.value}: {st.reason}; clear it, then arm the cell again",
                             tw[1] if tw else None)
            return
        if op is not OperatorMode.RUNNING:
            if self.moving or self.reason != f"cell {op}":
                self._stop(f"cell {op}", tw[1] if tw else None)
            return
        if tw is None:
            if self.moving:
                self._stop("no twist yet", None)
            return
        twist, stamp, arrival, seq, status, reason = tw
        if now - stamp > self.max_age_ns:
            why = f"stale twist: its data is {(now - stamp) * 1e-6:.0f} ms old (limit {self.max_age_ns * 1e-6:.0f} ms)"
            if self.moving or not self.reason.startswith("stale twist"):
                self._stop(why, stamp)
            return
        if now - arrival > self.twist_timeout_ns:
            if self.moving or not self.reason.startswith("no twist"):
                self._stop(f"no twist for {(now - arrival) * 1e-6:.0f} ms", stamp)
            return
        if status is not msg.TwistStatus.RUNNING:
            if self.moving or self.reason != f"law {status.name.lower()}: {reason}":
                self._stop(f"law {status.name.lower()}: {reason}", stamp)
            return
        if not np.isfinite(twist).all():  # decode refuses them already: never send one
            self._stop("non-finite twist", stamp)
            return
        with self.op.lock:  # a STOP applied by the operator callback cannot slip between check and send
            if self.op.mode is not OperatorMode.RUNNING:
                return
            # the driver itself stops the arm once the data behind this twist is too old, even if this
            # thread is late (a loaded host): it streams from its own process at the arm's rate
            ok = self.arm.speed_camera(twist, expires_ns=stamp + self.max_age_ns)
        if ok:
            t = time.monotonic_ns()
            self.moving = True
            self.reason = ""
            self.last_motion = {"t_ns": t, "data_stamp_ns": stamp}
            if seq != self._last_sent_seq:
                self._last_sent_seq = seq
                self.latencies.append(t - stamp)
            self.counters["sent"] += 1
        else:
            self.counters["refused"] += 1
            self.reason = f"arm refused the command: {st.status.value} {st.reason}"

    def health(self) -> dict:
        h = super().health()
        h.update(operator=self.op.mode, arm_status=self.arm_status, moving=self.moving, enabled=self.enabled,
                 latency=self.latencies.figures_ms(), latency_arrival=self.arrivals.figures_ms(),
                 hop={self.keys.arm_cmd: self.hops.figures_ms()}, scheduling=self.scheduling,
                 stop_events=list(self.stop_events), last_motion=self.last_motion,
                 lost_nodes=self.lost_nodes)
        return h
