"""Recording the cell's traffic to MCAP and replaying it into a tracker and a servo core.

``servocell record --cell NAME --out FILE.mcap [--duration S] [--connect tcp/HOST:PORT]`` subscribes to
``servocell/<cell>/**`` and writes every message:

- on its key expression as topic, message encoding ``servocell.v1`` (the binary messages of
  cell/runtime/messages.py, unchanged: what replay needs);
- and what Foxglove shows (cell/runtime/foxglove_channels.py): frames as ``foxglove.RawImage``, the
  camera model as ``foxglove.CameraCalibration``, tracked and desired features as
  ``foxglove.ImageAnnotations``, the arm's frames as ``foxglove.FrameTransforms`` (the SDK's protobuf
  schemas), every other message as JSON on ``/<key under the cell>`` with its JSON schema
  (cell/runtime/channels.py). ``Recorder(..., foxglove=False)`` / ``servocell record --raw-only``
  writes the raw channels only.

``servocell run --record FILE.mcap`` records the cell it runs and stores the tracker and servo node
specs (taught marks, K_hat, gains) as MCAP metadata ``servocell.nodes``.

``servocell replay FILE.mcap [--speed S]`` starts that tracker and servo core (and an arm node on a
NullArm) in one process on a fresh loopback bus, publishes the recorded frames with the operator's
commands (ARM, PAUSE, STOP) where they came in the run, and compares the replayed twists with the
recorded ones. By default frame by frame: the frames the recorded tracker processed, each waiting
for its twist (up to ``FRAME_WAIT_S``) and keeping its recorded capture time (shifted by a constant;
the staleness limits are off), so the replayed tracker and law go through the states of the run on
its own clock: the same twists whatever the desk machine's speed. ``--speed S`` > 0 plays them at
S x their recorded pace instead, stamped now (the staleness rules hold), newest-wins as in the cell
(a slow machine then drops frames, as the cell would).

A recording survives its recorder: SIGINT / SIGTERM stop ``servocell run`` / ``servocell record`` the
normal way (the file gets its summary); a SIGKILL loses what the writer held in memory (chunks close
at ``Recorder.CHUNK_BYTES`` and at least every ``Recorder.FLUSH_PERIOD_S``), and ``read_recording`` /
replay read the rest with a warning saying how much is there (cell/runtime/recording_file.py, which
also repairs such a file: ``servocell recording repair``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import BusConfig, Keys, command_publisher, frame_publisher, open_session, put
from servocell.cell.runtime.channels import is_operator_key
from servocell.cell.runtime.nodes.run import InProcessNode
from servocell.cell.runtime.specs import ArmNodeSpec, spec_from_dict

log = logging.getLogger(__name__)

RAW_ENCODING = "servocell.v1"
_MESSAGE_RECORD = 31  # an MCAP Message record's bytes besides its data (opcode, length, channel, sequence, times)
_STAMP_OFFSET = 16  # capture time in the header: <2sBBIQ then q


class Recorder:
    """Writes every sample under ``servocell/<cell>/**`` of a session to an MCAP file (a writer thread).

    Killed (SIGKILL, power cut), it loses at most what it held in memory: a chunk is closed and
    handed to the operating system when it reaches ``CHUNK_BYTES`` (two of the simulated cell's
    640 x 480 frames with their RawImage copies, about 0.07 s at 30 Hz; a chunk is closed early
    rather than split a frame from its copy) and at the latest ``FLUSH_PERIOD_S`` after its first message,
    so the chunks already on the disk are whole; ``read_recording`` reads them back and
    ``servocell recording repair`` makes the file complete again."""

    CHUNK_BYTES = 1024 * 1024  # uncompressed; the mcap writer's default
    FLUSH_PERIOD_S = 0.25  # the longest a message waits in memory before its chunk goes to the file

    def __init__(self, session, cell: str, path: str, metadata: dict | None = None, foxglove: bool = True) -> None:
        from mcap.writer import Writer

        fox = None
        if foxglove:
            from servocell.cell.runtime.foxglove_channels import METADATA_NAME, FoxgloveChannels

            fox = FoxgloveChannels(cell, metadata)
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        self._w = Writer(self._f, chunk_size=self.CHUNK_BYTES)
        self._closed = False
        self._w.start(profile="", library="servocell")
        if metadata:
            self._w.add_metadata("servocell.nodes", {k: json.dumps(v) for k, v in metadata.items()})
        if fox is not None:  # what the Foxglove channels could take from the metadata, and what not
            self._w.add_metadata(METADATA_NAME, fox.model.summary())
        self._f.flush()  # an MCAP file from the start: a kill now leaves the header and the node specs
        self._fox = fox
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._fill = 0  # about how many bytes the chunk in progress holds (the writer's own count is private)
        self._q: queue.Queue = queue.Queue(maxsize=2000)
        self.count = 0  # messages recorded (raw)
        self.derived = 0  # messages written on the Foxglove and JSON channels
        self.derive_errors = 0  # messages whose Foxglove / JSON messages could not be made (raw only)
        self.dropped = 0
        self._thread = threading.Thread(target=self._write_loop, daemon=True, name="mcap-writer")
        self._thread.start()
        self._sub = session.declare_subscriber(f"servocell/{cell}/**", self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            self._q.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        except queue.Full:
            self.dropped += 1

    def _channel(self, topic: str, encoding: str, schema=None) -> int:
        """The channel of ``topic`` with that message encoding (``schema``: a foxglove_channels.SchemaRef,
        registered once by name), registered on first use."""
        cid = self._channels.get((topic, encoding))
        if cid is None:
            sid = 0
            if schema is not None:
                sid = self._schemas.get(schema.name)
                if sid is None:
                    sid = self._w.register_schema(schema.name, schema.encoding, schema.data)
                    self._schemas[schema.name] = sid
                    self._fill += 32 + len(schema.name) + len(schema.data)
            cid = self._channels[(topic, encoding)] = self._w.register_channel(topic, encoding, sid)
            self._fill += 32 + len(topic) + len(encoding)
        return cid

    def _add(self, cid: int, t: int, data: bytes) -> None:
        self._w.add_message(cid, t, data, t)
        self._fill += _MESSAGE_RECORD + len(data)
        if self._fill > self.CHUNK_BYTES:  # the writer closed the chunk (it does past CHUNK_BYTES)
            self._fill = 0

    def _flush(self) -> None:
        self._w.flush()
        self._fill = 0

    def _write_loop(self) -> None:
        pending_since = None  # monotonic time of the oldest message not yet in the file
        while True:
            timeout = None if pending_since is None else max(0.0, pending_since + self.FLUSH_PERIOD_S - time.monotonic())
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                item = ()
            if pending_since is not None and time.monotonic() - pending_since >= self.FLUSH_PERIOD_S:
                self._flush()  # the chunk in progress to the file, whole (not fsync'd: a kill cannot undo it)
                pending_since = None
            if item is None:
                return
            if not item:
                continue
            key, data, t = item
            m = None
            if self._fox is not None:
                with contextlib.suppress(msg.MessageError):  # malformed: recorded raw only, as it came
                    m = msg.decode(data)
            if (m is not None and m.header.type is msg.MsgType.FRAME and self._fill
                    and self._fill + _MESSAGE_RECORD + len(data) > self.CHUNK_BYTES):
                # the raw frame would close the chunk: close it now, so that the frame and its RawImage
                # copy share one (zstd then stores the copy as a back-reference, almost for free)
                self._flush()
                pending_since = None
            if pending_since is None:
                pending_since = time.monotonic()
            self._add(self._channel(key, RAW_ENCODING), t, data)
            self.count += 1
            if m is None:
                continue
            try:
                derived = self._fox.derive(key, m)
            except Exception as exc:  # noqa: BLE001 - the raw recording goes on whatever a viewer's channel does
                self.derive_errors += 1
                if self.derive_errors <= 5:
                    log.warning("recording %s: no Foxglove messages for a %s on %s: %s: %s", self.path,
                                m.header.type.name, key, type(exc).__name__, exc)
                continue
            for topic, schema, payload in derived:
                self._add(self._channel(topic, schema.message_encoding, schema), t, payload)
                self.derived += 1

    def close(self) -> None:
        """Stop recording and finish the file (summary, footer), fsync'd. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._sub.undeclare()
        except Exception:  # noqa: BLE001
            pass
        self._q.put(None)
        self._thread.join(10.0)
        if self._thread.is_alive():  # the writer is stuck: do not write the end under it
            raise RuntimeError(f"{self.path}: the MCAP writer thread did not finish within 10 s; the file has "
                               f"no summary (servocell recording repair {self.path})")
        try:
            self._w.finish()
            self._f.flush()
            os.fsync(self._f.fileno())
        finally:
            self._f.close()


def read_recording(path: str):
    """(metadata dict, list of (topic, log_time_ns, data)) of the raw servocell channels.

    A file whose writer was killed (no summary, no footer) is read up to its last complete record
    (cell/runtime/recording_file.py), with a warning that says so: the messages and the time span
    recovered, and what was lost."""
    meta, msgs, _info = _read_recording(path)
    return meta, msgs


def _read_recording(path: str):
    """read_recording, and the file's RecordingFile (what it holds, whole or truncated)."""
    from mcap.records import Channel, Message, Metadata

    from servocell.cell.runtime.recording_file import read_records

    info, records = read_records(path)  # NotMcapError / RecordingError: not an MCAP file at all
    meta, msgs = {}, []
    topics: dict[int, str] = {}
    for rec in records:  # every complete record, whether the file has its summary or not
        if isinstance(rec, Message):
            if rec.channel_id in topics:
                msgs.append((topics[rec.channel_id], rec.log_time, rec.data))
        elif isinstance(rec, Channel):
            if rec.message_encoding == RAW_ENCODING:
                topics[rec.id] = rec.topic
        elif isinstance(rec, Metadata) and rec.name == "servocell.nodes":
            try:
                meta = {k: json.loads(v) for k, v in rec.metadata.items()}
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}: the 'servocell.nodes' metadata is not JSON: {exc}") from None
    msgs.sort(key=lambda m: m[1])  # log time order, as mcap's make_reader gives them (stable: file order on ties)
    if info.truncated or info.skipped_chunks:
        log.warning("%s (%d of the messages on servocell.v1 channels; `servocell recording repair %s` writes "
                    "a complete copy)", info.describe(), len(msgs), path)
    return meta, msgs, info


FRAME_WAIT_S = 1.0  # frame by frame: the longest wait for a frame's twist
OFFLINE_AGE_S = 1e6  # frame by frame: the staleness limits, switched off
OP_SETTLE_S = 0.05  # frame by frame: an operator command is applied before the next frame goes out


def replay(path: str, speed: float = 0.0, base_port: int = 19400, progress=None) -> dict:
    """Play the recorded frames into a fresh tracker + servo core (+ a NullArm arm node): frame by
    frame (speed 0: each frame waits for its twist) or at ``speed`` x the recorded pace."""
    if not (np.isfinite(speed) and speed >= 0.0):
        raise ValueError(f"replay speed must be 0 (frame by frame) or a positive factor, got {speed}")

    meta, msgs, rec_info = _read_recording(path)  # a truncated file: what it holds, with a warning
    specs = meta.get("specs")
    if not specs:
        raise ValueError(f"{path}: no 'servocell.nodes' metadata (record with `servocell run --record`)")
    cell_name = meta.get("cell", "sim")
    src = Keys(cell_name)
    frames = [(t, d) for k, t, d in msgs if k.endswith("/frame")]
    rec_twists = [msg.decode(d).body for k, t, d in msgs if k == src.arm_cmd and _ok(d)]
    if not frames:
        raise ValueError(f"{path}: no frames recorded")
    cell = "replay"
    keys = Keys(cell)
    try:
        node_specs = [spec_from_dict(s) for s in specs if s.get("kind") in ("tracker", "servo")]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: the recorded node specs: {exc}") from None
    cam = next(s for s in node_specs if s.kind == "tracker").camera
    # what the recorded tracker processed (newest-wins drops frames on a busy machine): frame by
    # frame, the replayed tracker gets those frames only, so it goes through the same states
    tracked = set()
    for k, _t, d in msgs:
        if k in (src.features(cam), src.lines(cam)):
            with contextlib.suppress(msg.MessageError):
                tracked.add(msg.decode(d).body.frame_seq)
    servoed = {t.frame_seq for t in rec_twists}
    stepped = {t.frame_seq for t in rec_twists if _law_stepped(t)}
    n_recorded_frames = len(frames)
    offline = speed == 0
    if offline and tracked:
        frames = [(t, d) for t, d in frames if msg.decode_header(d).seq in tracked]
    # the operator's commands: on `operator`, or under it (one key per identity on an authenticated bus)
    ops = [(t, d) for k, t, d in msgs if is_operator_key(cell_name, k) and _ok(d, msg.MsgType.OPERATOR)]
    timeline = sorted([(t, False, d) for t, d in frames] + [(t, True, d) for t, d in ops], key=lambda e: (e[0], e[1]))
    nodes_specs = list(node_specs)
    if offline:  # the frames keep their recorded capture times: their age means nothing here
        nodes_specs = [dataclasses.replace(sp, max_feature_age_s=OFFLINE_AGE_S, law_frames=frozenset(stepped))
                       if sp.kind == "servo" else sp for sp in nodes_specs]
    nodes_specs.append(ArmNodeSpec({"arm": "null"}, rate_hz=125.0, max_data_age_s=OFFLINE_AGE_S if offline else 0.2,
                                   twist_timeout_s=OFFLINE_AGE_S if offline else 0.2))
    n = len(nodes_specs) + 1
    bus = BusConfig(cell=cell, base_port=base_port).with_free_ports(n)
    nodes = [InProcessNode(s, bus.for_node(i + 1, n)) for i, s in enumerate(nodes_specs)]
    twists = []
    answered = threading.Condition()
    waited_out = 0

    def on_twist(smp) -> None:
        body = msg.decode(smp.payload.to_bytes()).body
        with answered:
            twists.append(body)
            answered.notify_all()

    try:
        with open_session(bus.for_node(0, n)) as s:
            s.declare_subscriber(keys.arm_cmd, on_twist)
            fpub = frame_publisher(s, keys.frame(cam))
            op = command_publisher(s, keys.operator_of("runtime"), realtime=True)
            for nd in nodes:
                nd.start()
            for nd in nodes:
                nd.ready.wait(10.0)
            time.sleep(0.5)
            t_rec0, t0 = timeline[0][0], time.monotonic_ns()
            # frame by frame, the recorded stamps moved so that the newest is now: none is in the
            # future (the nodes refuse those), the differences between them are the recorded ones
            stamp_shift = t0 - max(msg.decode_header(d).stamp_ns for _t, _o, d in timeline)
            if not ops:  # recorded without the operator's commands: arm at once
                put(op, msg.encode_operator(1, time.monotonic_ns(), msg.OperatorCommand.ARM, "replay"))
                time.sleep(0.2)
            last_op, i = None, 0
            for t, is_op, d in timeline:
                if speed > 0:
                    delay = (t0 + int((t - t_rec0) / speed) - time.monotonic_ns()) * 1e-9
                    if delay > 0:
                        time.sleep(delay)
                hdr = msg.decode_header(d)
                # frame by frame: the recorded capture times (the laws' clock: the same twists);
                # paced: shifted to now, so the staleness rules hold as in the cell
                stamp = hdr.stamp_ns + stamp_shift if offline else time.monotonic_ns()
                b = bytearray(d)
                b[_STAMP_OFFSET:_STAMP_OFFSET + 8] = int(stamp).to_bytes(8, "little", signed=True)
                if is_op:  # the operator's ARM / PAUSE / STOP where they came in the run
                    put(op, bytes(b))
                    cmd = msg.decode(d).body.command
                    if offline and cmd != last_op:
                        time.sleep(OP_SETTLE_S)  # applied by the nodes before the next frame
                    last_op = cmd
                    continue
                with answered:
                    n_before = len(twists)
                put(fpub, bytes(b))
                if offline:  # wait for the twist computed from this frame (or from a later one)
                    seq = hdr.seq
                    with answered:
                        if not answered.wait_for(lambda: any(tw.frame_seq >= seq for tw in twists[n_before:]),
                                                 FRAME_WAIT_S):
                            waited_out += 1
                if progress is not None and i % 60 == 0:
                    progress(f"replayed {i}/{len(frames)} frames, {len(twists)} twists")
                i += 1
            time.sleep(0.3)
            put(op, msg.encode_operator(2, time.monotonic_ns(), msg.OperatorCommand.STOP, "replay done"))
    finally:
        for nd in nodes:
            nd.stop()
    # align on the frame each twist was computed from (the frames keep their sequence numbers)
    rec = {t.frame_seq: t.twist for t in rec_twists if t.status is msg.TwistStatus.RUNNING and t.frame_seq}
    rep = {t.frame_seq: t.twist for t in twists if t.status is msg.TwistStatus.RUNNING and t.frame_seq}
    common = sorted(set(rec) & set(rep))
    diff = np.array([np.abs(rec[k] - rep[k]) for k in common]).reshape(-1, 6)
    return {"recording": {"complete": rec_info.complete, "messages": rec_info.messages, "span_s": rec_info.span_s,
                          "truncated": rec_info.describe() if rec_info.truncated else None},
            "frames": n_recorded_frames, "frames_replayed": len(frames),
            # the recorded servo core skipped these (newest-wins): the replayed one does not, so the
            # twists after one of them may differ by the law's memory of the previous frame
            "tracked_not_servoed": len(tracked - servoed) if tracked else None,
            "recorded_twists": len(rec_twists), "replayed_twists": len(twists),
            "running_twists": {"recorded": len(rec), "replayed": len(rep), "same_frame": len(common)},
            "mean_abs_difference": diff.mean(0).tolist() if len(diff) else None,
            "median_abs_difference": np.median(diff, 0).tolist() if len(diff) else None,
            "final_status": twists[-1].status.name if twists else None,
            "frames_without_twist": waited_out if offline else None}


def _law_stepped(t) -> bool:
    """Did the recorded servo core step its law on this twist's frame? (servocell.cell.runtime.nodes.servo:
    running, converged, or stopped by the law itself; not a stale, late or pre-ARM frame.)"""
    return bool(t.frame_seq) and (t.status in (msg.TwistStatus.RUNNING, msg.TwistStatus.CONVERGED)
                                  or t.reason.startswith("law stopped"))


def _ok(d: bytes, mtype: msg.MsgType = msg.MsgType.TWIST) -> bool:
    try:
        msg.decode(d, mtype)
        return True
    except msg.MessageError:
        return False
