"""MCAP files as a recorder leaves them, whole or cut short: inspect, read what is complete, repair.

A recorder that is killed (SIGKILL, a power cut, the OOM killer) never writes the end of its MCAP
file: no data-end record, no summary, no footer. The standard reader (``mcap.reader.make_reader``)
starts from the footer, so it refuses such a file (``RecordLengthLimitExceeded``: it takes the last
bytes of some chunk for a footer), although every chunk the writer finished is on the disk whole.
This module walks the file from the start instead, record by record, and stops at the first record
the file does not hold whole (or a zero byte where a record should start):

    info = inspect_recording(path)            # complete or not, messages, channels, span, what is lost
    info, records = read_records(path)        # the schemas, channels, metadata, attachments and
                                              # messages of every complete record, in file order
    repair_recording(path, out)               # a complete MCAP of those (temp file + rename)

A record cut by the end of the file is dropped whole, and said: its offset, its size, and for a chunk
the log times of the messages it held. A chunk whose data does not decompress or fails its CRC is
skipped (and said); the records after it are still read. What the writer still held in memory when
it was killed (for servocell's recorder: at most one chunk period, ``Recorder.FLUSH_PERIOD_S``) is not
in the file at all; nothing can tell how much that was.

Only the mcap package and the standard library: the ``servocell recording`` commands need neither
Zenoh nor the cell.
"""

from __future__ import annotations

import dataclasses
import datetime
import io
import os
import struct
from collections.abc import Iterator
from pathlib import Path

from servocell.drivers.files import replacing

MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_ATTACHMENT, _OP_METADATA, _OP_DATA_END = 0x09, 0x0C, 0x0F
_FOOTER_RECORD = 1 + 8 + 20  # opcode, length, summary start, summary offset start, summary crc


class RecordingError(ValueError):
    """The file cannot be read as an MCAP recording at all (the message names the file and why)."""


class NotMcapError(RecordingError):
    """The file does not start with the MCAP magic (empty, another format, or overwritten)."""


@dataclasses.dataclass
class RecordingFile:
    """What a walk through an MCAP file found: whole or cut short, and what it holds."""

    path: str
    size: int  # bytes
    complete: bool = False  # data section, summary and footer present: make_reader opens it
    data_end: int = 0  # the readable records end here (offset in bytes)
    stop_reason: str = ""  # why the walk stopped before the end of the data section ("" if it did not)
    lost_chunk_log_times: tuple[int, int] | None = None  # the cut chunk's message log times, if readable
    skipped_chunks: list[str] = dataclasses.field(default_factory=list)  # chunks that did not decode
    library: str = ""  # the writer's library string (Header record)
    profile: str = ""
    chunks: int = 0
    messages: int = 0
    schemas: int = 0
    channels: int = 0
    metadata: int = 0
    attachments: int = 0
    orphan_messages: int = 0  # messages of a channel the file does not define (dropped)
    first_log_time: int | None = None  # ns, the writer's clock (servocell: time.time_ns())
    last_log_time: int | None = None

    @property
    def truncated(self) -> bool:
        return not self.complete

    @property
    def discarded_bytes(self) -> int:
        return self.size - self.data_end

    @property
    def span_s(self) -> float:
        if self.first_log_time is None or self.last_log_time is None:
            return 0.0
        return (self.last_log_time - self.first_log_time) * 1e-9

    def describe(self) -> str:
        """One paragraph for a person: complete or cut short, what was recovered, what was lost."""
        held = (f"{self.messages} messages on {self.channels} channels, {self.span_s:.2f} s"
                + (f" ({_clock(self.first_log_time)} .. {_clock(self.last_log_time)})"
                   if self.first_log_time is not None else ""))
        if self.complete:
            text = f"{self.path}: complete MCAP (summary and footer present): {held}"
        else:
            text = (f"{self.path}: TRUNCATED MCAP (no summary or footer: the writer did not finish, killed?): "
                    f"recovered {held} from {self.chunks} complete chunks; {self.stop_reason}")
            if self.lost_chunk_log_times is not None:
                t0, t1 = self.lost_chunk_log_times
                after = f", up to {(t1 - self.last_log_time) * 1e-9:.2f} s after the last recovered one" \
                    if self.last_log_time is not None else ""
                text += f"; that chunk held messages logged from {_clock(t0)} to {_clock(t1)}{after}"
            if self.data_end < self.size:
                text += f"; {self.discarded_bytes} of the file's {self.size} bytes discarded"
            text += "; what the writer still held in memory is not in the file"
        if self.skipped_chunks:
            text += f"; {len(self.skipped_chunks)} chunks skipped: " + "; ".join(self.skipped_chunks)
        if self.orphan_messages:
            text += f"; {self.orphan_messages} messages of undefined channels dropped"
        return text

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.update(truncated=self.truncated, discarded_bytes=self.discarded_bytes, span_s=self.span_s)
        return d


def _clock(ns: int | None) -> str:
    if ns is None:
        return "?"
    if ns > 10**18:  # an epoch time (after 2001): the wall clock, UTC
        t = datetime.datetime.fromtimestamp(ns / 1e9, tz=datetime.timezone.utc)
        return t.strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"
    return f"{ns * 1e-9:.3f} s"


def inspect_recording(path: str | os.PathLike) -> RecordingFile:
    """Walk the whole file (every chunk decompressed) and say what it holds."""
    info, records = read_records(path)
    for _ in records:
        pass
    return info


def read_records(path: str | os.PathLike) -> tuple[RecordingFile, Iterator]:
    """``(info, records)``: the Header, Schema, Channel, Metadata, Attachment and Message records
    (``mcap.records`` objects) of every complete record of the data section, in file order; the
    counts of ``info`` are final once ``records`` is exhausted. Raises :class:`NotMcapError` /
    :class:`RecordingError` for a file that is not an MCAP file."""
    path = str(path)
    try:
        size = os.path.getsize(path)
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    info = RecordingFile(path=path, size=size)
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC:
        what = "it is empty" if not head else f"it starts with {head!r}, an MCAP file with {MAGIC!r}"
        raise NotMcapError(f"{path}: not an MCAP file ({what})")
    return info, _records(path, info, has_footer(path))


def has_footer(path: str | os.PathLike) -> bool:
    """Does the file end with an MCAP footer record and the closing magic (a writer that finished)?
    Reads the last 37 bytes only."""
    try:
        with open(path, "rb") as f:
            size = f.seek(0, io.SEEK_END)
            if size < 2 * len(MAGIC) + _FOOTER_RECORD:
                return False
            f.seek(size - len(MAGIC) - _FOOTER_RECORD)
            tail = f.read()
    except OSError:
        return False
    return tail[-len(MAGIC):] == MAGIC and tail[0] == _OP_FOOTER \
        and struct.unpack_from("<Q", tail, 1)[0] == _FOOTER_RECORD - 9


def _records(path: str, info: RecordingFile, footer_ok: bool) -> Iterator:
    from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
    from mcap.data_stream import ReadDataStream
    from mcap.stream_reader import breakup_chunk

    readers = {_OP_HEADER: Header.read, _OP_SCHEMA: Schema.read, _OP_CHANNEL: Channel.read,
               _OP_METADATA: Metadata.read, _OP_ATTACHMENT: Attachment.read}
    channels: set[int] = set()
    schemas: set[int] = set()

    def counted(rec):
        if isinstance(rec, Message):
            if rec.channel_id not in channels:
                info.orphan_messages += 1
                return None
            info.messages += 1
            t = rec.log_time
            info.first_log_time = t if info.first_log_time is None else min(info.first_log_time, t)
            info.last_log_time = t if info.last_log_time is None else max(info.last_log_time, t)
        elif isinstance(rec, Channel):
            if rec.id in channels:
                return None  # a repeat (e.g. in a later chunk): the first one stands
            channels.add(rec.id)
            info.channels += 1
        elif isinstance(rec, Schema):
            if rec.id in schemas:
                return None
            schemas.add(rec.id)
            info.schemas += 1
        return rec

    off = len(MAGIC)
    info.data_end = off
    with open(path, "rb") as f:
        f.seek(off)
        while True:
            hdr = f.read(9)
            if not hdr:
                info.stop_reason = f"the file ends after the record ending at byte {off}, without a data end"
                break
            if len(hdr) < 9:
                info.stop_reason = f"the file ends inside a record header at byte {off}"
                break
            opcode, length = struct.unpack("<BQ", hdr)
            if opcode == 0:
                info.stop_reason = f"a zero byte where a record should start (byte {off}): not MCAP records from there"
                break
            left = info.size - off - 9
            if length > left:
                name = _OPCODE_NAMES.get(opcode, f"opcode 0x{opcode:02x}")
                info.stop_reason = (f"the file ends inside a {name} record at byte {off} "
                                    f"({left} of its {length} bytes are there)")
                if opcode == _OP_CHUNK and left >= 16:
                    info.lost_chunk_log_times = struct.unpack("<QQ", f.read(16))
                break
            body = f.read(length) if opcode in (_OP_CHUNK, _OP_MESSAGE, *readers) else None
            if body is None:
                f.seek(length, io.SEEK_CUR)  # an index, statistics ...: rebuilt by a writer
            off += 9 + length
            if opcode == _OP_DATA_END:
                info.data_end = off
                info.complete = footer_ok
                if not footer_ok:
                    info.stop_reason = "the data section is whole; the summary or footer after it is missing"
                break
            if opcode == _OP_FOOTER:  # a footer without a data end: every record before it is read
                info.data_end = off
                info.complete = footer_ok
                break
            try:
                if opcode == _OP_CHUNK:
                    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
                    inner = breakup_chunk(chunk, validate_crc=True)
                elif opcode == _OP_MESSAGE:
                    inner = [Message.read(ReadDataStream(io.BytesIO(body)), length)]
                elif body is not None:
                    inner = [readers[opcode](ReadDataStream(io.BytesIO(body)))]
                else:
                    inner = []
            except Exception as exc:  # noqa: BLE001 - a bad chunk (bad compression, CRC, a short field): skipped, said
                if opcode != _OP_CHUNK:
                    info.data_end = off - 9 - length
                    info.stop_reason = (f"the {_OPCODE_NAMES.get(opcode, hex(opcode))} record at byte {info.data_end} "
                                        f"does not decode ({type(exc).__name__}: {exc})")
                    break
                times = struct.unpack_from("<QQ", body) if len(body) >= 16 else None
                info.skipped_chunks.append(f"the chunk at byte {off - 9 - length} ({type(exc).__name__}: {exc}"
                                           + (f"; messages {_clock(times[0])} .. {_clock(times[1])})" if times else ")"))
                info.data_end = off
                continue
            info.data_end = off
            if opcode == _OP_CHUNK:
                info.chunks += 1
            for rec in inner:
                if isinstance(rec, Header):
                    info.library, info.profile = rec.library, rec.profile
                elif isinstance(rec, Metadata):
                    info.metadata += 1
                elif isinstance(rec, Attachment):
                    info.attachments += 1
                rec = counted(rec)
                if rec is not None:
                    yield rec


_OPCODE_NAMES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message", 0x06: "Chunk",
                 0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment", 0x0A: "AttachmentIndex",
                 0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex", 0x0E: "SummaryOffset",
                 0x0F: "DataEnd"}


def repaired_name(path: str | os.PathLike) -> Path:
    """``run.mcap`` -> ``run.repaired.mcap`` (next to it)."""
    p = Path(path)
    return p.with_name(f"{p.stem}.repaired{p.suffix or '.mcap'}")


def repair_recording(src: str | os.PathLike, dst: str | os.PathLike | None = None, *,
                     in_place: bool = False) -> RecordingFile:
    """Rewrite ``src`` as a complete MCAP file ``dst`` (default ``<src stem>.repaired.mcap``): its
    header, schemas, channels, metadata, attachments and every message of its complete records, with
    a summary. Written to a temporary file next to ``dst``, checked with the standard reader, then
    renamed over it; ``dst`` may be ``src`` only with ``in_place=True``. Returns what ``src`` held."""
    from mcap.reader import make_reader
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.writer import Writer

    src = Path(src)
    dst = Path(dst) if dst is not None else (src if in_place else repaired_name(src))
    info, records = read_records(src)  # not readable, not MCAP: said before anything else
    same = dst.exists() and os.path.samefile(src, dst)
    if same and not in_place:
        raise RecordingError(f"{dst} is the recording being repaired: choose another output, or --in-place "
                             f"to replace it")
    if in_place and not same:
        raise RecordingError(f"in place: the output {dst} must be the recording {src} itself (or leave it out)")
    if dst.exists() and dst.is_dir():
        raise RecordingError(f"{dst} is a directory, not a file to write")
    with replacing(dst) as tmp:
        with open(tmp, "wb") as out:
            w = None
            schema_ids: dict[int, int] = {0: 0}
            channel_ids: dict[int, int] = {}
            written = 0
            for rec in records:
                if w is None:
                    w = Writer(out)
                    hdr = rec if isinstance(rec, Header) else Header(profile="", library="")
                    w.start(profile=hdr.profile, library=hdr.library or "servocell (repaired)")
                    if isinstance(rec, Header):
                        continue
                if isinstance(rec, Schema):
                    schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.schema_id not in schema_ids:
                        raise RecordingError(f"{src}: channel {rec.topic!r} names schema {rec.schema_id}, "
                                             f"which the file does not define")
                    channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                             schema_ids[rec.schema_id], dict(rec.metadata))
                elif isinstance(rec, Message):
                    w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time,
                                  rec.sequence)
                    written += 1
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Attachment):
                    w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            if w is None:  # nothing but the magic: still a valid (empty) recording
                w = Writer(out)
                w.start(profile="", library="servocell (repaired)")
            w.finish()
        with open(tmp, "rb") as f:  # what the standard reader sees, before it replaces anything
            summary = make_reader(f).get_summary()
        got = summary.statistics.message_count if summary is not None and summary.statistics else None
        if got != written:
            raise RecordingError(f"{dst}: the standard reader finds {got} messages in the rewritten file, "
                                 f"{written} were written: not replaced")
    return info
