"""What a recording shows in Foxglove: messages of the Foxglove SDK's own schemas (``foxglove.messages``,
protobuf, schema data = the SDK's FileDescriptorSet) derived from the cell's bus messages, written by
the recorder (cell/runtime/record.py) beside the raw ``servocell.v1`` channels, which stay as they are
for replay. Topics (``<cam>``: the camera's name, ``cam0`` in the shipped configurations):

=============================  ===========================  ============================================
``/camera/<cam>/image``        foxglove.RawImage            every FRAME, ``mono8`` / ``bgr8`` as the frame
``/camera/<cam>/calibration``  foxglove.CameraCalibration   with every frame, when the recorded node specs
                                                            give a camera matrix (below)
``/camera/<cam>/annotations``  foxglove.ImageAnnotations    every FEATURES / LINES message: what the
                                                            tracker found and what the task wants
``/tf``                        foxglove.FrameTransforms     every ARM_STATE: ``base`` -> ``tcp`` (its
                                                            T_base_tcp), ``tcp`` -> ``<cam>`` when the
                                                            metadata has the hand-eye
=============================  ===========================  ============================================

and the JSON side channels of cell/runtime/channels.py (``/arm/cmd``, ``/health/<node>``, ``/operator`` ...).

From the recording's metadata (``servocell.nodes``: the tracker and servo node specs, see
:class:`CellModel`): the camera matrix (the servo spec's ``K`` for the lines task, calibrated; for
the points task its ``K_hat``, the law's estimate: in simulation 20 % off in focal length on
purpose, so the 3D projection of the image is that much off), the desired marks, the desired image
lines (``h_bar_star`` through ``K``), the laser's epipolar line and ``s_star``; the hand-eye
``T_tcp_camera`` from an arm node spec if the metadata holds one. No distortion is recorded in the
specs (the simulated camera is an ideal pinhole): the calibration says ``plumb_bob`` with zeros.
What the metadata did not give is said in the MCAP metadata record ``servocell.foxglove``.

Annotations, colours: tracked green, desired red, the error from each tracked mark to its desired
place yellow, the laser's epipolar line cyan, the spot magenta (found) and its desired place red, a
status line in the top left corner. Each annotation's ``metadata`` has ``name`` (``tracked``,
``desired``, ``error``, ``tracked_edges``, ``junction``, ``spot``, ``epipolar``, ``desired_lines``,
``desired_junction``, ``desired_spot``, ``status``).

Timestamps in the messages are capture times (a frame's, and so its features' and lines': they are
equal, which is what the Image panel's synchronisation needs; a state's measurement time): the
wire's monotonic stamp plus the recorder's (wall clock - monotonic clock) offset, so wall-clock
times on the recorder's host (exact when it runs on the cell's host, as ``servocell run --record``
does; shifted by the hosts' clock difference otherwise, the same for all of them). Log times are the
arrival times, as for the raw channels.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.channels import Route, encode_json_doc, json_doc, route, schema_bytes
from servocell.servo.lines import image_line_from_normal
from servocell.servo.trihedron import junction_from_lines
from servocell.tracking.laser_spot import EpipolarLine

log = logging.getLogger(__name__)

BASE_FRAME = "base"
TCP_FRAME = "tcp"
TF_TOPIC = "/tf"
METADATA_NAME = "servocell.foxglove"


def image_topic(camera: str) -> str:
    return f"/camera/{camera}/image"


def calibration_topic(camera: str) -> str:
    return f"/camera/{camera}/calibration"


def annotations_topic(camera: str) -> str:
    return f"/camera/{camera}/annotations"


@dataclass(frozen=True)
class SchemaRef:
    """A channel's schema as the MCAP writer registers it."""

    name: str
    encoding: str  # the schema's encoding: protobuf, jsonschema
    data: bytes
    message_encoding: str  # the channel's: protobuf, json


def _fm():
    import foxglove.messages as fm  # the Rust extension: imported when a recorder starts, not by replay

    return fm


_PROTO: dict[str, SchemaRef] = {}


def proto_schema(cls_name: str) -> SchemaRef:
    """The SDK's schema of ``foxglove.<cls_name>`` (its FileDescriptorSet)."""
    ref = _PROTO.get(cls_name)
    if ref is None:
        s = getattr(_fm(), cls_name).get_schema()
        ref = _PROTO[cls_name] = SchemaRef(s.name, s.encoding, bytes(s.data), "protobuf")
    return ref


_JSON: dict[msg.MsgType, SchemaRef] = {}


def json_schema(t: msg.MsgType) -> SchemaRef:
    ref = _JSON.get(t)
    if ref is None:
        ref = _JSON[t] = SchemaRef(f"servocell.{t.name}", "jsonschema", schema_bytes(t), "json")
    return ref


# --- what the recorded node specs tell ----------------------------------------------------------


def _matrix(v, shape: tuple[int, ...], what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.size != int(np.prod(shape)):
        raise ValueError(f"{what}: expected {'x'.join(map(str, shape))} numbers, got shape {a.shape}")
    a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: non-finite values")
    return a


@dataclass
class CellModel:
    """What the recording's metadata (``{"cell", "specs": [node specs]}``, cell/runtime/specs.py
    spec_to_dict) says about the camera and the task; None where it says nothing."""

    camera: str | None = None  # the tracker's camera
    task: str | None = None
    K: np.ndarray | None = None
    K_source: str | None = None  # "servo K" (calibrated) or "servo K_hat" (the points law's estimate)
    image_size: tuple[int, int] | None = None  # the tracker spec's (lines); frames carry their own
    desired_points: np.ndarray | None = None  # (n, 2) px
    desired_lines: np.ndarray | None = None  # (3, 3) (a, b, c) px
    desired_junction: np.ndarray | None = None
    epipolar: EpipolarLine | None = None
    s_star: float | None = None
    T_tcp_camera: np.ndarray | None = None
    notes: dict[str, str] = field(default_factory=dict)  # what is missing or could not be read, and why

    @classmethod
    def from_metadata(cls, meta: dict | None) -> CellModel:
        m = cls()
        specs = (meta or {}).get("specs") or []
        by_kind: dict[str, dict] = {}
        for s in specs if isinstance(specs, list) else []:
            if isinstance(s, dict) and isinstance(s.get("kind"), str):
                by_kind.setdefault(s["kind"], s)
        tracker, servo, arm = by_kind.get("tracker", {}), by_kind.get("servo", {}), by_kind.get("arm")
        m.camera = tracker.get("camera") or servo.get("camera")
        m.task = tracker.get("task") or servo.get("task")

        def read(name: str, fn) -> None:
            try:
                fn()
            except (TypeError, ValueError, KeyError) as exc:
                m.notes[name] = f"not used: {exc}"
                log.warning("recording: the node specs' %s cannot be drawn in Foxglove: %s", name, exc)

        def camera_matrix() -> None:
            for k in ("K", "K_hat"):
                if servo.get(k) is not None:
                    m.K, m.K_source = _matrix(servo[k], (3, 3), f"servo spec {k}"), f"servo {k}"
                    return
            m.notes["camera_model"] = "no camera matrix in the node specs: no /camera/<cam>/calibration"

        def image_size() -> None:
            if tracker.get("image_size") is not None:
                w, h = (int(x) for x in tracker["image_size"])
                m.image_size = (w, h)

        def desired_points() -> None:
            d = servo.get("desired") if servo.get("desired") is not None else tracker.get("desired")
            if d is not None:
                a = np.asarray(d, dtype=float)
                if a.ndim != 2 or a.shape[1] != 2 or not np.all(np.isfinite(a)):
                    raise ValueError(f"desired marks: expected n x 2 finite pixels, got shape {a.shape}")
                m.desired_points = a

        def desired_lines() -> None:
            if servo.get("h_bar_star") is None:
                return
            if m.K is None:
                raise ValueError("h_bar_star without a camera matrix")
            h = _matrix(servo["h_bar_star"], (3, 3), "servo spec h_bar_star")
            m.desired_lines = np.array([image_line_from_normal(row, m.K) for row in h], dtype=float)
            m.desired_junction = junction_from_lines(m.desired_lines)

        def epipolar() -> None:
            if tracker.get("epipolar_line") is not None:
                m.epipolar = EpipolarLine(tracker["epipolar_line"])  # as the tracker node builds it
            if servo.get("s_star") is not None:
                s = float(servo["s_star"])
                if not math.isfinite(s):
                    raise ValueError(f"s_star {s}")
                m.s_star = s

        def hand_eye() -> None:
            if arm is None:
                m.notes["hand_eye"] = ("no arm node spec in the metadata (servocell run records the tracker and "
                                       "servo specs only, servocell record none): /tf has base -> tcp, not "
                                       "tcp -> camera")
                return
            T = (arm.get("arm_spec") or {}).get("T_tcp_camera")
            if T is None:
                m.notes["hand_eye"] = "the arm node spec has no T_tcp_camera: /tf has base -> tcp only"
                return
            m.T_tcp_camera = _matrix(T, (4, 4), "arm spec T_tcp_camera")

        read("camera matrix", camera_matrix)
        read("image size", image_size)
        read("desired marks", desired_points)
        read("desired lines", desired_lines)
        read("laser epipolar line", epipolar)
        read("hand-eye", hand_eye)
        if not m.camera:
            m.notes["camera"] = "no tracker spec in the metadata: nothing desired is drawn"
        return m

    def summary(self) -> dict[str, str]:
        """The MCAP metadata record ``servocell.foxglove`` (string values)."""
        out = {"camera": self.camera or "", "task": self.task or "",
               "camera_model": (f"{self.K_source}; no distortion recorded (plumb_bob, zeros)" if self.K is not None
                                else self.notes.get("camera_model", "none")),
               "hand_eye": "tcp -> camera from the arm node spec's T_tcp_camera" if self.T_tcp_camera is not None
               else self.notes.get("hand_eye", "none"),
               "desired": ", ".join(n for n, v in (("marks", self.desired_points), ("lines", self.desired_lines),
                                                  ("spot", self.s_star)) if v is not None) or "none",
               "epipolar_line": "yes" if self.epipolar is not None else "no"}
        out.update({f"note:{k}": v for k, v in self.notes.items() if k not in ("camera_model", "hand_eye")})
        return out


# --- geometry helpers ----------------------------------------------------------------------------


def quaternion_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (the largest of the four
    candidate divisors, for accuracy near 180 degrees)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = np.asarray(R, dtype=float)[:3, :3].tolist()
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 1e-300))
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 1e-300))
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 1e-300))
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return x / n, y / n, z / n, w / n


def clip_line(line, width: int, height: int) -> np.ndarray | None:
    """The part of the image line (a, b, c) inside [0, width-1] x [0, height-1]: 2 x 2 px, or None."""
    a, b, c = (float(v) for v in line)
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)) or (a == 0.0 and b == 0.0):
        return None
    xm, ym = width - 1.0, height - 1.0
    pts = []
    if abs(b) > 1e-12:
        for x in (0.0, xm):
            y = -(a * x + c) / b
            if -1e-9 <= y <= ym + 1e-9:
                pts.append((x, min(max(y, 0.0), ym)))
    if abs(a) > 1e-12:
        for y in (0.0, ym):
            x = -(b * y + c) / a
            if -1e-9 <= x <= xm + 1e-9:
                pts.append((min(max(x, 0.0), xm), y))
    if len(pts) < 2:
        return None
    p = np.array(pts)
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    return None if d[i, j] < 1e-9 else p[[i, j]]


# --- the derived messages ------------------------------------------------------------------------

_TRACKED = (0.2, 1.0, 0.3, 1.0)
_DESIRED = (1.0, 0.25, 0.25, 1.0)
_ERROR = (1.0, 0.85, 0.1, 0.9)
_EPIPOLAR = (0.2, 0.8, 1.0, 0.7)
_SPOT = (1.0, 0.2, 1.0, 1.0)
_TEXT = (1.0, 1.0, 1.0, 1.0)
_TEXT_BG = (0.0, 0.0, 0.0, 0.6)


class FoxgloveChannels:
    """Derives, from one decoded bus message, the messages of the Foxglove channels and the JSON side
    channel: a list of (topic, SchemaRef, payload). Stateless but for the frame sizes it has seen
    (to clip lines to the image) and the clock offset."""

    def __init__(self, cell: str, metadata: dict | None = None, clock_offset_ns: int | None = None) -> None:
        self.cell = cell
        self.model = CellModel.from_metadata(metadata)
        self.offset_ns = (time.time_ns() - time.monotonic_ns()) if clock_offset_ns is None else int(clock_offset_ns)
        self._routes: dict[str, Route | None] = {}
        self._sizes: dict[str, tuple[int, int]] = {}
        self.mismatched = 0  # messages of another type than their key carries: raw only
        fm = _fm()
        self._fm = fm
        self._colors = {c: fm.Color(r=c[0], g=c[1], b=c[2], a=c[3])
                        for c in (_TRACKED, _DESIRED, _ERROR, _EPIPOLAR, _SPOT, _TEXT, _TEXT_BG)}
        self._tags: dict[str, list] = {}
        # what is drawn on every annotation message of the task's camera, made once
        mdl = self.model
        self._desired_marks = None if mdl.desired_points is None else self._point2s(mdl.desired_points)
        self._calib = None if mdl.K is None else {  # no distortion recorded: plumb_bob with zeros; P = [K | 0]
            "distortion_model": "plumb_bob", "D": [0.0] * 5, "K": mdl.K.reshape(9).tolist(),
            "R": np.eye(3).reshape(9).tolist(), "P": np.hstack([mdl.K, np.zeros((3, 1))]).reshape(12).tolist()}

    # timestamps
    def timestamp(self, stamp_ns: int):
        t = max(0, int(stamp_ns) + self.offset_ns)
        return self._fm.Timestamp(sec=t // 1_000_000_000, nsec=t % 1_000_000_000)

    def route(self, key: str) -> Route | None:
        if key not in self._routes:
            self._routes[key] = route(self.cell, key)
        return self._routes[key]

    def derive(self, key: str, m: msg.Message) -> list[tuple[str, SchemaRef, bytes]]:
        r = self.route(key)
        if r is None:
            return []
        t = m.header.type
        if r.expected is not None and t is not r.expected:
            self.mismatched += 1
            return []
        out: list[tuple[str, SchemaRef, bytes]] = []
        if t is msg.MsgType.FRAME:
            if r.kind == "frame":
                out += self._frame(r.camera, m)
            return out
        out.append((r.json_topic, json_schema(t), encode_json_doc(json_doc(m, r))))
        if t is msg.MsgType.FEATURES:
            out.append((annotations_topic(r.camera), proto_schema("ImageAnnotations"), self._features(r.camera, m)))
        elif t is msg.MsgType.LINES:
            out.append((annotations_topic(r.camera), proto_schema("ImageAnnotations"), self._lines(r.camera, m)))
        elif t is msg.MsgType.ARM_STATE:
            out.append((TF_TOPIC, proto_schema("FrameTransforms"), self._tf(m)))
        return out

    # frames
    def _frame(self, cam: str, m: msg.Message) -> list[tuple[str, SchemaRef, bytes]]:
        fm, b = self._fm, m.body
        img = b.image
        h, w = img.shape[:2]
        ch = 1 if img.ndim == 2 else img.shape[2]
        self._sizes[cam] = (w, h)
        ts = self.timestamp(m.header.stamp_ns)
        out = [(image_topic(cam), proto_schema("RawImage"),
                fm.RawImage(timestamp=ts, frame_id=cam, width=w, height=h, encoding=b.encoding, step=w * ch,
                            data=img.tobytes()).encode())]
        if self._calib is not None and cam == self.model.camera:
            out.append((calibration_topic(cam), proto_schema("CameraCalibration"),
                        fm.CameraCalibration(timestamp=ts, frame_id=cam, width=w, height=h, **self._calib).encode()))
        return out

    # annotations
    def _size(self, cam: str) -> tuple[int, int]:
        return self._sizes.get(cam) or self.model.image_size or (640, 480)

    def _point2s(self, pts) -> list:
        P2 = self._fm.Point2
        return [P2(x=x, y=y) for x, y in np.asarray(pts, dtype=float).reshape(-1, 2).tolist()]

    def _points(self, name: str, kind, pts, color, thickness: float, ts):
        """A points annotation; ``pts``: n x 2 pixels, or a list of Point2 already made (the desired ones)."""
        fm = self._fm
        points = pts if isinstance(pts, list) and (not pts or isinstance(pts[0], fm.Point2)) else self._point2s(pts)
        tag = self._tags.get(name)
        if tag is None:
            tag = self._tags[name] = [fm.KeyValuePair(key="name", value=name)]
        return fm.PointsAnnotation(timestamp=ts, type=kind, points=points, outline_color=self._colors[color],
                                   fill_color=self._colors[color], thickness=thickness, metadata=tag)

    def _text(self, text: str, ts):
        fm = self._fm
        return fm.TextAnnotation(timestamp=ts, position=fm.Point2(x=8.0, y=8.0), text=text, font_size=14.0,
                                 text_color=self._colors[_TEXT], background_color=self._colors[_TEXT_BG],
                                 metadata=[fm.KeyValuePair(key="name", value="status")])

    def _features(self, cam: str, m: msg.Message) -> bytes:
        fm, b = self._fm, m.body
        P = self._fm.PointsAnnotationType
        ts = self.timestamp(m.header.stamp_ns)
        P2 = fm.Point2
        rows = np.asarray(b.points, float).reshape(-1, 2).tolist()
        seen = [i for i, (x, y) in enumerate(rows) if math.isfinite(x) and math.isfinite(y)]
        tracked = [P2(x=rows[i][0], y=rows[i][1]) for i in seen]
        anns = []
        desired = self._desired_marks if cam == self.model.camera else None
        if desired is not None:
            anns.append(self._points("desired", P.Points, desired, _DESIRED, 7.0, ts))
            if len(desired) == len(rows) and seen:
                pairs = [q for i, p in zip(seen, tracked) for q in (p, desired[i])]
                anns.append(self._points("error", P.LineList, pairs, _ERROR, 1.5, ts))
        anns.append(self._points("tracked", P.Points, tracked, _TRACKED, 6.0, ts))
        status = (f"{len(seen)}/{len(rows)} marks" if b.status is msg.FeatureStatus.TRACKING
                  else f"tracker {b.status.name.lower().replace('_', ' ')}")
        text = self._text(f"frame {b.frame_seq}: {status}", ts)
        return fm.ImageAnnotations(timestamp=ts, points=anns, texts=[text]).encode()

    def _lines(self, cam: str, m: msg.Message) -> bytes:
        fm, b = self._fm, m.body
        P = self._fm.PointsAnnotationType
        ts = self.timestamp(m.header.stamp_ns)
        w, h = self._size(cam)
        mine = cam == self.model.camera
        anns = []
        epi = self.model.epipolar if mine else None
        if epi is not None:
            seg = clip_line(epi.line, w, h)
            if seg is not None:
                anns.append(self._points("epipolar", P.LineStrip, seg, _EPIPOLAR, 1.0, ts))
        if mine and self.model.desired_lines is not None:
            segs = [s for s in (clip_line(l, w, h) for l in self.model.desired_lines) if s is not None]
            if segs:
                anns.append(self._points("desired_lines", P.LineList, np.vstack(segs), _DESIRED, 1.0, ts))
            if self.model.desired_junction is not None:
                anns.append(self._points("desired_junction", P.Points, [self.model.desired_junction], _DESIRED, 8.0,
                                         ts))
        if epi is not None and self.model.s_star is not None:
            anns.append(self._points("desired_spot", P.Points, [epi.point(self.model.s_star)], _DESIRED, 9.0, ts))
        J, E = np.asarray(b.junction, float), np.asarray(b.ends, float).reshape(3, 2)
        if np.all(np.isfinite(J)) and np.all(np.isfinite(E)):
            anns.append(self._points("tracked_edges", P.LineList, np.vstack([np.vstack([J, e]) for e in E]),
                                     _TRACKED, 2.0, ts))
            anns.append(self._points("junction", P.Points, [J], _TRACKED, 7.0, ts))
        spot = ""
        if b.laser_s is not None:
            spot = f", spot s={b.laser_s:.1f} px ({b.laser_confidence:.2f})"
            if epi is not None:
                anns.append(self._points("spot", P.Points, [epi.point(b.laser_s)], _SPOT, 8.0, ts))
        status = b.status.name.lower().replace("_", " ") + (f": {b.reason}" if b.reason else "") + spot
        text = self._text(f"frame {b.frame_seq}: {status}", ts)
        return fm.ImageAnnotations(timestamp=ts, points=anns, texts=[text]).encode()

    # transforms
    def _transform(self, parent: str, child: str, T: np.ndarray, ts):
        fm = self._fm
        x, y, z, w = quaternion_xyzw(T)
        tx, ty, tz = T[:3, 3].tolist()
        return fm.FrameTransform(timestamp=ts, parent_frame_id=parent, child_frame_id=child,
                                 translation=fm.Vector3(x=tx, y=ty, z=tz), rotation=fm.Quaternion(x=x, y=y, z=z, w=w))

    def _tf(self, m: msg.Message) -> bytes:
        ts = self.timestamp(m.header.stamp_ns)
        tfs = [self._transform(BASE_FRAME, TCP_FRAME, m.body.T_base_tcp, ts)]
        if self.model.T_tcp_camera is not None and self.model.camera:
            tfs.append(self._transform(TCP_FRAME, self.model.camera, self.model.T_tcp_camera, ts))
        return self._fm.FrameTransforms(transforms=tfs).encode()


# --- the layout ----------------------------------------------------------------------------------

LAYOUT_FILE = "foxglove-layout.json"  # in deploy/ (package data: servocell.cell.config.SHIPPED_CONFIG_DIR)


def foxglove_layout(camera: str = "cam0") -> dict:
    """A Foxglove layout (the JSON the app's Layouts menu exports and imports: ``configById`` +
    ``layout``) for a recording of a cell whose camera is ``camera``: the image with its annotations
    (synchronised: the features drawn are the frame's), the 3D view of base / tcp / camera from /tf,
    plots of the task error, of the camera twist and of the latency. The panels' configurations are
    built with the SDK's layout classes (foxglove.layouts), so their keys are the panels' own."""
    import foxglove.layouts as fl

    def cfg(c) -> dict:
        return json.loads(c.to_json())

    def series(path: str, label: str) -> fl.PlotSeries:
        return fl.PlotSeries(value=path, label=label, enabled=True, timestamp_method="receiveTime")

    image = fl.ImageConfig(
        synchronize=True,
        image_mode=fl.ImageModeConfig(
            image_topic=image_topic(camera), calibration_topic=calibration_topic(camera),
            annotations={annotations_topic(camera): fl.ImageAnnotationSettings(visible=True)}))
    three_d = fl.ThreeDeeConfig(
        follow_tf=BASE_FRAME,
        layers={"grid": fl.BaseRendererGridLayerSettings(visible=True, frame_id=BASE_FRAME, size=2.0, divisions=20)},
        transforms={f"frame:{f}": fl.BaseRendererLayerSettingsTransform(visible=True)
                    for f in (BASE_FRAME, TCP_FRAME, camera)},
        camera_state=fl.ThreeDeeCameraState(distance=2.0, perspective=True, phi=60.0, target_offset=(0.0, 0.0, 0.0)))
    error = fl.PlotConfig(paths=[series("/arm/cmd.error_norm", "task error (points: px, lines: deg)"),
                                 series("/health/servo.info.averaged_error_px", "points: averaged (px)"),
                                 series("/health/servo.info.laser_error_px", "lines: spot (px)")],
                          show_legend=True, x_axis_val="timestamp", y_axis_label="task error")
    twist = fl.PlotConfig(paths=[series(f"/arm/cmd.twist[{i}]", n) for i, n in
                                 enumerate(("vx m/s", "vy m/s", "vz m/s", "wx rad/s", "wy rad/s", "wz rad/s"))],
                          show_legend=True, x_axis_val="timestamp")
    latency = fl.PlotConfig(paths=[series("/health/arm.info.latency.p50_ms", "capture -> arm p50 (ms)"),
                                   series("/health/arm.info.latency.p99_ms", "p99 (ms)")],
                            show_legend=True, x_axis_val="timestamp", y_axis_label="ms")
    ids = {"image": "Image!servocell-image", "3d": "3D!servocell-frames", "error": "Plot!servocell-error",
           "twist": "Plot!servocell-twist", "latency": "Plot!servocell-latency"}
    return {
        "configById": {ids["image"]: cfg(image), ids["3d"]: cfg(three_d), ids["error"]: cfg(error),
                       ids["twist"]: cfg(twist), ids["latency"]: cfg(latency)},
        "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
        "layout": {"direction": "row", "splitPercentage": 55, "first": ids["image"],
                   "second": {"direction": "column", "splitPercentage": 40, "first": ids["3d"],
                              "second": {"direction": "column", "splitPercentage": 36, "first": ids["error"],
                                         "second": {"direction": "column", "splitPercentage": 60,
                                                    "first": ids["twist"], "second": ids["latency"]}}}},
    }


def layout_json(camera: str = "cam0") -> str:
    return json.dumps(foxglove_layout(camera), indent=2, sort_keys=True) + "\n"


def layout_topics(layout: dict) -> set[str]:
    """The topics a layout names (image, calibration, annotations, plot paths' topics)."""
    out: set[str] = set()
    for c in layout["configById"].values():
        im = c.get("imageMode") or {}
        out |= {t for t in (im.get("imageTopic"), im.get("calibrationTopic")) if t}
        out |= set(im.get("annotations") or {})
        for p in c.get("paths") or []:
            out.add(p["value"].split(".", 1)[0])
    return out

