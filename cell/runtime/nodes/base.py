"""The node base: loop figures (LoopStats, RateLoop), the Node every node derives from (health,
liveliness, malformed-message handling) and the operator state each node keeps (OperatorState)."""

from __future__ import annotations

import collections
import contextlib
import enum
import logging
import threading
import time

import numpy as np

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import Keys, data_publisher, put
from servocell.cell.runtime.security import may_arm, operator_source

log = logging.getLogger("servocell.nodes")

HEALTH_PERIOD_S = 0.2
# A message stamped later than its arrival by more than this is refused (counted "future_stamp"):
# every stamp is the monotonic clock of this host, taken at capture or at sending, so a future stamp
# is a forgery or a clock of another host, and it must not make stale data look fresh.
MAX_FUTURE_NS = 2_000_000


# --- loop figures ------------------------------------------------------------------------------


class LoopStats:
    """Periods of a loop (rolling), deadline misses, processing times."""

    def __init__(self, period_s: float | None, keep: int = 4000) -> None:
        self.period_s = period_s
        self.periods = collections.deque(maxlen=keep)
        self.busy = collections.deque(maxlen=keep)
        self.misses = 0
        self.iterations = 0
        self._last = None

    def tick(self, t_ns: int) -> None:
        if self._last is not None:
            self.periods.append((t_ns - self._last) * 1e-9)
        self._last = t_ns
        self.iterations += 1

    def done(self, busy_s: float, budget_s: float | None = None) -> None:
        self.busy.append(busy_s)
        b = budget_s if budget_s is not None else self.period_s
        if b is not None and busy_s > b:
            self.misses += 1

    def summary(self) -> dict:
        p = np.array(self.periods)
        b = np.array(self.busy)
        out = {"iterations": self.iterations, "deadline_misses": self.misses}
        if p.size:
            out.update(rate_hz=float(1.0 / p.mean()) if p.mean() > 0 else 0.0, period_mean_ms=float(p.mean() * 1e3),
                       jitter_ms=float(p.std() * 1e3), period_max_ms=float(p.max() * 1e3))
        if b.size:
            out.update(busy_mean_ms=float(b.mean() * 1e3), busy_p99_ms=float(np.percentile(b, 99) * 1e3))
        return out


class RateLoop:
    """Sleep until the next deadline of a fixed-rate loop. An iteration that starts more than half a
    period after its deadline is a deadline miss (the schedule is then re-based: no burst of
    catch-up iterations)."""

    def __init__(self, rate_hz: float, stats: LoopStats) -> None:
        self.period_ns = int(1e9 / rate_hz)
        self.stats = stats
        self.next_ns = time.monotonic_ns()

    def wait(self, stop: threading.Event) -> bool:
        now = time.monotonic_ns()
        self.next_ns += self.period_ns
        if now > self.next_ns:
            if now - self.next_ns > self.period_ns // 2:
                self.stats.misses += 1
                self.next_ns = now
        else:
            stop.wait((self.next_ns - now) * 1e-9)
        self.stats.tick(time.monotonic_ns())
        return not stop.is_set()


def percentiles_ms(values_ns) -> dict:
    a = np.asarray(values_ns, dtype=float) * 1e-6
    if a.size == 0:
        return {"count": 0}
    return {"count": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()), "mean_ms": float(a.mean())}


# --- the node base ------------------------------------------------------------------------------


PROCESS_PRIORITY = "normal (in the caller's process)"  # node_main raises it for a spawned node


class Node:
    kind = "node"

    def __init__(self, name: str, keys: Keys, session) -> None:
        self.name = name
        self.keys = keys
        self.session = session
        self.counters = collections.Counter()
        self.state = "starting"
        self.reason = ""
        # a device fault the node cannot act on itself (a camera gone, the laser's firmware gone): in
        # its health, where the runtime sees it and stops the cell with it (supervisor.Cell._on_health)
        self.fault = ""
        self.stats = LoopStats(None)
        self._health_pub = data_publisher(session, keys.health(name))
        self._health_seq = 0
        self._next_health = 0.0
        self._token = session.liveliness().declare_token(keys.alive(name))
        self._subs = []
        self._pubs_seq = collections.Counter()
        self._malformed_logged = 0
        self.last_malformed = ""
        self._cpu_start = self._cpu_last = (time.monotonic(), time.process_time())

    # messages
    def decode(self, data: bytes, expect: msg.MsgType, key: str):
        try:
            m = msg.decode(data, expect)
        except msg.MessageError as exc:
            self.counters["malformed"] += 1
            self.counters[f"malformed:{key.rsplit('/', 1)[-1]}"] += 1
            if self._malformed_logged < 5 or self.counters["malformed"] % 100 == 0:
                log.warning("%s: dropped a malformed message on %s: %s", self.name, key, exc)
                self._malformed_logged += 1
            self.last_malformed = f"{key}: {exc}"
            return None
        ahead = m.header.stamp_ns - time.monotonic_ns()
        if ahead > MAX_FUTURE_NS:
            self.counters["future_stamp"] += 1
            self.last_malformed = f"{key}: stamped {ahead * 1e-6:.1f} ms in the future (refused beyond {MAX_FUTURE_NS * 1e-6:g} ms)"
            if self.counters["future_stamp"] <= 5 or self.counters["future_stamp"] % 100 == 0:
                log.warning("%s: refused %s", self.name, self.last_malformed)
            return None
        self.counters["received"] += 1
        return m

    def next_seq(self, key: str) -> int:
        self._pubs_seq[key] += 1
        return self._pubs_seq[key]

    def subscribe(self, key: str, callback) -> None:
        self._subs.append(self.session.declare_subscriber(key, callback))

    # health
    def health(self) -> dict:
        return {"node": self.name, "kind": self.kind, "state": self.state, "reason": self.reason,
                "fault": self.fault,
                "priority": PROCESS_PRIORITY, "counters": dict(self.counters), "loop": self.stats.summary(),
                "cpu": self.cpu_share(), "last_malformed": self.last_malformed, **self._operator_health()}

    def cpu_share(self) -> dict:
        """CPU time of this node's process (every thread: Zenoh's, OpenCV's, the driver's) as a share
        of one core, since the last health report and since the node started (a node run in the
        runtime's own process counts the whole process)."""
        now = (time.monotonic(), time.process_time())
        (w0, c0), (w1, c1) = self._cpu_start, self._cpu_last
        self._cpu_last = now
        return {"recent_pct": 100.0 * (now[1] - c1) / max(now[0] - w1, 1e-9),
                "mean_pct": 100.0 * (now[1] - c0) / max(now[0] - w0, 1e-9)}

    def _operator_health(self) -> dict:
        op = getattr(self, "op", None)
        if op is None:
            return {}
        return {"operator_source": op.source, "operator_refused": [list(r) for r in op.refused]}

    def maybe_health(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now >= self._next_health:
            self._next_health = now + HEALTH_PERIOD_S
            self._health_seq += 1
            with contextlib.suppress(Exception):
                put(self._health_pub, msg.encode_health(self._health_seq, time.monotonic_ns(), self.health()))

    def run(self, stop: threading.Event) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        self.state = "closed"
        self.maybe_health(force=True)
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        with contextlib.suppress(Exception):
            self._token.undeclare()


class OperatorMode(str, enum.Enum):
    """The cell's operator state (a str: health reports and compares it as its value)."""

    IDLE = "idle"
    RUNNING = "running"
    PAUSED = "paused"
    STOPPED = "stopped"

    def __str__(self) -> str:  # "running" in f-strings on every Python version
        return self.value


class OperatorState:
    """The cell's operator state as each node sees it: idle -> (ARM) running <-> (PAUSE/RESUME)
    paused; STOP -> stopped, latched until the next ARM. Stop always wins: a RESUME after a STOP does
    nothing.

    Commands are ordered by their arrival here, never by the sender's clock (a stamp is no
    authority: a STOP stamped 2^63-1 must not outlive the next ARM). A command seen before from the
    same source (the same sequence number and stamp: the runtime repeating its state for late
    subscribers) is not applied again. An ARM or RESUME counts only from an arming identity
    (security.may_arm: the runtime, an operator); from any other source it is refused and counted."""

    def __init__(self) -> None:
        self.mode = OperatorMode.IDLE
        self.reason = "not armed yet"
        self.armed_ns = 0
        self.source = ""  # who sent the command now in force
        self.refused: collections.deque = collections.deque(maxlen=20)  # (source, command, reason)
        self.duplicates = 0
        self._seen: dict[str, collections.deque] = {}
        self.lock = threading.Lock()

    def apply(self, command: msg.OperatorCommand, reason: str = "", source: str | None = None,
              seq: int | None = None, stamp_ns: int | None = None) -> OperatorMode:
        """Apply a command that arrived now. ``source``: the sending identity (the operator key's last
        part; None: this node itself); ``seq``, ``stamp_ns``: the message's, to recognise a repeat."""
        with self.lock:
            if source is not None:
                if seq is not None:
                    seen = self._seen.setdefault(source, collections.deque(maxlen=64))
                    if (seq, stamp_ns) in seen:
                        self.duplicates += 1
                        return self.mode
                    seen.append((seq, stamp_ns))
                if command in (msg.OperatorCommand.ARM, msg.OperatorCommand.RESUME) and not may_arm(source):
                    self.refused.append((source, command.name, reason))
                    return self.mode
            if command is msg.OperatorCommand.STOP:
                self.mode, self.reason = OperatorMode.STOPPED, reason or "operator stop"
            elif command is msg.OperatorCommand.ARM and self.mode is not OperatorMode.RUNNING:
                self.mode, self.reason, self.armed_ns = OperatorMode.RUNNING, "", time.monotonic_ns()
            elif command is msg.OperatorCommand.PAUSE and self.mode is OperatorMode.RUNNING:
                self.mode, self.reason = OperatorMode.PAUSED, reason or "operator pause"
            elif command is msg.OperatorCommand.RESUME and self.mode is OperatorMode.PAUSED:
                self.mode, self.reason = OperatorMode.RUNNING, ""
            else:
                return self.mode
            self.source = source or "self"
            return self.mode

    def apply_message(self, m, key: str) -> OperatorMode:
        """Apply a decoded OPERATOR message that arrived on ``key`` (operator/<identity>)."""
        return self.apply(m.body.command, m.body.reason, operator_source(key), m.header.seq, m.header.stamp_ns)
