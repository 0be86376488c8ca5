"""The camera node: reads a Camera (cell/devices.py makes it from the spec) and publishes its frames."""

from __future__ import annotations

import contextlib
import threading
import time

from servocell.cell.devices import make_camera
from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import Keys, frame_publisher, put
from servocell.cell.runtime.nodes.base import LoopStats, Node, OperatorMode, OperatorState, RateLoop
from servocell.cell.runtime.specs import CameraNodeSpec


class CameraNode(Node):
    """Reads a Camera and publishes its frames (newest-wins, DROP) on .../camera/<name>/frame.

    The spec (CameraNodeSpec): rate_hz: the camera's frame rate (the loop figures' period). paced: the camera gives a frame on
    every read (sim, replay: cell/devices.camera_is_paced), so the node reads it at ``rate_hz``;
    otherwise each read waits for the camera's next frame. hold_until_running: until the cell runs
    (and while it is paused or stopped) the newest frame is published again, stamped now, instead of
    a new one (a replay of a recorded path starts where it starts, not where it got while idle)."""

    kind = "camera"

    def __init__(self, spec: CameraNodeSpec, keys: Keys, session) -> None:
        super().__init__(spec.name, keys, session)
        self.camera_name = spec.camera_spec.get("name", "cam0")
        self.cam = make_camera(spec.camera_spec)
        self.rate_hz = spec.rate_hz
        self.paced = spec.paced
        self.hold_until_running = spec.hold_until_running
        self._held = None  # the newest frame read (hold_until_running)
        self.key = keys.frame(self.camera_name)
        self.pub = frame_publisher(session, self.key)
        self.stats = LoopStats(1.0 / self.rate_hz)
        self.op = OperatorState()
        self.subscribe(keys.operator, self._on_operator)

    def _on_operator(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.OPERATOR, self.keys.operator)
        if m is not None:
            self.op.apply_message(m, str(sample.key_expr))

    def _next_frame(self):
        if self.hold_until_running and self._held is not None and self.op.mode is not OperatorMode.RUNNING:
            f = self._held
            return f.image, time.monotonic_ns(), f.frame_id, f.encoding
        f = self.cam.read(0.5)
        if f is None:
            return None
        self._held = f
        return f.image, f.timestamp_ns, f.frame_id, f.encoding

    def run(self, stop: threading.Event) -> None:
        self.cam.start()
        self.state = "running"
        loop = RateLoop(self.rate_hz, self.stats) if self.paced else None
        try:
            while not stop.is_set():
                if loop is not None:
                    if not loop.wait(stop):
                        break
                t0 = time.perf_counter()
                try:
                    f = self._next_frame()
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
                image, stamp_ns, frame_id, encoding = f
                put(self.pub, msg.encode_frame(self.next_seq(self.key), stamp_ns, image, frame_id, encoding))
                self.counters["published"] += 1
                self.stats.done(time.perf_counter() - t0)
                self.maybe_health()
        finally:
            with contextlib.suppress(Exception):
                self.cam.stop()
            with contextlib.suppress(Exception):
                self.cam.close()
