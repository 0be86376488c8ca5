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
    a new one (a replay of a recorded path starts where it starts, not where it got while idle).

    A camera that gives no frame for ``no_frame_fault_s`` (reads timing out or failing: unplugged, a
    USB reset) is a fault: ``fault`` in the health names it ("camera cam0 unplugged: ..." when the
    driver's ``last_error`` says the device is gone), and the runtime stops the cell with it; the
    fault clears with the next frame (the driver re-opens a device that comes back), the cell stays
    stopped until the next ARM."""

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
        # a few frame periods, and at least one read's timeout (0.5 s)
        self.no_frame_fault_s = max(0.5, 3.0 / self.rate_hz)
        self._last_frame = time.monotonic()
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

    def _no_frame(self, why: str) -> None:
        gap = time.monotonic() - self._last_frame
        if gap >= self.no_frame_fault_s and not self.fault:
            what = "unplugged" if "no such device" in why else "gives no frames"
            self.fault = f"camera {self.camera_name} {what}: no frame for {gap:.1f} s ({why})"
            self.reason = self.fault
            self.maybe_health(force=True)
        else:
            self.maybe_health()

    def run(self, stop: threading.Event) -> None:
        self.cam.start()
        self._last_frame = time.monotonic()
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
                    self._no_frame(str(exc))
                    stop.wait(0.05)
                    continue
                if f is None:
                    self.counters["timeouts"] += 1
                    self._no_frame(getattr(self.cam, "last_error", None) or "reads time out")
                    continue
                self._last_frame = time.monotonic()
                if self.fault:
                    self.counters["recovered"] += 1
                    self.fault = ""
                    self.maybe_health(force=True)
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
