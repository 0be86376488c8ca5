"""The camera node: reads a Camera (cell/devices.py makes it from the spec) and publishes its frames."""

from __future__ import annotations

import contextlib
import threading
import time

from servocell.cell.devices import make_camera
from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import frame_publisher, put
from servocell.cell.runtime.nodes.base import LoopStats, Node, OperatorState, RateLoop


class CameraNode(Node):
    """Reads a Camera and publishes its frames (newest-wins, DROP) on .../camera/<name>/frame."""

    kind = "camera"

    def __init__(self, name, keys, session, camera_spec: dict, rate_hz: float | None = None) -> None:
        super().__init__(name, keys, session)
        self.camera_name = camera_spec.get("name", "cam0")
        self.cam = make_camera(camera_spec)
        self.rate_hz = rate_hz or getattr(self.cam, "fps", None) or 60.0
        self.key = keys.frame(self.camera_name)
        self.pub = frame_publisher(session, self.key)
        self.stats = LoopStats(1.0 / self.rate_hz)
        self.op = OperatorState()
        self.subscribe(keys.operator, self._on_operator)

    def _on_operator(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.OPERATOR, self.keys.operator)
        if m is not None:
            v = self.op.apply(m.body.command, m.body.reason, m.header.stamp_ns)
            if hasattr(self.cam, "playing"):
                self.cam.playing = v == "running"

    def run(self, stop: threading.Event) -> None:
        self.cam.start()
        self.state = "running"
        loop = RateLoop(self.rate_hz, self.stats) if getattr(self.cam, "needs_pacing", False) else None
        try:
            while not stop.is_set():
                if loop is not None:
                    if not loop.wait(stop):
                        break
                t0 = time.perf_counter()
                try:
                    f = self.cam.read(0.5)
                except Exception as exc:  # noqa: BLE001 - a camera error is reported, the node lives on
                    self.counters["camera_errors"] += 1
                    self.reason = f"camera error: {exc}"
                    stop.wait(0.05)
                    continue
                if f is None:
                    self.counters["timeouts"] += 1
                    self.maybe_health()
                    continue
                if loop is None:
                    self.stats.tick(time.monotonic_ns())
                put(self.pub, msg.encode_frame(self.next_seq(self.key), f.timestamp_ns, f.image, f.frame_id, f.encoding))
                self.counters["published"] += 1
                self.stats.done(time.perf_counter() - t0)
                self.maybe_health()
        finally:
            with contextlib.suppress(Exception):
                self.cam.stop()
