"""The cell's wire format: round trips and every malformed case raise MessageError."""

import struct

import numpy as np
import pytest

from servocell.cell.runtime import messages as m

pytestmark = pytest.mark.timeout(20)


def test_frame_round_trip_mono_and_bgr():
    img = (np.arange(480 * 640) % 251).astype(np.uint8).reshape(480, 640)
    msg = m.decode(m.encode_frame(7, 123456789, img, 42, "mono8"))
    assert msg.header.type is m.MsgType.FRAME and msg.header.seq == 7 and msg.header.stamp_ns == 123456789
    assert msg.body.frame_id == 42 and msg.body.encoding == "mono8"
    assert np.array_equal(msg.body.image, img)
    col = np.random.default_rng(0).integers(0, 255, (10, 12, 3), dtype=np.uint8)
    back = m.decode(m.encode_frame(1, 2, col, 3, "bgr8")).body
    assert back.encoding == "bgr8" and np.array_equal(back.image, col)


def test_features_round_trip_keeps_nan_rows():
    p = np.array([[1.5, 2.5], [np.nan, np.nan], [100.0, 200.25]])
    msg = m.decode(m.encode_features(3, 10, p, frame_seq=9))
    assert msg.body.frame_seq == 9
    assert np.array_equal(np.isnan(msg.body.points), np.isnan(p))
    assert np.allclose(msg.body.points[[0, 2]], p[[0, 2]])


def test_twist_arm_laser_health_operator_round_trips():
    tw = np.array([0.01, -0.02, 0.03, 0.1, -0.2, 0.3])
    b = m.decode(m.encode_twist(5, 6, tw, m.TwistStatus.STOPPED, 1.25, 4, "only 3 marks seen")).body
    assert np.allclose(b.twist, tw) and b.status is m.TwistStatus.STOPPED and b.error_norm == 1.25
    assert b.frame_seq == 4 and b.reason == "only 3 marks seen"
    T = np.eye(4)
    T[:3, 3] = [0.4, 0.1, 0.5]
    a = m.decode(m.encode_arm_state(1, 2, T, np.ones(6), "protective_stop", "pstop")).body
    assert np.allclose(a.T_base_tcp, T) and a.status == "protective_stop" and a.reason == "pstop"
    assert m.decode(m.encode_laser_cmd(1, 2, True)).body.on is True
    ls = m.decode(m.encode_laser_state(1, 2, "gone", "vanished")).body
    assert ls.status == "gone" and ls.reason == "vanished"
    h = m.decode(m.encode_health(1, 2, {"node": "x", "arr": np.arange(3)})).body
    assert h.info == {"node": "x", "arr": [0, 1, 2]}
    o = m.decode(m.encode_operator(1, 2, m.OperatorCommand.STOP, "operator")).body
    assert o.command is m.OperatorCommand.STOP and o.reason == "operator"


def test_encoder_refuses_non_finite_twist():
    with pytest.raises(ValueError):
        m.encode_twist(1, 2, [np.nan, 0, 0, 0, 0, 0])


def _valid_messages():
    return {
        "frame": m.encode_frame(1, 2, np.zeros((4, 5), np.uint8), 1),
        "features": m.encode_features(1, 2, np.zeros((3, 2))),
        "twist": m.encode_twist(1, 2, np.zeros(6)),
        "arm_state": m.encode_arm_state(1, 2, np.eye(4), np.zeros(6)),
        "laser_cmd": m.encode_laser_cmd(1, 2, False),
        "laser_state": m.encode_laser_state(1, 2, "off"),
        "health": m.encode_health(1, 2, {"node": "n"}),
        "operator": m.encode_operator(1, 2, m.OperatorCommand.ARM),
    }


@pytest.mark.parametrize("name", list(_valid_messages()))
def test_every_malformed_case_raises_message_error(name):
    good = _valid_messages()[name]
    m.decode(good)
    bad = [
        b"",  # empty
        good[:10],  # shorter than the header
        b"XX" + good[2:],  # bad magic
        good[:2] + bytes([99]) + good[3:],  # wrong version
        good[:3] + bytes([200]) + good[4:],  # unknown type
        good + b"\x00",  # trailing byte: length mismatch
        good[:-1] if len(good) > m.HEADER_SIZE else good + b"\x00",  # truncated body
    ]
    # a header that claims the truncated length: the body decoder must catch it
    body = good[m.HEADER_SIZE:]
    if len(body) > 1:
        short = body[:1]
        bad.append(struct.pack("<2sBBIQq", b"SC", 1, good[3], len(short), 1, 2) + short)
    for data in bad:
        with pytest.raises(m.MessageError):
            m.decode(data)


def test_status_bytes_keep_their_wire_values():
    # recordings made before the enums decode to the same statuses: the numbers are the format
    assert [int(v) for v in m.FeatureStatus] == [0, 1] and [v.name for v in m.FeatureStatus] == ["TRACKING", "NOT_INITIALISED"]
    assert [int(v) for v in m.LineStatus] == [0, 1, 2] and [v.name for v in m.LineStatus] == ["TRACKING", "NOT_INITIALISED", "LOST"]
    assert [int(v) for v in m.TwistStatus] == [0, 1, 2]
    header = struct.Struct("<2sBBIQq")
    old = struct.pack("<HBxQ", 1, 1, 7) + struct.pack("<2d", np.nan, np.nan)  # a tracker not yet initialised
    f = m.decode(header.pack(b"SC", 1, int(m.MsgType.FEATURES), len(old), 1, 2) + old).body
    assert f.status is m.FeatureStatus.NOT_INITIALISED and f.frame_seq == 7
    raw = m.encode_features(1, 2, np.zeros((1, 2)), 3, m.FeatureStatus.NOT_INITIALISED)
    assert raw[header.size + 2] == 1  # the status byte
    lost = struct.pack("<BBxxxxxxQ19d", 2, 0, 9, *([np.nan] * 19))
    b = m.decode(header.pack(b"SC", 1, int(m.MsgType.LINES), len(lost), 1, 2) + lost).body
    assert b.status is m.LineStatus.LOST


def test_bad_field_values_are_refused():
    def with_body(t, body):
        return struct.pack("<2sBBIQq", b"SC", 1, int(t), len(body), 1, 2) + body

    cases = [
        with_body(m.MsgType.FRAME, struct.pack("<HHBxxxQ", 4, 5, 9, 1) + bytes(20)),  # unknown encoding
        with_body(m.MsgType.FRAME, struct.pack("<HHBxxxQ", 4, 5, 0, 1) + bytes(19)),  # wrong image size
        with_body(m.MsgType.FRAME, struct.pack("<HHBxxxQ", 0, 5, 0, 1)),  # empty image
        with_body(m.MsgType.FEATURES, struct.pack("<HBxQ", 3, 0, 1) + bytes(16)),  # wrong count
        with_body(m.MsgType.FEATURES, struct.pack("<HBxQ", 1, 0, 1) + struct.pack("<2d", np.inf, 0)),
        with_body(m.MsgType.FEATURES, struct.pack("<HBxQ", 1, 2, 1) + bytes(16)),  # bad status
        with_body(m.MsgType.TWIST, struct.pack("<6dBxxxdQ", np.nan, 0, 0, 0, 0, 0, 0, 0.0, 1)),  # NaN twist
        with_body(m.MsgType.TWIST, struct.pack("<6dBxxxdQ", np.inf, 0, 0, 0, 0, 0, 0, 0.0, 1)),
        with_body(m.MsgType.TWIST, struct.pack("<6dBxxxdQ", 0, 0, 0, 0, 0, 0, 9, 0.0, 1)),  # bad status
        with_body(m.MsgType.TWIST, struct.pack("<6dBxxxdQ", 0, 0, 0, 0, 0, 0, 0, 0.0, 1) + b"\xff\xfe"),
        with_body(m.MsgType.ARM_STATE, struct.pack("<12d6dB", *([0.0] * 18), 99)),
        with_body(m.MsgType.ARM_STATE, struct.pack("<12d6dB", np.nan, *([0.0] * 17), 0)),
        with_body(m.MsgType.LASER_CMD, b"\x02"),
        with_body(m.MsgType.LASER_CMD, b"\x01\x01"),
        with_body(m.MsgType.LASER_STATE, b"\x09"),
        with_body(m.MsgType.HEALTH, b"{not json"),
        with_body(m.MsgType.HEALTH, b"[1, 2]"),
        with_body(m.MsgType.HEALTH, b"\xff"),
        with_body(m.MsgType.OPERATOR, b"\x07"),
        with_body(m.MsgType.OPERATOR, b""),
        with_body(m.MsgType.LINES, struct.pack("<BBxxxxxxQ19d", 3, 0, 1, *([0.0] * 19))),  # bad status
        with_body(m.MsgType.LINES, struct.pack("<BBxxxxxxQ19d", 0, 4, 1, *([0.0] * 19))),  # bad flags
        with_body(m.MsgType.LINES, struct.pack("<BBxxxxxxQ19d", 0, 0, 1, np.nan, *([0.0] * 18))),  # NaN tracking
        with_body(m.MsgType.LINES, struct.pack("<BBxxxxxxQ19d", 2, 0, 1, np.inf, *([0.0] * 18))),  # inf
        with_body(m.MsgType.LINES, struct.pack("<BBxxxxxxQ19d", 0, 1, 1, *([0.0] * 17), np.nan, 1.0)),  # spot s NaN
        with_body(m.MsgType.LINES, struct.pack("<BBxxxxxxQ19d", 0, 1, 1, *([0.0] * 17), 3.0, 7.0)),  # confidence > 1
        with_body(m.MsgType.LINES, struct.pack("<BBxxxxxxQ18d", 0, 0, 1, *([0.0] * 18))),  # short
    ]
    for data in cases:
        with pytest.raises(m.MessageError):
            m.decode(data)


def test_lines_round_trip_with_and_without_a_spot():
    J, E, L = np.array([320.5, 240.25]), np.arange(6.0).reshape(3, 2), np.arange(9.0).reshape(3, 3) / 10
    d = m.decode(m.encode_lines(5, 99, J, E, L, laser_s=-12.5, laser_confidence=0.75, frame_seq=41))
    assert d.header.type is m.MsgType.LINES and d.header.stamp_ns == 99
    b = d.body
    assert np.array_equal(b.junction, J) and np.array_equal(b.ends, E) and np.array_equal(b.lines, L)
    assert b.laser_s == -12.5 and b.laser_confidence == 0.75 and b.status is m.LineStatus.TRACKING and b.frame_seq == 41
    nan = np.full(9, np.nan)
    lost = m.decode(m.encode_lines(6, 100, nan[:2], nan[:6], nan, status=m.LineStatus.LOST,
                                   reason="edge 1: 3 inliers")).body
    assert lost.status is m.LineStatus.LOST and lost.laser_s is None and lost.reason == "edge 1: 3 inliers"
    with pytest.raises(ValueError, match="non-finite"):
        m.encode_lines(7, 1, nan[:2], E, L)  # tracking with NaN geometry is refused at the source


def test_expect_type():
    with pytest.raises(m.MessageError, match="expected a TWIST"):
        m.decode(m.encode_laser_cmd(1, 2, True), expect=m.MsgType.TWIST)


def test_random_garbage_never_raises_anything_else():
    rng = np.random.default_rng(3)
    goods = list(_valid_messages().values())
    for _ in range(2000):
        g = bytearray(goods[rng.integers(len(goods))])
        for _ in range(rng.integers(1, 4)):
            g[rng.integers(len(g))] = rng.integers(256)
        try:
            m.decode(bytes(g))
        except m.MessageError:
            pass


def test_the_docs_list_every_enum_value_on_the_wire():
    import pathlib

    doc = (pathlib.Path(__file__).parent.parent / "docs" / "runtime.md").read_text()
    section = doc.split("### Every enum value on the wire", 1)[1].split("\n## ", 1)[0]
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in section.splitlines()
            if line.startswith("| ") and not line.startswith("| field")}
    for field, enum in (("message type (header byte 3)", m.MsgType), ("TWIST status", m.TwistStatus),
                        ("FEATURES status", m.FeatureStatus), ("LINES status", m.LineStatus),
                        ("OPERATOR command", m.OperatorCommand)):
        assert rows[field] == ", ".join(f"{int(v)} {v.name}" for v in enum), field
    assert rows["ARM_STATE status"] == ", ".join(f"{i} {s}" for i, s in enumerate(m.ARM_STATUSES))
    assert rows["LASER_STATE status"] == ", ".join(f"{i} {s}" for i, s in enumerate(m.LASER_STATUSES))
