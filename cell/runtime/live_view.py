"""A live view of a running cell in Foxglove: the Foxglove SDK's WebSocket server, fed from the cell's
bus by a read-only subscriber (a monitor: on a secure cell it joins as the ``monitor`` identity, which
the ACL lets read and never publish), with the channels a recording has (cell/runtime/foxglove_channels.py:
RawImage, CameraCalibration, ImageAnnotations, FrameTransforms, JSON with schemas). Open Foxglove ->
"Open connection" -> Foxglove WebSocket -> ws://HOST:PORT, and import deploy/foxglove-layout.json.

The conversion runs on its own thread behind a small queue: a slow viewer or a burst of frames drops
the oldest samples (counted in ``dropped``), never delays the bus's callbacks.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time

from servocell.cell.runtime import messages as msg

log = logging.getLogger(__name__)

QUEUE_SAMPLES = 64


class LiveView:
    """Serve cell ``cell``'s bus to Foxglove on ws://host:port (port 0: a free one; see ``port``)."""

    def __init__(self, session, cell: str, metadata: dict | None = None, host: str = "127.0.0.1",
                 port: int = 8765) -> None:
        import foxglove  # the Rust extension: only when a live view is asked for

        from servocell.cell.runtime.foxglove_channels import FoxgloveChannels

        self._foxglove = foxglove
        self._ctx = foxglove.Context()
        self._server = foxglove.start_server(name=f"servocell {cell}", host=host, port=port, context=self._ctx)
        self.host = host
        self._fox = FoxgloveChannels(cell, metadata)
        self._channels: dict[str, object] = {}
        self._q: queue.Queue = queue.Queue(QUEUE_SAMPLES)
        self.forwarded = 0
        self.dropped = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._work, daemon=True, name="foxglove-live")
        self._thread.start()
        self._sub = session.declare_subscriber(f"servocell/{cell}/**", self._on_sample)

    @property
    def port(self) -> int:
        return int(self._server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _on_sample(self, sample) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes())
        try:
            self._q.put_nowait(item)
        except queue.Full:
            with contextlib.suppress(queue.Empty):
                self._q.get_nowait()  # the oldest goes: the view is live, not complete
            self.dropped += 1
            with contextlib.suppress(queue.Full):
                self._q.put_nowait(item)

    def _channel(self, topic: str, ref):
        ch = self._channels.get(topic)
        if ch is None:
            schema = self._foxglove.Schema(name=ref.name, encoding=ref.encoding, data=ref.data)
            ch = self._channels[topic] = self._foxglove.Channel(topic, schema=schema,
                                                                message_encoding=ref.message_encoding,
                                                                context=self._ctx)
        return ch

    def _work(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            key, data = item
            try:
                m = msg.decode(data)
                now = time.time_ns()
                for topic, ref, payload in self._fox.derive(key, m):
                    self._channel(topic, ref).log(payload, log_time=now)
                self.forwarded += 1
            except Exception as exc:  # noqa: BLE001 - a malformed sample or a conversion error: skipped, counted
                self.errors += 1
                if self.errors <= 5:
                    log.warning("live view: %s skipped: %s", key, exc)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()
        self._q.put(None)
        self._thread.join(5.0)
        with contextlib.suppress(Exception):
            self._server.stop()
