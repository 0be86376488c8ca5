"""Small helpers shared by the tests (importable: pytest puts tests/ on sys.path)."""

import time


def wait_for(pred, timeout: float, step: float = 0.01):
    """Poll pred() until it is truthy or timeout seconds pass; returns its last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return pred()


def emulator():
    """Generator for a fixture: a UR controller emulator process on a fresh loopback address, always closed."""
    from servocell.sim.ur_controller import EmulatorProcess

    e = EmulatorProcess()
    try:
        yield e
    finally:
        e.close()


def run_summary(rep: dict) -> dict:
    """What a failed cell run's assertion should show: how long, how late, why it stopped."""
    import collections

    servo = rep.get("nodes", {}).get("servo", {})
    reasons = collections.Counter(e["reason"].split(":")[0] for e in rep.get("stop_events", []))
    return {"elapsed_s": round(rep.get("elapsed_s", 0.0), 1), "final": rep.get("final"), "events": rep.get("events"),
            "latency": {k: rep.get("latency", {}).get(k) for k in ("p50_ms", "p99_ms", "max_ms")},
            "stop_reasons": dict(reasons), "zero_reasons": servo.get("zero_reasons"),
            "rates_hz": {k: v.get("rate_hz") for k, v in rep.get("loops", {}).items()},
            "priority": {k: v.get("priority") for k, v in rep.get("nodes", {}).items()}}


class FakeSample:
    """A Zenoh sample as the Recorder reads one: key_expr and payload.to_bytes()."""

    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr, self._data = key, data
        self.payload = self

    def to_bytes(self) -> bytes:
        return self._data


class FakeSession:
    """What the Recorder uses of a Zenoh session: one subscriber, fed by the test (``callback``)."""

    def declare_subscriber(self, _key, callback):
        self.callback = callback
        return self

    def undeclare(self) -> None:
        pass


def wait_until(pred, timeout_s: float = 3.0, poll_s: float = 0.01) -> bool:
    """True as soon as pred() is, False after timeout_s: the runtime's own (Cell.wait)."""
    from servocell.cell.runtime.supervisor import wait_until as runtime_wait_until  # Zenoh: only when used

    return runtime_wait_until(pred, timeout_s, poll_s)
