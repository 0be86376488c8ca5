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
from servocell.cell.runtime.nodes.base import LoopStats, Node, OperatorMode, OperatorState, RateLoop, percentiles_ms
from servocell.cell.runtime.specs import ArmNodeSpec


class ArmNode(Node):
    """Streams the newest fresh twist to the Arm at its own rate; stops on stale twists, on pause /
    stop and on a law that stops; publishes .../arm/state every cycle."""

    kind = "arm"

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
        self.pub_op = command_publisher(session, keys.operator_of(spec.name), realtime=True)  # to broadcast a latched stop
        self.stats = LoopStats(1.0 / spec.rate_hz)
        self.latencies = collections.deque(maxlen=20000)  # capture -> command sent to the Arm
        self.arrivals = collections.deque(maxlen=20000)  # capture -> twist arrived here
        self.hops = collections.deque(maxlen=20000)  # servo publish -> twist arrived here
        self._new_twist = threading.Event()
        self._last_sent_seq = -1
        self._last_state_published = None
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
        self._new_twist.set()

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
        """Fixed-rate cycles; a new twist is also forwarded at once (woken early, not a tick)."""
        loop = RateLoop(self.rate_hz, self.stats)
        self.state = "running"
        try:
            while not stop.is_set():
                while True:  # until the next deadline, forwarding new twists as they arrive
                    left = (loop.next_ns + loop.period_ns - time.monotonic_ns()) * 1e-9
                    if left <= 0 or stop.is_set() or not self._new_twist.wait(left):
                        break
                    self._new_twist.clear()
                    self._cycle(publish_state=False)
                if not loop.wait(stop):
                    break
                t0 = time.perf_counter()
                self._cycle()
                self.stats.done(time.perf_counter() - t0)
                self.maybe_health()
        finally:
            with contextlib.suppress(Exception):
                self.arm.stop()
            with contextlib.suppress(Exception):
                self.arm.close()

    def _cycle(self, publish_state: bool = True) -> None:
        if self._want_enable:
            self._want_enable = False
            ok = self.arm.enable(self.enable_timeout_s)
            self.enabled = bool(ok)
            if not ok:
                st = self.arm.state()
                self._latch_stop(f"enable failed: {st.status.value} {st.reason}", None)
        st = self.arm.state()
        self.arm_status = st.status.value
        # a state once: the driver's sample advances at the controller's rate (125 Hz on a CB3), this
        # loop may run faster; a change of status or reason is published whatever its timestamp
        seen = (st.timestamp_ns, st.status, st.reason)
        if publish_state and seen != self._last_state_published:
            self._last_state_published = seen
            put(self.pub_state, msg.encode_arm_state(self.next_seq(self.keys.arm_state), st.timestamp_ns, st.T_base_tcp,
                                                     st.tcp_twist, st.status.value, st.reason))
        now = time.monotonic_ns()
        with self._lock:
            tw = self._twist
        op = self.op.mode
        if op is OperatorMode.RUNNING and self.enabled and st.status.value != "ready":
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
        if not np.all(np.isfinite(twist)):  # decode refuses them already: never send one
            self._stop("non-finite twist", stamp)
            return
        with self.op.lock:  # a STOP applied by the operator callback cannot slip between check and send
            if self.op.mode is not OperatorMode.RUNNING:
                return
            # the driver itself stops the arm once the data behind this twist is too old, even if this
            # thread is late (a loaded host): it streams from its own process at the arm's rate
            ok = self.arm.speed_camera(twist, expires_ns=stamp + self.max_age_ns)
        if ok:
            self.moving = True
            self.reason = ""
            self.last_motion = {"t_ns": time.monotonic_ns(), "data_stamp_ns": stamp}
            if seq != self._last_sent_seq:
                self._last_sent_seq = seq
                self.latencies.append(time.monotonic_ns() - stamp)
            self.counters["sent"] += 1
        else:
            self.counters["refused"] += 1
            self.reason = f"arm refused the command: {st.status.value} {st.reason}"

    def health(self) -> dict:
        h = super().health()
        h.update(operator=self.op.mode, arm_status=self.arm_status, moving=self.moving, enabled=self.enabled,
                 latency=percentiles_ms(self.latencies), latency_arrival=percentiles_ms(self.arrivals),
                 hop={self.keys.arm_cmd: percentiles_ms(self.hops)},
                 stop_events=list(self.stop_events), last_motion=self.last_motion,
                 lost_nodes=self.lost_nodes)
        return h
