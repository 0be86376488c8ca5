"""The cell's wire format: one compact, versioned binary encoding for every message.

Every message = a 24-byte header + a body (little-endian)::

    header  <2sBBIQq   magic b"SC", version (1), type, body length (bytes), sequence number (u64),
                       capture time (i64, monotonic ns of the source's capture: the camera frame a
                       feature / twist was computed from; the state's measurement time)

    FRAME       1  <HHBxxxQ  width, height, encoding (0 mono8, 1 bgr8), frame_id; then the raw image
                   bytes, row-major (h*w or h*w*3)
    FEATURES    2  <HBxQ     n points, status (FeatureStatus: 0 tracking, 1 not initialised), frame seq; then n x 2
                   float64 pixels, NaN rows for marks not seen this frame
    TWIST       3  <6dBxxxdQ camera twist (v, w) in the camera frame (m/s, rad/s), law status
                   (0 running, 1 converged, 2 stopped), error norm (px, NaN if none), frame seq;
                   then a UTF-8 reason (the rest of the body, <= 200 bytes). Decoding refuses a
                   non-finite twist.
    ARM_STATE   4  <12d6dB   T_base_tcp (first three rows, row-major), TCP twist (base frame),
                   status (drivers.interfaces.ArmStatus order); then a UTF-8 reason
    LASER_CMD   5  <B        0 off, 1 on
    LASER_STATE 6  <B        drivers.interfaces.LaserStatus order; then a UTF-8 reason
    HEALTH      7  JSON (UTF-8 object): node, state, counters, rates, reasons
    OPERATOR    8  <B        0 arm, 1 pause, 2 resume, 3 stop; then a UTF-8 reason
    LINES       9  <BBxxxxxxQ status (LineStatus: 0 tracking, 1 not initialised, 2 lost), flags (bit 0: laser spot
                   found), frame seq; then 19 float64: junction (2 px), far ends (3 x 2 px), image
                   lines (3 x (a, b, c), a^2 + b^2 = 1, pixels), laser spot s (px along the epipolar
                   line), spot confidence (0-1); then a UTF-8 reason (why not tracking)

:func:`decode` raises :class:`MessageError` (a ValueError) naming what is wrong: bad magic, wrong
version, unknown type, wrong length, bad fields. Nodes catch it, count it and log it.
"""

from __future__ import annotations

import enum
import json
import struct
from dataclasses import dataclass, field

import numpy as np

MAGIC = b"SC"
VERSION = 1
HEADER = struct.Struct("<2sBBIQq")
HEADER_SIZE = HEADER.size  # 24
MAX_REASON = 200


class MessageError(ValueError):
    """A message that cannot be decoded: the text says why."""


class MsgType(enum.IntEnum):
    FRAME = 1
    FEATURES = 2
    TWIST = 3
    ARM_STATE = 4
    LASER_CMD = 5
    LASER_STATE = 6
    HEALTH = 7
    OPERATOR = 8
    LINES = 9


class TwistStatus(enum.IntEnum):
    RUNNING = 0
    CONVERGED = 1
    STOPPED = 2


class FeatureStatus(enum.IntEnum):
    """A FEATURES message's status byte (the values are the wire's: never renumber)."""

    TRACKING = 0
    NOT_INITIALISED = 1


class LineStatus(enum.IntEnum):
    """A LINES message's status byte (the values are the wire's: never renumber)."""

    TRACKING = 0
    NOT_INITIALISED = 1
    LOST = 2


class OperatorCommand(enum.IntEnum):
    ARM = 0
    PAUSE = 1
    RESUME = 2
    STOP = 3


ARM_STATUSES = ["ready", "disabled", "stale", "protective_stop", "emergency_stop", "program_not_running",
                "disconnected"]
LASER_STATUSES = ["on", "off", "unknown", "gone"]
ENCODINGS = {"mono8": (0, 1), "bgr8": (1, 3)}
_ENC_BY_CODE = {0: ("mono8", 1), 1: ("bgr8", 3)}

_FRAME = struct.Struct("<HHBxxxQ")
_FEAT = struct.Struct("<HBxQ")
_TWIST = struct.Struct("<6dBxxxdQ")
_ARM = struct.Struct("<12d6dB")
_B = struct.Struct("<B")
_LINES = struct.Struct("<BBxxxxxxQ19d")


@dataclass
class Header:
    type: MsgType
    seq: int
    stamp_ns: int


@dataclass
class FrameMsg:
    image: np.ndarray
    frame_id: int
    encoding: str = "mono8"


@dataclass
class FeaturesMsg:
    points: np.ndarray  # (n, 2) px, NaN rows unseen
    frame_seq: int = 0
    status: FeatureStatus = FeatureStatus.TRACKING


@dataclass
class TwistMsg:
    twist: np.ndarray  # (6,)
    status: TwistStatus = TwistStatus.RUNNING
    error_norm: float = float("nan")
    frame_seq: int = 0
    reason: str = ""


@dataclass
class ArmStateMsg:
    T_base_tcp: np.ndarray
    tcp_twist: np.ndarray
    status: str = "ready"
    reason: str = ""


@dataclass
class LaserCmdMsg:
    on: bool


@dataclass
class LaserStateMsg:
    status: str
    reason: str = ""


@dataclass
class HealthMsg:
    info: dict = field(default_factory=dict)


@dataclass
class OperatorMsg:
    command: OperatorCommand
    reason: str = ""


@dataclass
class LinesMsg:
    """A trihedron's image (tracking/lines.py) and the laser spot (tracking/laser_spot.py)."""

    junction: np.ndarray  # (2,) px
    ends: np.ndarray  # (3, 2) px
    lines: np.ndarray  # (3, 3) (a, b, c) px
    laser_s: float | None = None  # None: no spot
    laser_confidence: float = 0.0
    status: LineStatus = LineStatus.TRACKING
    frame_seq: int = 0
    reason: str = ""


@dataclass
class Message:
    header: Header
    body: object


def _reason(text: str) -> bytes:
    return text.encode("utf-8", "replace")[:MAX_REASON]


def _pack(mtype: MsgType, seq: int, stamp_ns: int, body: bytes) -> bytes:
    return HEADER.pack(MAGIC, VERSION, int(mtype), len(body), int(seq) & 0xFFFFFFFFFFFFFFFF, int(stamp_ns)) + body


def encode_frame(seq: int, stamp_ns: int, image: np.ndarray, frame_id: int, encoding: str = "mono8") -> bytes:
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r}")
    code, ch = ENCODINGS[encoding]
    img = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = img.shape[:2]
    if img.size != h * w * ch:
        raise ValueError(f"image shape {img.shape} does not match {encoding}")
    return _pack(MsgType.FRAME, seq, stamp_ns, _FRAME.pack(w, h, code, int(frame_id)) + img.tobytes())


def encode_features(seq: int, stamp_ns: int, points: np.ndarray, frame_seq: int = 0,
                    status: FeatureStatus = FeatureStatus.TRACKING) -> bytes:
    p = np.ascontiguousarray(points, dtype="<f8").reshape(-1, 2)
    return _pack(MsgType.FEATURES, seq, stamp_ns, _FEAT.pack(len(p), int(FeatureStatus(status)), int(frame_seq))
                 + p.tobytes())


def encode_twist(seq: int, stamp_ns: int, twist, status: TwistStatus = TwistStatus.RUNNING,
                 error_norm: float = float("nan"), frame_seq: int = 0, reason: str = "") -> bytes:
    tw = np.asarray(twist, dtype=float).reshape(6)
    if not np.all(np.isfinite(tw)):
        raise ValueError(f"refusing to encode a non-finite twist {tw}")
    return _pack(MsgType.TWIST, seq, stamp_ns,
                 _TWIST.pack(*tw, int(status), float(error_norm), int(frame_seq)) + _reason(reason))


def encode_arm_state(seq: int, stamp_ns: int, T_base_tcp, tcp_twist, status: str = "ready", reason: str = "") -> bytes:
    T = np.asarray(T_base_tcp, dtype=float)[:3, :4].reshape(12)
    return _pack(MsgType.ARM_STATE, seq, stamp_ns,
                 _ARM.pack(*T, *np.asarray(tcp_twist, float).reshape(6), ARM_STATUSES.index(str(status)))
                 + _reason(reason))


def encode_laser_cmd(seq: int, stamp_ns: int, on: bool) -> bytes:
    return _pack(MsgType.LASER_CMD, seq, stamp_ns, _B.pack(1 if on else 0))


def encode_laser_state(seq: int, stamp_ns: int, status: str, reason: str = "") -> bytes:
    return _pack(MsgType.LASER_STATE, seq, stamp_ns, _B.pack(LASER_STATUSES.index(str(status))) + _reason(reason))


def encode_health(seq: int, stamp_ns: int, info: dict) -> bytes:
    return _pack(MsgType.HEALTH, seq, stamp_ns, json.dumps(info, default=_json_default, allow_nan=True).encode())


def encode_operator(seq: int, stamp_ns: int, command: OperatorCommand, reason: str = "") -> bytes:
    return _pack(MsgType.OPERATOR, seq, stamp_ns, _B.pack(int(command)) + _reason(reason))


def encode_lines(seq: int, stamp_ns: int, junction, ends, lines, laser_s: float | None = None,
                 laser_confidence: float = 0.0, status: LineStatus = LineStatus.TRACKING, frame_seq: int = 0,
                 reason: str = "") -> bytes:
    status = LineStatus(status)
    vals = np.concatenate([np.asarray(junction, float).reshape(2), np.asarray(ends, float).reshape(6),
                           np.asarray(lines, float).reshape(9)])
    found = laser_s is not None and np.isfinite(laser_s)
    if status is LineStatus.TRACKING and not np.all(np.isfinite(vals)):
        raise ValueError("refusing to encode a tracking LINES message with non-finite geometry")
    return _pack(MsgType.LINES, seq, stamp_ns,
                 _LINES.pack(int(status), 1 if found else 0, int(frame_seq), *vals,
                             float(laser_s) if found else float("nan"), float(laser_confidence)) + _reason(reason))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, enum.Enum):
        return o.value
    return str(o)


def _text(b: bytes) -> str:
    try:
        return b.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MessageError(f"reason is not UTF-8: {exc}") from None


def decode_header(data: bytes) -> Header:
    if len(data) < HEADER_SIZE:
        raise MessageError(f"too short: {len(data)} bytes, the header alone is {HEADER_SIZE}")
    magic, version, mtype, length, seq, stamp = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise MessageError(f"bad magic {magic!r} (expected {MAGIC!r})")
    if version != VERSION:
        raise MessageError(f"unsupported version {version} (this node speaks {VERSION})")
    try:
        t = MsgType(mtype)
    except ValueError:
        raise MessageError(f"unknown message type {mtype}") from None
    if length != len(data) - HEADER_SIZE:
        raise MessageError(f"body length {len(data) - HEADER_SIZE} bytes, header says {length}")
    return Header(t, seq, stamp)


def decode(data: bytes | bytearray | memoryview, expect: MsgType | None = None) -> Message:
    """Decode one message; raises MessageError on anything malformed (never another exception)."""
    data = bytes(data)
    h = decode_header(data)
    if expect is not None and h.type != expect:
        raise MessageError(f"expected a {expect.name} message, got {h.type.name}")
    body = memoryview(data)[HEADER_SIZE:]
    try:
        return Message(h, _DECODERS[h.type](body))
    except MessageError:
        raise
    except (struct.error, ValueError, IndexError, KeyError, TypeError) as exc:
        raise MessageError(f"malformed {h.type.name} body: {exc}") from None


def _need(body, n: int, what: str) -> None:
    if len(body) < n:
        raise MessageError(f"{what} body too short: {len(body)} bytes, need {n}")


def _d_frame(body) -> FrameMsg:
    _need(body, _FRAME.size, "FRAME")
    w, h, code, fid = _FRAME.unpack_from(body)
    if code not in _ENC_BY_CODE:
        raise MessageError(f"FRAME: unknown encoding code {code}")
    enc, ch = _ENC_BY_CODE[code]
    if w == 0 or h == 0:
        raise MessageError(f"FRAME: empty image {w}x{h}")
    n = w * h * ch
    if len(body) - _FRAME.size != n:
        raise MessageError(f"FRAME: {len(body) - _FRAME.size} image bytes, {w}x{h} {enc} needs {n}")
    img = np.frombuffer(body, np.uint8, n, _FRAME.size)
    img = img.reshape((h, w) if ch == 1 else (h, w, 3))
    return FrameMsg(img, fid, enc)


def _d_features(body) -> FeaturesMsg:
    _need(body, _FEAT.size, "FEATURES")
    n, status, fseq = _FEAT.unpack_from(body)
    if len(body) - _FEAT.size != n * 16:
        raise MessageError(f"FEATURES: {len(body) - _FEAT.size} point bytes for {n} points (need {n * 16})")
    try:
        st = FeatureStatus(status)
    except ValueError:
        raise MessageError(f"FEATURES: unknown status {status}") from None
    p = np.frombuffer(body, "<f8", 2 * n, _FEAT.size).reshape(n, 2).astype(float)
    if np.any(np.isinf(p)):
        raise MessageError("FEATURES: infinite coordinate (unseen marks are NaN)")
    return FeaturesMsg(p, fseq, st)


def _d_twist(body) -> TwistMsg:
    _need(body, _TWIST.size, "TWIST")
    vals = _TWIST.unpack_from(body)
    tw = np.array(vals[:6])
    if not np.all(np.isfinite(tw)):
        raise MessageError(f"TWIST: non-finite twist {tw.tolist()}")
    try:
        st = TwistStatus(vals[6])
    except ValueError:
        raise MessageError(f"TWIST: unknown status {vals[6]}") from None
    return TwistMsg(tw, st, vals[7], vals[8], _text(bytes(body[_TWIST.size:])))


def _d_arm(body) -> ArmStateMsg:
    _need(body, _ARM.size, "ARM_STATE")
    vals = _ARM.unpack_from(body)
    T = np.eye(4)
    T[:3, :4] = np.array(vals[:12]).reshape(3, 4)
    tw = np.array(vals[12:18])
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(tw))):
        raise MessageError("ARM_STATE: non-finite pose or twist")
    if vals[18] >= len(ARM_STATUSES):
        raise MessageError(f"ARM_STATE: unknown status {vals[18]}")
    return ArmStateMsg(T, tw, ARM_STATUSES[vals[18]], _text(bytes(body[_ARM.size:])))


def _d_laser_cmd(body) -> LaserCmdMsg:
    if len(body) != 1 or body[0] not in (0, 1):
        raise MessageError(f"LASER_CMD: body must be one byte 0 or 1, got {bytes(body)!r}")
    return LaserCmdMsg(bool(body[0]))


def _d_laser_state(body) -> LaserStateMsg:
    _need(body, 1, "LASER_STATE")
    if body[0] >= len(LASER_STATUSES):
        raise MessageError(f"LASER_STATE: unknown status {body[0]}")
    return LaserStateMsg(LASER_STATUSES[body[0]], _text(bytes(body[1:])))


def _d_health(body) -> HealthMsg:
    try:
        info = json.loads(bytes(body).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MessageError(f"HEALTH: not a JSON document: {exc}") from None
    if not isinstance(info, dict):
        raise MessageError("HEALTH: must be a JSON object")
    return HealthMsg(info)


def _d_operator(body) -> OperatorMsg:
    _need(body, 1, "OPERATOR")
    try:
        cmd = OperatorCommand(body[0])
    except ValueError:
        raise MessageError(f"OPERATOR: unknown command {body[0]}") from None
    return OperatorMsg(cmd, _text(bytes(body[1:])))


def _d_lines(body) -> LinesMsg:
    _need(body, _LINES.size, "LINES")
    vals = _LINES.unpack_from(body)
    code, flags, fseq = vals[:3]
    try:
        status = LineStatus(code)
    except ValueError:
        raise MessageError(f"LINES: unknown status {code}") from None
    if flags > 1:
        raise MessageError(f"LINES: unknown flags {flags:#x}")
    g = np.array(vals[3:20])
    if np.any(np.isinf(g)) or (status is LineStatus.TRACKING and not np.all(np.isfinite(g))):
        raise MessageError("LINES: non-finite geometry in a tracking message")
    s, conf = vals[20], vals[21]
    if flags & 1 and not (np.isfinite(s) and 0.0 <= conf <= 1.0):
        raise MessageError(f"LINES: spot found but s={s}, confidence={conf}")
    return LinesMsg(g[:2], g[2:8].reshape(3, 2), g[8:17].reshape(3, 3), float(s) if flags & 1 else None,
                    float(conf) if flags & 1 else 0.0, status, fseq, _text(bytes(body[_LINES.size:])))


_DECODERS = {MsgType.FRAME: _d_frame, MsgType.FEATURES: _d_features, MsgType.TWIST: _d_twist,
             MsgType.ARM_STATE: _d_arm, MsgType.LASER_CMD: _d_laser_cmd, MsgType.LASER_STATE: _d_laser_state,
             MsgType.HEALTH: _d_health, MsgType.OPERATOR: _d_operator,
             MsgType.LINES: _d_lines}

