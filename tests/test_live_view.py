"""The live view: the default (secure) cell served over the Foxglove WebSocket protocol by the SDK's
server; a plain WebSocket client (the `websockets` package, not the SDK) reads the advertised channels
and one image, decoded with the schema the server advertised."""

import asyncio
import base64
import json
import os
import struct
import time

import numpy as np
import pytest

pytest.importorskip("websockets")
import websockets  # noqa: E402
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

from servocell.cell.config import DEFAULT_CONFIG, load_config  # noqa: E402
from servocell.cell.runtime.plan import plan_cell  # noqa: E402
from servocell.cell.runtime.supervisor import Cell  # noqa: E402

pytestmark = pytest.mark.timeout(120)


def _proto_class(name: str, fds_bytes: bytes):
    fds = descriptor_pb2.FileDescriptorSet.FromString(fds_bytes)
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    while pending:  # dependencies first
        for f in list(pending):
            try:
                pool.Add(f)
                pending.remove(f)
            except TypeError:
                continue
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


async def _read(url: str, topic: str, want: set, timeout_s: float = 20.0):
    """The advertised channels (until ``want`` are all there) and the payload of one message of ``topic``."""
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                  max_size=None) as ws:
        channels, payload, subscribed = {}, None, False
        end = time.monotonic() + timeout_s
        while (payload is None or not want <= set(channels)) and time.monotonic() < end:
            m = await asyncio.wait_for(ws.recv(), timeout_s)
            if isinstance(m, str):
                d = json.loads(m)
                if d.get("op") == "advertise":
                    channels.update({c["topic"]: c for c in d["channels"]})
            elif m[0] == 1 and payload is None:  # message data: opcode, subscription id, log time, payload
                sub, _log_time = struct.unpack_from("<IQ", m, 1)
                assert sub == 7
                payload = m[13:]
            if topic in channels and not subscribed:
                await ws.send(json.dumps({"op": "subscribe",
                                          "subscriptions": [{"id": 7, "channelId": channels[topic]["id"]}]}))
                subscribed = True
        assert payload is not None and want <= set(channels), (sorted(channels), payload is None)
        return channels, channels[topic], payload


def test_a_websocket_client_sees_the_channels_and_decodes_an_image():
    cfg = load_config(DEFAULT_CONFIG)
    cell = Cell(plan_cell(cfg, base_port=25000 + (os.getpid() * 17) % 4000), live_view_port=0)
    try:
        cell.start()
        assert cell.live_view is not None and cell.live_view.port > 0
        want = {"/camera/cam0/image", "/tf", "/camera/cam0/annotations", "/arm/state", "/health/arm"}
        channels, ch, payload = asyncio.run(_read(cell.live_view.url, "/camera/cam0/image", want))
        for topic, schema in (("/camera/cam0/image", "foxglove.RawImage"), ("/tf", "foxglove.FrameTransforms"),
                              ("/camera/cam0/annotations", "foxglove.ImageAnnotations")):
            assert channels[topic]["schemaName"] == schema, channels.get(topic)
        assert {"/arm/state", "/health/arm"} <= set(channels)
        assert channels["/health/arm"]["encoding"] == "json"
        assert ch["encoding"] == "protobuf"
        cls = _proto_class(ch["schemaName"], base64.b64decode(ch["schema"]))
        img = cls.FromString(payload)
        assert (img.width, img.height, img.encoding) == (640, 480, "mono8")
        pixels = np.frombuffer(img.data, np.uint8).reshape(img.height, img.step)[:, :img.width]
        assert pixels.std() > 5  # a rendered frame, not a blank buffer
        assert cell.live_view.forwarded > 0
    finally:
        cell.close()
