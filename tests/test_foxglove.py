"""Recordings Foxglove shows (issue 17): a `servocell run --record` file read with the standard mcap
reader, every channel decoded with its own schema (protobuf: the FileDescriptorSet in the file,
through google.protobuf; JSON: validated against the JSON schema in the file), the image, the
annotations and the transforms compared with the raw messages they come from; the raw channels
unchanged for read_recording and replay. The lines task's drawings, the hand-eye transform, the
channel mapping and the shipped layout are checked on messages fed to a Recorder directly."""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict

import jsonschema
import numpy as np
import pytest
from _util import FakeSample, FakeSession  # noqa: E402
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.channels import JSON_SCHEMAS, Route, is_operator_key, json_doc, route
from servocell.cell.runtime.foxglove_channels import (METADATA_NAME, clip_line, foxglove_layout, layout_json,
                                                      layout_topics, quaternion_xyzw)
from servocell.cell.runtime.record import RAW_ENCODING, Recorder, read_recording
from servocell.tracking.laser_spot import EpipolarLine

pytestmark = pytest.mark.timeout(120)

_PORT = [29000 + (os.getpid() * 37) % 3000]


def _port() -> int:
    _PORT[0] += 20
    return _PORT[0]


# --- reading a file back with the schemas it carries ---------------------------------------------


def _proto_class(schema):
    """The message class of a protobuf schema record (name + FileDescriptorSet), dependencies first."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool, pending = descriptor_pool.DescriptorPool(), list(fds.file)
    while pending:
        added = [f for f in pending if all(_has_file(pool, d) for d in f.dependency)]
        assert added, f"{schema.name}: unresolvable dependencies in its FileDescriptorSet"
        for f in added:
            pool.Add(f)
        pending = [f for f in pending if f not in added]
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def _has_file(pool, name: str) -> bool:
    try:
        pool.FindFileByName(name)
        return True
    except KeyError:
        return False


class Decoded:
    """Every message of a file by topic (log time, payload), and a decoder per channel from its schema."""

    def __init__(self, path) -> None:
        self.by_topic: dict[tuple[str, str], list[tuple[int, bytes]]] = defaultdict(list)
        self.schemas: dict[tuple[str, str], object] = {}
        self.raw: list[tuple[str, int, bytes]] = []
        with open(path, "rb") as f:
            reader = make_reader(f)
            self.summary = reader.get_summary()
            self.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                k = (channel.topic, channel.message_encoding)
                self.by_topic[k].append((message.log_time, message.data))
                self.schemas[k] = schema
                if channel.message_encoding == RAW_ENCODING:
                    self.raw.append((channel.topic, message.log_time, message.data))
        self._classes: dict[str, type] = {}
        self._validators: dict[str, jsonschema.protocols.Validator] = {}

    def proto(self, topic: str, data: bytes):
        schema = self.schemas[(topic, "protobuf")]
        assert schema.encoding == "protobuf" and schema.name.startswith("foxglove."), schema.name
        if schema.name not in self._classes:
            self._classes[schema.name] = _proto_class(schema)
        return self._classes[schema.name].FromString(data)

    def json(self, topic: str, data: bytes) -> dict:
        schema = self.schemas[(topic, "json")]
        assert schema.encoding == "jsonschema" and schema.name.startswith("servocell."), schema.name
        if schema.name not in self._validators:
            s = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(s)
            self._validators[schema.name] = jsonschema.Draft202012Validator(s)
        doc = json.loads(data)  # strict JSON: no NaN tokens
        errors = sorted(self._validators[schema.name].iter_errors(doc), key=str)
        assert not errors, f"{topic}: {errors[0]}"
        return doc

    def messages(self, topic: str, encoding: str) -> list[tuple[int, bytes]]:
        return self.by_topic.get((topic, encoding), [])


def _points(ann, name: str) -> np.ndarray:
    for p in ann.points:
        if {kv.key: kv.value for kv in p.metadata}.get("name") == name:
            return np.array([[q.x, q.y] for q in p.points]).reshape(-1, 2)
    raise AssertionError(f"no points annotation named {name!r} among {sorted(_names(ann))}")


def _names(ann) -> set[str]:
    return {kv.value for p in ann.points for kv in p.metadata if kv.key == "name"}


def _ns(ts) -> int:
    return ts.seconds * 1_000_000_000 + ts.nanos


# --- a real `servocell run --record` -------------------------------------------------------------


@pytest.fixture(scope="module")
def run_recording(tmp_path_factory):
    from servocell.cell.cli import run as cli_run

    rec = tmp_path_factory.mktemp("fox") / "run.mcap"
    parser = argparse.ArgumentParser()
    cli_run.register(parser.add_subparsers())
    args = parser.parse_args(["run", "--duration", "2.5", "--base-port", str(_port()), "--quiet", "--record", str(rec)])
    code = args.func(args)
    assert code in (0, 1)
    return rec, Decoded(rec)


def test_every_channel_of_a_run_recording_decodes_with_its_own_schema(run_recording):
    _, d = run_recording
    channels = d.summary.channels.values()
    counts = d.summary.statistics.channel_message_counts
    foxglove = {"/camera/cam0/image": "foxglove.RawImage", "/camera/cam0/calibration": "foxglove.CameraCalibration",
                "/camera/cam0/annotations": "foxglove.ImageAnnotations", "/tf": "foxglove.FrameTransforms"}
    json_topics = {"/camera/cam0/features": "servocell.FEATURES", "/arm/cmd": "servocell.TWIST",
                   "/arm/state": "servocell.ARM_STATE", "/operator": "servocell.OPERATOR",
                   "/health/servo": "servocell.HEALTH", "/health/arm": "servocell.HEALTH",
                   "/health/tracker": "servocell.HEALTH"}
    seen = {(c.topic, c.message_encoding): d.summary.schemas[c.schema_id].name if c.schema_id else None
            for c in channels}
    for topic, name in foxglove.items():
        assert seen.get((topic, "protobuf")) == name, (topic, sorted(seen))
    for topic, name in json_topics.items():
        assert seen.get((topic, "json")) == name, (topic, sorted(seen))
    for raw in ("servocell/sim/camera/cam0/frame", "servocell/sim/camera/cam0/features", "servocell/sim/arm/cmd",
                "servocell/sim/arm/state", "servocell/sim/operator/runtime"):
        assert (raw, RAW_ENCODING) in seen and seen[(raw, RAW_ENCODING)] is None  # no schema: the wire format
    decoded = 0
    for c in channels:
        assert counts[c.id] > 0, c.topic
        data = d.messages(c.topic, c.message_encoding)[0][1]
        if c.message_encoding == RAW_ENCODING:
            msg.decode(data)
        elif c.message_encoding == "protobuf":
            assert d.proto(c.topic, data).ByteSize() > 0
        elif c.message_encoding == "json":
            for _, data in d.messages(c.topic, "json"):  # every document, against its schema
                d.json(c.topic, data)
        else:
            raise AssertionError(f"{c.topic}: unexpected message encoding {c.message_encoding}")
        decoded += 1
    assert decoded == len(channels) >= len(foxglove) + len(json_topics) + 5


def test_the_raw_channels_are_what_read_recording_reads_byte_for_byte(run_recording):
    rec, d = run_recording
    meta, msgs = read_recording(str(rec))
    assert sorted(msgs, key=lambda m: (m[1], m[0])) == sorted(d.raw, key=lambda m: (m[1], m[0]))
    assert {s["kind"] for s in meta["specs"]} == {"tracker", "servo", "arm"}
    assert all(t.startswith("servocell/sim/") for t, _, _ in msgs)  # no derived channel among them


def test_the_image_is_the_frame_and_its_calibration_the_recorded_camera_matrix(run_recording):
    rec, d = run_recording
    meta, _ = read_recording(str(rec))
    servo = next(s for s in meta["specs"] if s["kind"] == "servo")
    frames = d.messages("servocell/sim/camera/cam0/frame", RAW_ENCODING)
    images = d.messages("/camera/cam0/image", "protobuf")
    calibs = d.messages("/camera/cam0/calibration", "protobuf")
    assert len(frames) == len(images) == len(calibs) > 20
    for (t_raw, raw), (t_img, data), (t_cal, cal) in list(zip(frames, images, calibs))[::10]:
        f = msg.decode(raw)
        img = d.proto("/camera/cam0/image", data)
        assert t_raw == t_img == t_cal  # written with the frame, at its arrival time
        h, w = f.body.image.shape[:2]
        assert (img.width, img.height, img.encoding, img.step) == (w, h, f.body.encoding, w)
        assert img.frame_id == "cam0"
        assert np.array_equal(np.frombuffer(img.data, np.uint8).reshape(h, w), f.body.image)
        c = d.proto("/camera/cam0/calibration", cal)
        assert (c.width, c.height, c.frame_id) == (w, h, "cam0")
        assert np.allclose(np.array(c.K).reshape(3, 3), servo["K_hat"])  # the points task: the law's K_hat
        assert np.allclose(np.array(c.P).reshape(3, 4)[:, :3], servo["K_hat"]) and list(c.D) == [0.0] * 5
        assert _ns(c.timestamp) == _ns(img.timestamp)


def test_the_annotations_are_the_recorded_features_and_the_taught_marks(run_recording):
    rec, d = run_recording
    meta, _ = read_recording(str(rec))
    desired = np.array(next(s for s in meta["specs"] if s["kind"] == "servo")["desired"])
    feats = d.messages("servocell/sim/camera/cam0/features", RAW_ENCODING)
    anns = d.messages("/camera/cam0/annotations", "protobuf")
    assert len(feats) == len(anns) > 20
    stamp_of_frame = {msg.decode(raw).header.seq: _ns(d.proto("/camera/cam0/image", img).timestamp)
                      for (_, raw), (_, img) in zip(d.messages("servocell/sim/camera/cam0/frame", RAW_ENCODING),
                                                     d.messages("/camera/cam0/image", "protobuf"))}
    checked = synced = 0
    for (t_f, raw), (t_a, data) in zip(feats, anns):
        f = msg.decode(raw).body
        a = d.proto("/camera/cam0/annotations", data)
        assert t_f == t_a
        seen = np.all(np.isfinite(f.points), axis=1)
        assert np.array_equal(_points(a, "tracked"), f.points[seen])  # the tracked marks, exactly
        assert np.array_equal(_points(a, "desired"), desired)
        if seen.any():
            err = _points(a, "error").reshape(-1, 2, 2)  # each seen mark -> its desired place
            assert np.array_equal(err[:, 0], f.points[seen]) and np.array_equal(err[:, 1], desired[seen])
            checked += 1
        assert a.texts and a.texts[0].text.startswith(f"frame {f.frame_seq}:")
        if f.frame_seq in stamp_of_frame:  # the Image panel's synchronisation: the frame's own timestamp
            assert _ns(a.timestamp) == stamp_of_frame[f.frame_seq]
            synced += 1
    assert checked > 20 and synced > 20


def test_the_transforms_are_the_arm_states_and_the_json_twists_the_raw_ones(run_recording):
    _, d = run_recording
    states = d.messages("servocell/sim/arm/state", RAW_ENCODING)
    tfs = d.messages("/tf", "protobuf")
    assert len(states) == len(tfs) > 50
    meta = d.metadata[METADATA_NAME]
    nodes = {s["kind"] for s in json.loads(d.metadata["servocell.nodes"]["specs"])}
    for (_, raw), (_, data) in list(zip(states, tfs))[::25]:
        T = msg.decode(raw).body.T_base_tcp
        tf = d.proto("/tf", data)
        base_tcp = tf.transforms[0]
        assert (base_tcp.parent_frame_id, base_tcp.child_frame_id) == ("base", "tcp")
        tr, q = base_tcp.translation, base_tcp.rotation
        assert np.allclose([tr.x, tr.y, tr.z], T[:3, 3], atol=1e-12)
        assert np.allclose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), T[:3, :3], atol=1e-9)
        if "arm" in nodes:  # a metadata with the arm node spec: its hand-eye
            assert [t.child_frame_id for t in tf.transforms] == ["tcp", "cam0"]
        else:  # servocell run records the tracker and servo specs only: no hand-eye, and the file says so
            assert len(tf.transforms) == 1
            assert "no arm node spec" in meta["hand_eye"]
    twists = d.messages("servocell/sim/arm/cmd", RAW_ENCODING)
    docs = d.messages("/arm/cmd", "json")
    assert len(twists) == len(docs) > 20
    for (_, raw), (_, data) in zip(twists, docs):
        m = msg.decode(raw)
        doc = d.json("/arm/cmd", data)
        assert doc["twist"] == m.body.twist.tolist() and doc["frame_seq"] == m.body.frame_seq
        assert doc["status_name"] == m.body.status.name
        assert doc["error_norm"] == (None if not np.isfinite(m.body.error_norm) else m.body.error_norm)
    ops = [d.json("/operator", data) for _, data in d.messages("/operator", "json")]
    assert "ARM" in {o["command_name"] for o in ops} and "runtime" in {o["identity"] for o in ops}
    arm = [d.json("/health/arm", data)["info"] for _, data in d.messages("/health/arm", "json")]
    assert any(h.get("latency", {}).get("count", 0) > 0 for h in arm)  # the latency the layout plots


def test_the_shipped_layout_opens_what_a_recording_holds(run_recording):
    from servocell.cell.config import SHIPPED_CONFIG_DIR

    _, d = run_recording
    shipped = SHIPPED_CONFIG_DIR / "foxglove-layout.json"
    assert shipped.is_file()  # package data (pyproject: deploy/*.json)
    assert shipped.read_text() == layout_json("cam0")  # regenerate: servocell recording layout -o deploy/...
    layout = json.loads(shipped.read_text())
    topics = {t for t, _ in d.by_topic}
    missing = sorted(layout_topics(layout) - topics)
    assert not missing, missing
    image = next(c for k, c in layout["configById"].items() if k.startswith("Image!"))
    assert image["imageMode"]["imageTopic"] == "/camera/cam0/image"
    assert "/camera/cam0/annotations" in image["imageMode"]["annotations"]
    plots = [p["value"] for k, c in layout["configById"].items() if k.startswith("Plot!") for p in c["paths"]]
    assert "/arm/cmd.error_norm" in plots and {f"/arm/cmd.twist[{i}]" for i in range(6)} <= set(plots)
    ids = set(layout["configById"])

    def leaves(node):
        return {node} if isinstance(node, str) else leaves(node["first"]) | leaves(node["second"])

    assert leaves(layout["layout"]) == ids and any(k.startswith("3D!") for k in ids)
    assert foxglove_layout("front")["configById"]["Image!servocell-image"]["imageMode"]["imageTopic"] == \
        "/camera/front/image"


# --- a Recorder fed by the test ------------------------------------------------------------------


_Sample, _Session = FakeSample, FakeSession


def _record(path, metadata, samples, **kw) -> Recorder:
    s = _Session()
    rec = Recorder(s, "lab", str(path), metadata, **kw)
    try:
        for key, data in samples:
            while rec._q.qsize() > 500:  # the recorder drops what its queue cannot hold: feed at its pace
                time.sleep(0.001)
            s.callback(_Sample(key, data))
    finally:
        rec.close()
    assert rec.dropped == 0
    return rec


def _lines_metadata():
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    # three interpretation-plane normals of lines through the image point (300, 200)
    p = np.linalg.solve(K, [300.0, 200.0, 1.0])
    h = np.array([np.cross(p, d) for d in ([1, 0, 0.2], [0, 1, 0.1], [1, 1, -0.3])])
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    T_tcp_camera = np.eye(4)
    T_tcp_camera[:3, :3] = Rotation.from_euler("xyz", [10, -20, 95], degrees=True).as_matrix()
    T_tcp_camera[:3, 3] = [0.01, -0.05, 0.12]
    specs = [{"kind": "tracker", "task": "lines", "camera": "cam0", "epipolar_line": [0.3, -1.0, 150.0],
              "image_size": [640, 480]},
             {"kind": "servo", "task": "lines", "camera": "cam0", "K": K.tolist(), "h_bar_star": h.tolist(),
              "s_star": 40.0, "u_star": np.eye(3).tolist()},
             {"kind": "arm", "arm_spec": {"arm": "ur", "T_tcp_camera": T_tcp_camera.tolist()}}]
    return {"cell": "lab", "specs": specs}, K, T_tcp_camera


def test_lines_annotations_draw_the_edges_the_spot_on_its_epipolar_line_and_the_desired_lines(tmp_path):
    meta, K, T_tcp_camera = _lines_metadata()
    J, E = np.array([310.0, 210.0]), np.array([[420.0, 215.0], [305.0, 330.0], [220.0, 120.0]])
    L = np.array([np.cross([*J, 1], [*e, 1]) for e in E])
    L /= np.hypot(L[:, 0], L[:, 1])[:, None]
    now = time.monotonic_ns()
    T = np.eye(4)
    T[:3, 3] = [0.4, -0.1, 0.3]
    bgr = np.zeros((480, 640, 3), np.uint8)
    samples = [("servocell/lab/camera/cam0/frame", msg.encode_frame(7, now, bgr, 7, "bgr8")),
               ("servocell/lab/camera/cam0/lines", msg.encode_lines(1, now, J, E, L, laser_s=25.0, laser_confidence=0.8,
                                                                   frame_seq=7)),
               ("servocell/lab/camera/cam0/lines", msg.encode_lines(2, now + 1, np.full(2, np.nan), np.full(6, np.nan),
                                                                   np.full(9, np.nan), status=msg.LineStatus.LOST,
                                                                   frame_seq=8, reason="edges lost")),
               ("servocell/lab/arm/state", msg.encode_arm_state(1, now, T, np.zeros(6))),
               ("servocell/lab/operator/alice", msg.encode_operator(1, now, msg.OperatorCommand.STOP, "enough")),
               ("servocell/lab/operator", msg.encode_operator(2, now, msg.OperatorCommand.ARM, "go"))]
    path = tmp_path / "lines.mcap"
    _record(path, meta, samples)
    d = Decoded(path)
    img = d.proto("/camera/cam0/image", d.messages("/camera/cam0/image", "protobuf")[0][1])
    assert (img.width, img.height, img.encoding, img.step, len(img.data)) == (640, 480, "bgr8", 1920, 640 * 480 * 3)
    cal = d.proto("/camera/cam0/calibration", d.messages("/camera/cam0/calibration", "protobuf")[0][1])
    assert np.allclose(np.array(cal.K).reshape(3, 3), K)  # the lines task: the calibrated K
    tracking, lost = (d.proto("/camera/cam0/annotations", data)
                      for _, data in d.messages("/camera/cam0/annotations", "protobuf"))
    epi = EpipolarLine([0.3, -1.0, 150.0])
    assert np.allclose(_points(tracking, "spot")[0], epi.point(25.0))  # s along the tracker's own epipolar line
    assert np.allclose(_points(tracking, "desired_spot")[0], epi.point(40.0))
    assert np.array_equal(_points(tracking, "junction")[0], J)
    assert np.array_equal(_points(tracking, "tracked_edges"), np.vstack([np.vstack([J, e]) for e in E]))
    seg = _points(tracking, "epipolar")
    assert len(seg) == 2 and np.allclose([epi.distance(q) for q in seg], 0, atol=1e-9)
    assert np.all((seg >= 0) & (seg <= [639, 479]))
    # the desired lines: h_bar_star through K, all through (300, 200), their junction there
    dl = _points(tracking, "desired_lines").reshape(3, 2, 2)
    for a, b in dl:
        u, v = b - a, np.array([300.0, 200.0]) - a
        assert abs(u[0] * v[1] - u[1] * v[0]) / np.linalg.norm(u) < 1e-6
    assert np.allclose(_points(tracking, "desired_junction")[0], [300.0, 200.0], atol=1e-6)
    assert "tracked_edges" not in _names(lost) and "spot" not in _names(lost)  # nothing found: nothing drawn
    assert {"epipolar", "desired_lines", "desired_spot"} <= _names(lost)
    assert "lost: edges lost" in lost.texts[0].text
    tf = d.proto("/tf", d.messages("/tf", "protobuf")[0][1])
    cam = tf.transforms[1]
    assert (cam.parent_frame_id, cam.child_frame_id) == ("tcp", "cam0")
    assert np.allclose([cam.translation.x, cam.translation.y, cam.translation.z], T_tcp_camera[:3, 3])
    q = cam.rotation
    assert np.allclose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), T_tcp_camera[:3, :3], atol=1e-12)
    ops = [d.json("/operator", data) for _, data in d.messages("/operator", "json")]
    assert [(o["command_name"], o["identity"]) for o in ops] == [("STOP", "alice"), ("ARM", None)]
    lines = [d.json("/camera/cam0/lines", data) for _, data in d.messages("/camera/cam0/lines", "json")]
    assert lines[0]["laser_s"] == 25.0 and lines[1]["junction"] == [None, None]
    assert "tcp -> camera" in d.metadata[METADATA_NAME]["hand_eye"]


def test_a_frame_and_its_image_share_a_chunk_so_the_copy_costs_little_room(tmp_path):
    """A RawImage is a copy of its frame: zstd stores it as a back-reference when both are in one chunk.
    Frames of 400 kB would straddle chunks one time in two without the recorder's early flush."""
    rng = np.random.default_rng(3)
    now = time.monotonic_ns()
    samples = []
    for i in range(24):
        samples.append(("servocell/lab/camera/cam0/frame",
                        msg.encode_frame(i, now + i, rng.integers(0, 256, (640, 640), dtype=np.uint8), i)))
        samples.append(("servocell/lab/arm/state", msg.encode_arm_state(i, now + i, np.eye(4), np.zeros(6))))
    raw, fox = tmp_path / "raw.mcap", tmp_path / "fox.mcap"
    r0 = _record(raw, None, samples, foxglove=False)
    r1 = _record(fox, None, samples)
    assert r0.count == r1.count == 48 and r0.derived == 0 and r1.derived == 24 * 3  # image; arm: JSON and /tf
    ratio = fox.stat().st_size / raw.stat().st_size
    assert ratio < 1.08, ratio  # noise frames (incompressible): a copy in another chunk would make it ~1.5
    d0 = Decoded(raw)
    assert {e for _, e in d0.by_topic} == {RAW_ENCODING}  # foxglove=False: the raw channels only


def test_the_raw_recording_goes_on_when_a_foxglove_message_cannot_be_made(tmp_path, monkeypatch, caplog):
    from servocell.cell.runtime import foxglove_channels

    def broken(self, key, m):
        raise RuntimeError("boom")

    monkeypatch.setattr(foxglove_channels.FoxgloveChannels, "derive", broken)
    now = time.monotonic_ns()
    samples = [("servocell/lab/arm/state", msg.encode_arm_state(i, now, np.eye(4), np.zeros(6))) for i in range(30)]
    rec = _record(tmp_path / "r.mcap", None, samples)
    assert rec.count == 30 and rec.derived == 0 and rec.derive_errors == 30
    assert "no Foxglove messages for a ARM_STATE" in caplog.text and "boom" in caplog.text
    _, msgs = read_recording(str(tmp_path / "r.mcap"))
    assert [d for _, _, d in msgs] == [d for _, d in samples]


def test_a_message_on_a_key_of_another_type_is_recorded_raw_only(tmp_path):
    now = time.monotonic_ns()
    tw = msg.encode_twist(1, now, np.zeros(6))
    rec = _record(tmp_path / "m.mcap", None, [("servocell/lab/arm/state", tw), ("servocell/lab/arm/state", b"garbage"),
                                              ("servocell/lab/some/thing", tw)])
    d = Decoded(tmp_path / "m.mcap")
    assert rec.count == 3 and [t for t, _ in d.by_topic if not t.startswith("servocell/")] == ["/some/thing"]
    assert d.json("/some/thing", d.messages("/some/thing", "json")[0][1])["status_name"] == "RUNNING"


# --- the pieces ----------------------------------------------------------------------------------


def test_keys_route_to_their_channels_any_operator_key_to_the_operator_channel():
    assert route("sim", "servocell/sim/camera/cam0/frame") == Route("frame", "camera/cam0/frame", camera="cam0")
    assert route("sim", "servocell/sim/camera/left/lines").camera == "left"
    assert route("sim", "servocell/sim/arm/cmd").kind == "arm_cmd"
    assert route("sim", "servocell/sim/health/arm") == Route("health", "health/arm", node="arm")
    bare, alice = route("sim", "servocell/sim/operator"), route("sim", "servocell/sim/operator/alice")
    assert (bare.kind, bare.identity, alice.kind, alice.identity) == ("operator", None, "operator", "alice")
    assert bare.json_topic == alice.json_topic == route("sim", "servocell/sim/operator/a/b").json_topic == "/operator"
    assert route("sim", "servocell/sim/operatorx").kind == "other"
    assert route("sim", "servocell/other/arm/cmd") is None and route("sim", "servocell/sim/") is None
    assert route("sim", "servocell/sim/camera/cam0/frame").expected is msg.MsgType.FRAME
    assert route("sim", "servocell/sim/arm/cmd").json_topic == "/arm/cmd"
    # replay takes the operator's commands from every operator key (one per identity on an authenticated bus)
    assert is_operator_key("sim", "servocell/sim/operator") and is_operator_key("sim", "servocell/sim/operator/bob")
    assert not is_operator_key("sim", "servocell/sim/operatorx") and not is_operator_key("sim", "servocell/lab/operator")


def _sample_messages():
    now = 123_456_789
    J, E = np.array([1.0, 2.0]), np.array([[3.0, 4.0], [5.0, 6.0], [7.0, 8.0]])
    return {
        msg.MsgType.FEATURES: msg.encode_features(1, now, np.array([[1.0, 2.0], [np.nan, np.nan]]), 9),
        msg.MsgType.LINES: msg.encode_lines(1, now, J, E, np.tile([0.6, 0.8, -3.0], (3, 1)), laser_s=None),
        msg.MsgType.TWIST: msg.encode_twist(1, now, np.arange(6.0), msg.TwistStatus.CONVERGED, 0.25, 9, "done"),
        msg.MsgType.ARM_STATE: msg.encode_arm_state(1, now, np.eye(4), np.zeros(6), "stale", "old"),
        msg.MsgType.LASER_CMD: msg.encode_laser_cmd(1, now, True),
        msg.MsgType.LASER_STATE: msg.encode_laser_state(1, now, "on"),
        msg.MsgType.OPERATOR: msg.encode_operator(1, now, msg.OperatorCommand.PAUSE, "coffee"),
        msg.MsgType.HEALTH: msg.encode_health(1, now, {"node": "servo", "state": "running", "error_px": float("nan"),
                                                       "latency": {"count": 0}, "counters": {"received": 3}}),
    }


def test_every_json_schema_is_valid_and_describes_its_documents_exactly():
    samples = _sample_messages()
    assert set(samples) == set(JSON_SCHEMAS) == set(msg.MsgType) - {msg.MsgType.FRAME}
    for t, data in samples.items():
        schema = JSON_SCHEMAS[t]
        jsonschema.Draft202012Validator.check_schema(schema)
        m = msg.decode(data)
        doc = json.loads(json.dumps(json_doc(m, route("sim", "servocell/sim/operator")), allow_nan=False))
        jsonschema.validate(doc, schema, cls=jsonschema.Draft202012Validator)
        assert set(doc) == set(schema["properties"]) == set(schema["required"]), t.name  # no drift either way
        bad = dict(doc)
        bad.pop("stamp_ns")
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, schema, cls=jsonschema.Draft202012Validator)
    feats = json_doc(msg.decode(samples[msg.MsgType.FEATURES]))
    assert feats["points"] == [[1.0, 2.0], [None, None]] and feats["seen"] == 1 and feats["status_name"] == "TRACKING"
    assert json_doc(msg.decode(samples[msg.MsgType.HEALTH]))["info"]["error_px"] is None  # NaN: null, valid JSON
    twist = dict(json_doc(msg.decode(samples[msg.MsgType.TWIST])), status=7)
    with pytest.raises(jsonschema.ValidationError):  # an unknown status code is not a valid document
        jsonschema.validate(twist, JSON_SCHEMAS[msg.MsgType.TWIST], cls=jsonschema.Draft202012Validator)
    with pytest.raises(ValueError, match="RawImage"):
        json_doc(msg.decode(msg.encode_frame(1, 1, np.zeros((2, 2), np.uint8), 1)))


def test_quaternions_match_scipy_everywhere_including_half_turns():
    rng = np.random.default_rng(11)
    Rs = list(Rotation.random(300, random_state=12).as_matrix())
    Rs += [Rotation.from_rotvec(np.pi * a / np.linalg.norm(a)).as_matrix() for a in rng.normal(size=(50, 3))]
    Rs += [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    for R in Rs:
        q = np.array(quaternion_xyzw(R))
        assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[3] >= 0
        assert np.allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-9)


def test_lines_are_clipped_to_the_image():
    seg = clip_line([0.0, 1.0, -100.0], 640, 480)  # y = 100
    assert np.allclose(sorted(seg.tolist()), [[0, 100], [639, 100]])
    seg = clip_line([1.0, -1.0, 0.0], 640, 480)  # the diagonal y = x
    assert np.allclose(sorted(seg.tolist()), [[0, 0], [479, 479]])
    assert clip_line([0.0, 1.0, 1000.0], 640, 480) is None  # y = -1000: outside
    assert clip_line([0.0, 0.0, 1.0], 640, 480) is None and clip_line([np.nan, 1, 0], 640, 480) is None


def test_servocell_recording_layout_writes_the_layout_for_a_camera(tmp_path, capsys):
    from servocell.cell.cli import main

    out = tmp_path / "layout.json"
    assert main(["recording", "layout", "--camera", "front", "-o", str(out)]) == 0
    assert out.read_text() == layout_json("front")
    assert "/camera/front/annotations" in layout_topics(json.loads(out.read_text()))
    assert f"to {out}" in capsys.readouterr().out
    assert main(["recording", "layout"]) == 0  # no -o: the JSON on standard output
    assert json.loads(capsys.readouterr().out) == foxglove_layout("cam0")
