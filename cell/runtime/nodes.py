"""The cell's nodes: camera, tracker, servo core, arm, laser, over Zenoh (cell/runtime/bus.py, cell/runtime/messages.py).

Each node is built from a picklable spec ``{"kind": ..., **params}`` by :func:`build_node` and run
by :func:`run_node` until a stop event is set, either in a process of its own (started with the
``spawn`` method: :func:`node_main`) or in a thread of the caller's process (tests). Every node:

- declares a liveliness token ``.../alive/<node>`` and publishes ``.../health/<node>`` (JSON, 5 Hz):
  state, reason, counters (received, malformed, published), loop figures (rate, period jitter,
  deadline misses) and node-specific fields;
- drops, counts and logs a malformed or wrong-version message; it never crashes on one.

Safety (the arm node is the last line of defence, whatever the servo core does):

- servo core: runs once per features message, and at least every ``period`` s; a features message
  older than ``max_feature_age_s`` (capture time to now), no features for that long, an operator
  state other than running, or a law that stops -> a zero twist with the reason;
- arm node: its own fixed-rate loop (``rate_hz``, 125 by default) streams the newest twist to the
  Arm; it stops the arm (``Arm.stop()``, once per episode) when the twist is older than
  ``max_data_age_s`` measured from the *camera capture* the twist was computed from, or arrived
  more than ``twist_timeout_s`` ago, or the cell is not running; STOP from the operator stops the arm
  at once from the subscriber callback and latches: only a later ARM re-arms (stop always wins).
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import socket
import threading
import time

import numpy as np

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import BusConfig, Keys, Latest, command_publisher, data_publisher, frame_publisher, open_session, put, sent_ns

log = logging.getLogger("servocell.nodes")

HEALTH_PERIOD_S = 0.2


# --- loop figures ------------------------------------------------------------------------------


class LoopStats:
    """Periods of a loop (rolling), deadline misses, processing times."""

    def __init__(self, period_s: float | None, keep: int = 4000) -> None:
        self.period_s = period_s
        self.periods = collections.deque(maxlen=keep)
        self.busy = collections.deque(maxlen=keep)
        self.misses = 0
        self.iterations = 0
        self._last = None

    def tick(self, t_ns: int) -> None:
        if self._last is not None:
            self.periods.append((t_ns - self._last) * 1e-9)
        self._last = t_ns
        self.iterations += 1

    def done(self, busy_s: float, budget_s: float | None = None) -> None:
        self.busy.append(busy_s)
        b = budget_s if budget_s is not None else self.period_s
        if b is not None and busy_s > b:
            self.misses += 1

    def summary(self) -> dict:
        p = np.array(self.periods)
        b = np.array(self.busy)
        out = {"iterations": self.iterations, "deadline_misses": self.misses}
        if p.size:
            out.update(rate_hz=float(1.0 / p.mean()) if p.mean() > 0 else 0.0, period_mean_ms=float(p.mean() * 1e3),
                       jitter_ms=float(p.std() * 1e3), period_max_ms=float(p.max() * 1e3))
        if b.size:
            out.update(busy_mean_ms=float(b.mean() * 1e3), busy_p99_ms=float(np.percentile(b, 99) * 1e3))
        return out


class RateLoop:
    """Sleep until the next deadline of a fixed-rate loop. An iteration that starts more than half a
    period after its deadline is a deadline miss (the schedule is then re-based: no burst of
    catch-up iterations)."""

    def __init__(self, rate_hz: float, stats: LoopStats) -> None:
        self.period_ns = int(1e9 / rate_hz)
        self.stats = stats
        self.next_ns = time.monotonic_ns()

    def wait(self, stop: threading.Event) -> bool:
        now = time.monotonic_ns()
        self.next_ns += self.period_ns
        if now > self.next_ns:
            if now - self.next_ns > self.period_ns // 2:
                self.stats.misses += 1
                self.next_ns = now
        else:
            stop.wait((self.next_ns - now) * 1e-9)
        self.stats.tick(time.monotonic_ns())
        return not stop.is_set()


def percentiles_ms(values_ns) -> dict:
    a = np.asarray(values_ns, dtype=float) * 1e-6
    if a.size == 0:
        return {"count": 0}
    return {"count": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()), "mean_ms": float(a.mean())}


# --- the node base ------------------------------------------------------------------------------


PROCESS_PRIORITY = "normal (in the caller's process)"  # node_main raises it for a spawned node


class Node:
    kind = "node"

    def __init__(self, name: str, keys: Keys, session) -> None:
        self.name = name
        self.keys = keys
        self.session = session
        self.counters = collections.Counter()
        self.state = "starting"
        self.reason = ""
        self.stats = LoopStats(None)
        self._health_pub = data_publisher(session, keys.health(name))
        self._health_seq = 0
        self._next_health = 0.0
        self._token = session.liveliness().declare_token(keys.alive(name))
        self._subs = []
        self._pubs_seq = collections.Counter()
        self._malformed_logged = 0

    # messages
    def decode(self, data: bytes, expect: msg.MsgType, key: str):
        try:
            m = msg.decode(data, expect)
        except msg.MessageError as exc:
            self.counters["malformed"] += 1
            self.counters[f"malformed:{key.rsplit('/', 1)[-1]}"] += 1
            if self._malformed_logged < 5 or self.counters["malformed"] % 100 == 0:
                log.warning("%s: dropped a malformed message on %s: %s", self.name, key, exc)
                self._malformed_logged += 1
            self.last_malformed = f"{key}: {exc}"
            return None
        self.counters["received"] += 1
        return m

    def next_seq(self, key: str) -> int:
        self._pubs_seq[key] += 1
        return self._pubs_seq[key]

    def subscribe(self, key: str, callback) -> None:
        self._subs.append(self.session.declare_subscriber(key, callback))

    # health
    def health(self) -> dict:
        return {"node": self.name, "kind": self.kind, "state": self.state, "reason": self.reason,
                "priority": PROCESS_PRIORITY, "counters": dict(self.counters), "loop": self.stats.summary(),
                "last_malformed": getattr(self, "last_malformed", "")}

    def maybe_health(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now >= self._next_health:
            self._next_health = now + HEALTH_PERIOD_S
            self._health_seq += 1
            with contextlib.suppress(Exception):
                self._health_pub.put(msg.encode_health(self._health_seq, time.monotonic_ns(), self.health()))

    def run(self, stop: threading.Event) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        self.state = "closed"
        self.maybe_health(force=True)
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        with contextlib.suppress(Exception):
            self._token.undeclare()


class OperatorState:
    """The cell's operator state as each node sees it: idle -> (ARM) running <-> (PAUSE/RESUME)
    paused; STOP -> stopped, latched until the next ARM. Stop always wins: a RESUME after a STOP does
    nothing, and a STOP is applied whatever the order of other commands."""

    def __init__(self) -> None:
        self.value = "idle"
        self.reason = "not armed yet"
        self.armed_ns = 0
        self.stop_stamp_ns = -1  # capture stamp of the newest STOP applied
        self.lock = threading.Lock()

    def apply(self, command: msg.OperatorCommand, reason: str = "", stamp_ns: int | None = None) -> str:
        """Apply a command issued at ``stamp_ns`` (monotonic ns; now if None). An ARM issued before
        the newest STOP is ignored: a repeated or delayed ARM can never undo a STOP."""
        stamp = time.monotonic_ns() if stamp_ns is None else int(stamp_ns)
        with self.lock:
            if command is msg.OperatorCommand.STOP:
                self.value, self.reason = "stopped", reason or "operator stop"
                self.stop_stamp_ns = max(self.stop_stamp_ns, stamp)
            elif command is msg.OperatorCommand.ARM:
                if stamp <= self.stop_stamp_ns:
                    return self.value  # older than the STOP it would undo
                self.value, self.reason, self.armed_ns = "running", "", time.monotonic_ns()
            elif command is msg.OperatorCommand.PAUSE and self.value == "running":
                self.value, self.reason = "paused", reason or "operator pause"
            elif command is msg.OperatorCommand.RESUME and self.value == "paused":
                self.value, self.reason = "running", ""
            return self.value


# --- camera ---------------------------------------------------------------------------------------


class SimCellCamera:
    """The synthetic camera of the simulated cell, on the real arm's motion: before each frame it
    reads the UR controller emulator's true TCP pose through its control channel (``state``), puts
    the simulated world's flange there (the emulator has no tool offset: TCP = flange) and renders.
    The frame is stamped with the monotonic time of that pose reading. The laser spot is drawn while
    the laser firmware emulator's beam is on (``laser_link``: sim.laser.LaserBeamLink's file; without
    one the scenario's laser stays as the scenario sets it). Implements drivers.interfaces.Camera."""

    needs_pacing = True

    def __init__(self, scenario: str, emulator_host: str, control_port: int = 30100, name: str = "cam0",
                 overrides: dict | None = None, seed: int | None = None, laser_link: str | None = None) -> None:
        from servocell.sim.scenario import build_world

        ov = {"camera": {"timestamps": "monotonic"}}
        if overrides:
            ov.update(overrides)
        self.world = build_world(scenario, ov, seed=seed, auto_advance=False, record_history=False)
        self.name = name
        self.fps = self.world.camera.fps if hasattr(self.world.camera, "fps") else 60.0
        self._addr = (emulator_host, control_port)
        self._sock = None
        self._file = None
        self._beam = None
        if laser_link is not None:
            from servocell.sim.laser import LaserBeamLink

            self._beam = LaserBeamLink(laser_link)

    @property
    def intrinsics(self):
        return self.world.camera.intrinsics

    def start(self) -> None:
        self._sock = socket.create_connection(self._addr, timeout=2.0)
        self._file = self._sock.makefile("rwb")

    def stop(self) -> None:
        with contextlib.suppress(OSError):
            if self._sock is not None:
                self._sock.close()
        self._sock = None
        if self._beam is not None:
            self._beam.close()
            self._beam = None

    def true_T_base_tcp(self) -> np.ndarray:
        self._file.write(b"state\n")
        self._file.flush()
        line = self._file.readline()
        if not line:
            raise ConnectionError("emulator control channel closed")
        return np.array(json.loads(line)["T_base_tcp"], float)

    def read(self, timeout_s: float = 1.0):
        from servocell.drivers.interfaces import Frame

        T = self.true_T_base_tcp()
        stamp = time.monotonic_ns()
        self.world.arm.set_pose(T)
        if self._beam is not None and self.world.laser is not None:
            (self.world.laser.on if self._beam.is_on else self.world.laser.off)()
        f = self.world.render()
        return Frame(f.image, stamp, f.frame_id, self.name, f.encoding)


class ReplayCamera:
    """Frames given in advance (a list of images), served at ``fps``, stamped now (bench, tests)."""

    needs_pacing = True

    def __init__(self, images, fps: float = 60.0, name: str = "cam0") -> None:
        self.images = images
        self.fps = fps
        self.name = name
        self._i = 0
        self._k = 0
        self.playing = False  # holds the first image until the cell runs (set by the camera node)

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    @property
    def intrinsics(self):
        raise AttributeError("no intrinsics")

    def read(self, timeout_s: float = 1.0):
        from servocell.drivers.interfaces import Frame

        img = np.asarray(self.images[self._k % len(self.images)])
        if self.playing:
            self._k += 1
        self._i += 1
        return Frame(img, time.monotonic_ns(), self._i, self.name, "mono8" if img.ndim == 2 else "bgr8")


def make_camera(spec: dict):
    kind = spec["camera"]
    if kind == "sim":
        return SimCellCamera(spec["scenario"], spec["emulator_host"], spec.get("control_port", 30100),
                             spec.get("name", "cam0"), spec.get("overrides"), spec.get("seed"), spec.get("laser_link"))
    if kind == "replay":
        images = spec.get("images")
        if images is None:
            images = np.load(spec["images_path"], mmap_mode="r")
        return ReplayCamera(images, spec.get("fps", 60.0), spec.get("name", "cam0"))
    if kind == "usb":
        from servocell.drivers.usb_camera import USBCamera

        return USBCamera(spec["source"], name=spec.get("name", "cam0"), width=spec.get("width"),
                         height=spec.get("height"), fps=spec.get("fps"), encoding=spec.get("encoding", "mono8"),
                         intrinsics=spec.get("intrinsics"), pace=spec.get("pace", True))  # a file plays at fps
    if kind == "oak":
        from servocell.drivers.oak_camera import OakCamera

        return OakCamera(name=spec.get("name", "cam0"), socket=spec.get("socket", "CAM_A"),
                         width=spec.get("width", 640), height=spec.get("height", 480), fps=spec.get("fps", 60.0),
                         encoding=spec.get("encoding", "mono8"), device_id=spec.get("device_id"))
    raise ValueError(f"unknown camera kind {kind!r}")


class CameraNode(Node):
    """Reads a Camera and publishes its frames (newest-wins, DROP) on .../camera/<name>/frame."""

    kind = "camera"

    def __init__(self, name, keys, session, camera_spec: dict, rate_hz: float | None = None) -> None:
        super().__init__(name, keys, session)
        self.camera_name = camera_spec.get("name", "cam0")
        self.cam = make_camera(camera_spec)
        self.rate_hz = rate_hz or getattr(self.cam, "fps", None) or 60.0
        self.key = keys.frame(self.camera_name)
        self.pub = frame_publisher(session, self.key)
        self.stats = LoopStats(1.0 / self.rate_hz)
        self.op = OperatorState()
        self.subscribe(keys.operator, self._on_operator)

    def _on_operator(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.OPERATOR, self.keys.operator)
        if m is not None:
            v = self.op.apply(m.body.command, m.body.reason, m.header.stamp_ns)
            if hasattr(self.cam, "playing"):
                self.cam.playing = v == "running"

    def run(self, stop: threading.Event) -> None:
        self.cam.start()
        self.state = "running"
        loop = RateLoop(self.rate_hz, self.stats) if getattr(self.cam, "needs_pacing", False) else None
        try:
            while not stop.is_set():
                if loop is not None:
                    if not loop.wait(stop):
                        break
                t0 = time.perf_counter()
                try:
                    f = self.cam.read(0.5)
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
                put(self.pub, msg.encode_frame(self.next_seq(self.key), f.timestamp_ns, f.image, f.frame_id, f.encoding))
                self.counters["published"] += 1
                self.stats.done(time.perf_counter() - t0)
                self.maybe_health()
        finally:
            with contextlib.suppress(Exception):
                self.cam.stop()


# --- tracker --------------------------------------------------------------------------------------


class TrackerNode(Node):
    """Frames -> blobs -> taught marks (tracking.marks) -> .../camera/<name>/features.

    desired: the taught marks (n, 2). start_points: their positions in the first frame (from the
    teach / move-away procedure); without them the first frame is matched statically (match_marks)."""

    kind = "tracker"

    def __init__(self, name, keys, session, camera: str = "cam0", desired=None, start_points=None,
                 gate_px: float = 12.0, frame_budget_s: float = 1 / 60) -> None:
        from servocell.tracking.marks import MarkTracker

        self._init_io(name, keys, session, camera, keys.features(camera), frame_budget_s)
        self.tracker = MarkTracker(np.asarray(desired, float), gate_px=gate_px)
        if start_points is not None:
            self.tracker.start_at(np.asarray(start_points, float))

    def _init_io(self, name, keys, session, camera: str, key_out: str, frame_budget_s: float) -> None:
        super().__init__(name, keys, session)
        self.frames = Latest()
        self.key_in = keys.frame(camera)
        self.key_out = key_out
        self.subscribe(self.key_in, self.frames)
        self.pub = data_publisher(session, self.key_out)
        self.budget = frame_budget_s
        self.stats = LoopStats(frame_budget_s)

    def track(self, img: np.ndarray, m) -> bytes:
        """One frame (mono8) -> the encoded message to publish."""
        from servocell.tracking.blobs import detect_blobs
        from servocell.tracking.marks import MatchError

        blobs = detect_blobs(img).centroids
        status = 0
        if not self.tracker.initialised:
            try:
                self.tracker.initialise(blobs)
                pts = self.tracker.points.copy()
            except MatchError as exc:
                self.reason = f"initial matching failed: {exc}"
                pts, status = np.full(self.tracker.desired.shape, np.nan), 1
        else:
            st = self.tracker.update(blobs)
            pts = st.points
            if st.lost:
                self.counters["lost_events"] += len(st.lost)
        return msg.encode_features(self.next_seq(self.key_out), m.header.stamp_ns, pts, m.header.seq, status)

    def run(self, stop: threading.Event) -> None:
        self.state = "running"
        while not stop.is_set():
            got = self.frames.take(0.05)
            self.maybe_health()
            if got is None:
                continue
            m = self.decode(got[0], msg.MsgType.FRAME, self.key_in)
            if m is None:
                continue
            t0 = time.perf_counter()
            self.stats.tick(time.monotonic_ns())
            img = m.body.image
            if m.body.encoding == "bgr8" and self.gray_input:
                import cv2

                img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            put(self.pub, self.track(img, m))
            self.counters["published"] += 1
            self.counters["frames_overwritten"] = self.frames.overwritten
            self.stats.done(time.perf_counter() - t0)

    gray_input = True

    def health(self) -> dict:
        h = super().health()
        h["hop"] = {self.key_in: percentiles_ms(self.frames.hops)}
        return h


class LinesTrackerNode(TrackerNode):
    """Frames -> the trihedron's three edges and junction (tracking.lines, moving edges) and the laser
    spot on its epipolar band (tracking.laser_spot) -> .../camera/<name>/lines.

    junction_px, ends_px: where the edges are in the first frame (the operator's clicks, or the end of
    the teach / move-away procedure); the tracker locks on them on the first frame. epipolar_line:
    the laser's image line (a calibration, ``servocell calibrate laser-line``); None: no laser."""

    kind = "tracker"
    gray_input = False  # the spot detector reads the red channel of a colour frame

    def __init__(self, name, keys, session, camera: str = "cam0", junction_px=None, ends_px=None,
                 epipolar_line=None, image_size=(640, 480), frame_budget_s: float = 1 / 60) -> None:
        from servocell.tracking.laser_spot import EpipolarLine, LaserSpotDetector, SpotTracker
        from servocell.tracking.lines import TrihedronTracker

        self._init_io(name, keys, session, camera, keys.lines(camera), frame_budget_s)
        if junction_px is None or ends_px is None:
            raise ValueError("lines tracker: junction_px and ends_px (the edges in the first frame) are required")
        self.start = (np.asarray(junction_px, float).reshape(2), np.asarray(ends_px, float).reshape(3, 2))
        self.tracker = TrihedronTracker()
        self.initialised = False
        self.spot = None
        if epipolar_line is not None:
            self.spot = SpotTracker(LaserSpotDetector(EpipolarLine(epipolar_line), tuple(image_size)))
        self.spots_found = 0

    def track(self, img: np.ndarray, m) -> bytes:
        gray = img
        if img.ndim == 3:
            import cv2

            gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if not self.initialised:
            tr = self.tracker.initialise(gray, *self.start)
            self.initialised = tr.ok
        else:
            tr = self.tracker.update(gray)
        s, conf = None, 0.0
        if self.spot is not None:
            spot = self.spot.update(img)
            if spot.found:
                s, conf = spot.s, spot.confidence
                self.counters["spots"] += 1
            self.counters["spot_jumps_held"] = self.spot.rejected
        seq, stamp = self.next_seq(self.key_out), m.header.stamp_ns
        if not tr.ok:
            self.counters["lost_frames"] += 1
            self.reason = f"edges {'not locked' if not self.initialised else 'lost'}: {tr.reason}"
            nan = np.full(9, np.nan)
            return msg.encode_lines(seq, stamp, nan[:2], nan[:6], nan, s, conf, 1 if not self.initialised else 2,
                                    m.header.seq, self.reason)
        self.reason = ""
        return msg.encode_lines(seq, stamp, tr.junction, tr.ends, tr.lines, s, conf, 0, m.header.seq)


# --- servo core -------------------------------------------------------------------------------------


class ServoNode(Node):
    """Features -> 2 1/2 D law (servo.two_half_d) -> camera twist on .../arm/cmd (reliable, high priority)."""

    kind = "servo"
    msg_type = msg.MsgType.FEATURES

    def __init__(self, name, keys, session, camera: str = "cam0", desired=None, K_hat=None,
                 law: dict | None = None, max_feature_age_s: float = 0.05, rate_hz: float = 60.0) -> None:
        from servocell.servo.control import AdaptiveGain
        from servocell.servo.two_half_d import TwoHalfDConfig, TwoHalfDServo

        self._init_io(name, keys, session, keys.features(camera), max_feature_age_s, rate_hz)
        law = dict(law or {})
        gain = law.pop("gain", (0.8, 0.8, 1.0))
        self.law = TwoHalfDServo(np.asarray(desired, float), np.asarray(K_hat, float),
                                 TwoHalfDConfig(gain=AdaptiveGain(*gain), **law))
        self.error_px = float("nan")
        self.averaged_error_px = float("nan")  # the convergence criterion's (vectors averaged over frames)

    def _init_io(self, name, keys, session, key_in: str, max_feature_age_s: float, rate_hz: float) -> None:
        super().__init__(name, keys, session)
        self.max_age_ns = int(max_feature_age_s * 1e9)
        self.period_s = 1.0 / rate_hz
        self.features = Latest()
        self.key_in = key_in
        self.subscribe(self.key_in, self.features)
        self.op = OperatorState()
        self.subscribe(keys.operator, self._on_operator)
        self.pub = command_publisher(session, keys.arm_cmd)
        self.stats = LoopStats(self.period_s)
        self.last_data_ns = 0
        self.law_status = "idle"
        self.error_norm = float("nan")  # carried by the twist message
        self.converged = False
        self.zero_reasons = collections.Counter()

    def _on_operator(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.OPERATOR, self.keys.operator)
        if m is not None:
            prev = self.op.value
            v = self.op.apply(m.body.command, m.body.reason, m.header.stamp_ns)
            if v == "running" and prev != "running" and m.body.command is msg.OperatorCommand.ARM:
                self.on_arm()

    def on_arm(self) -> None:
        """A new ARM (not a RESUME): the task starts afresh."""

    def _publish(self, stamp_ns: int, twist, status: msg.TwistStatus, frame_seq: int, reason: str) -> None:
        put(self.pub, msg.encode_twist(self.next_seq(self.keys.arm_cmd), stamp_ns, twist, status, self.error_norm,
                                      frame_seq, reason))
        self.counters["published"] += 1
        if status is msg.TwistStatus.STOPPED:
            self.zero_reasons[reason.split(":")[0]] += 1

    def compute(self, m):
        """One fresh features message, the cell running -> a servo.control.Command (or None and a
        reason to stop)."""
        if m.body.status != 0 or m.body.points.shape != self.law.p_star.shape:
            return None, "tracker not initialised" if m.body.status else "features do not match the taught marks"
        cmd = self.law.step(m.body.points)
        self.error_px = self.error_norm = float(cmd.info.get("image_error_px", float("nan")))
        self.averaged_error_px = float(cmd.info.get("averaged_image_error_px", float("nan")))
        return cmd, ""

    def run(self, stop: threading.Event) -> None:
        from servocell.servo.control import LawStatus

        self.state = "running"
        while not stop.is_set():
            got = self.features.take(self.period_s)
            self.maybe_health()
            now = time.monotonic_ns()
            if got is None:
                if self.last_data_ns and now - self.last_data_ns > self.max_age_ns:
                    age = (now - self.last_data_ns) * 1e-6
                    self.reason = f"no fresh features for {age:.0f} ms"
                    self._publish(self.last_data_ns, np.zeros(6), msg.TwistStatus.STOPPED, 0, self.reason)
                continue
            m = self.decode(got[0], self.msg_type, self.key_in)
            if m is None:
                continue
            t0 = time.perf_counter()
            self.stats.tick(now)
            stamp = m.header.stamp_ns
            self.last_data_ns = max(self.last_data_ns, stamp)
            age = now - stamp
            op = self.op.value
            fseq = m.body.frame_seq
            if age > self.max_age_ns:
                self.reason = f"stale features: {age * 1e-6:.0f} ms old (limit {self.max_age_ns * 1e-6:.0f} ms)"
                self._publish(stamp, np.zeros(6), msg.TwistStatus.STOPPED, fseq, self.reason)
            elif op != "running":
                self.reason = f"cell {op}: {self.op.reason}"
                self._publish(stamp, np.zeros(6), msg.TwistStatus.STOPPED, fseq, self.reason)
            else:
                cmd, why = self.compute(m)
                if cmd is None:
                    self.reason = why
                    self._publish(stamp, np.zeros(6), msg.TwistStatus.STOPPED, fseq, self.reason)
                else:
                    self.law_status = cmd.status.value
                    self.converged = cmd.status is LawStatus.CONVERGED
                    if cmd.status is LawStatus.STOPPED:
                        self.reason = f"law stopped: {cmd.reason}"
                        self._publish(stamp, np.zeros(6), msg.TwistStatus.STOPPED, fseq, self.reason)
                    elif self.converged:
                        self.reason = "converged"
                        self._publish(stamp, np.zeros(6), msg.TwistStatus.CONVERGED, fseq, "converged")
                    else:
                        self.reason = ""
                        self._publish(stamp, cmd.twist, msg.TwistStatus.RUNNING, fseq, "")
            self.stats.done(time.perf_counter() - t0)

    def errors(self) -> dict:
        return {"error_px": self.error_px, "averaged_error_px": self.averaged_error_px}

    def error_text(self) -> str:
        return f"error {self.error_px:7.2f} px"

    def health(self) -> dict:
        h = super().health()
        h.update(operator=self.op.value, law_status=self.law_status, converged=self.converged,
                 zero_reasons=dict(self.zero_reasons), error_text=self.error_text(), **self.errors(),
                 hop={self.key_in: percentiles_ms(self.features.hops)})
        return h


class LinesServoNode(ServoNode):
    """Lines (.../camera/<name>/lines) -> u_i, h_bar_i from one image (servo.trihedron, section 4.4)
    -> the line law of [AEH01] with laser depth control (servo.line_laws: eqs. 43, 49 / 47, 53)
    -> camera twist on .../arm/cmd.

    u_star, h_bar_star, s_star, laser_k: what teaching at the goal gave (cell/sim_lines.teach_lines);
    K: the camera matrix (the paper's calibrated camera); law: servo.line_laws.LineLawConfig fields."""

    kind = "servo"
    msg_type = msg.MsgType.LINES

    def __init__(self, name, keys, session, camera: str = "cam0", u_star=None, h_bar_star=None, s_star=None,
                 laser_k=None, K=None, law: dict | None = None, concave: bool = True,
                 max_feature_age_s: float = 0.05, rate_hz: float = 60.0) -> None:
        from servocell.servo.line_laws import LineLawConfig, LineServo

        self._init_io(name, keys, session, keys.lines(camera), max_feature_age_s, rate_hz)
        cfg = LineLawConfig(laser_k=laser_k, **dict(law or {}))
        self.law = LineServo(np.asarray(u_star, float), np.asarray(h_bar_star, float), s_star, cfg)
        self.K = np.asarray(K, float)
        self.concave = concave
        self.last_errors = {"orientation_error_deg": float("nan"), "image_line_error": float("nan"),
                            "laser_error_px": float("nan")}
        self.phase = "idle"
        self.latched = ""  # the edges were lost while running: stopped until the next ARM
        self.pub_op = command_publisher(session, keys.operator, realtime=True)

    def on_arm(self) -> None:
        # phases, ramps and the convergence window start again; a lost track must be re-armed, since a
        # re-lock is not checked against the track it lost
        self.law.reset()
        self.latched = ""

    def compute(self, m):
        from servocell.servo.line_laws import LineFeatures
        from servocell.servo.trihedron import trihedron_orientations

        b = m.body
        if self.latched:
            return None, self.latched
        if b.status == 2:
            # the whole cell stops (an operator STOP with the reason), so that only a new ARM goes on
            self.latched = f"lines lost ({b.reason}): re-arm the cell to continue"
            self.op.apply(msg.OperatorCommand.STOP, self.latched)
            with contextlib.suppress(Exception):
                self.pub_op.put(msg.encode_operator(self.next_seq(self.keys.operator), time.monotonic_ns(),
                                                    msg.OperatorCommand.STOP, f"servo: {self.latched}"))
            return None, self.latched
        if b.status != 0:
            return None, f"lines not tracked: {b.reason}"
        o = trihedron_orientations(b.lines, b.junction, b.ends, self.K, self.concave)
        if not o.ok:
            return None, f"orientation: {o.reason}"
        f = LineFeatures(o.u, o.h_bar, o.u_l, laser_s=b.laser_s, laser_confidence=b.laser_confidence)
        cmd = self.law.step(f, m.header.stamp_ns)
        i = cmd.info
        self.last_errors = {"orientation_error_deg": float(i.get("orientation_error_deg", np.nan)),
                            "image_line_error": float(i.get("image_error", np.nan)),
                            "laser_error_px": float(i.get("laser_error_px", np.nan))}
        self.phase = i.get("phase", self.phase)
        self.error_norm = self.last_errors["orientation_error_deg"]
        return cmd, ""

    def errors(self) -> dict:
        return {**self.last_errors, "phase": self.phase}

    def error_text(self) -> str:
        e = self.last_errors
        return (f"{self.phase:11s} {e['orientation_error_deg']:6.2f} deg  lines {e['image_line_error']:.4f}  "
                f"spot {e['laser_error_px']:6.2f} px")


# --- arm ------------------------------------------------------------------------------------------


class NullArm:
    """An Arm that records what it is told (bench, tests)."""

    def __init__(self) -> None:
        from servocell.drivers.interfaces import ArmLimits

        self.limits = ArmLimits()
        self.sent = 0
        self.stops = 0

    def state(self):
        from servocell.drivers.interfaces import ArmState

        return ArmState(time.monotonic_ns(), np.eye(4))

    def enable(self, timeout_s: float = 10.0) -> bool:
        return True

    def speed_camera(self, twist, expires_ns: int | None = None) -> bool:
        self.sent += 1
        return True

    def stop(self) -> None:
        self.stops += 1

    def close(self) -> None:
        pass


def make_arm(spec: dict):
    if spec["arm"] == "null":
        return NullArm()
    if spec["arm"] == "ur":
        from servocell.drivers.interfaces import ArmLimits
        from servocell.drivers.ur import URArm

        lim = ArmLimits(**spec.get("limits", {}))
        return URArm(spec["host"], lim, T_tcp_camera=np.asarray(spec["T_tcp_camera"], float),
                     command=spec.get("command", "speedl"), frequency=spec.get("frequency_hz"),
                     connect_timeout_s=spec.get("connect_timeout_s", 15.0), watchdog_hz=spec.get("watchdog_hz", 10.0),
                     reconnect_after_s=spec.get("reconnect_after_s", 1.0))
    raise ValueError(f"unknown arm kind {spec['arm']!r}")


class ArmNode(Node):
    """Streams the newest fresh twist to the Arm at its own rate; stops on stale twists, on pause /
    stop and on a law that stops; publishes .../arm/state every cycle."""

    kind = "arm"

    def __init__(self, name, keys, session, arm_spec: dict, rate_hz: float = 125.0, max_data_age_s: float = 0.06,
                 twist_timeout_s: float = 0.05, enable_timeout_s: float = 15.0, watch: list | None = None) -> None:
        super().__init__(name, keys, session)
        self.watch = set(watch or [])  # upstream nodes whose loss (liveliness DELETE) stops the cell
        self.lost_nodes: list[str] = []
        self.arm = make_arm(arm_spec)
        self.rate_hz = rate_hz
        self.max_age_ns = int(max_data_age_s * 1e9)
        self.twist_timeout_ns = int(twist_timeout_s * 1e9)
        self.enable_timeout_s = enable_timeout_s
        self.op = OperatorState()
        self._lock = threading.Lock()
        self._twist = None  # (twist, stamp_ns, arrival_ns, seq, status, reason)
        self._want_enable = False
        self.pub_state = data_publisher(session, keys.arm_state)
        self.pub_op = command_publisher(session, keys.operator, realtime=True)  # to broadcast a latched stop
        self.stats = LoopStats(1.0 / rate_hz)
        self.latencies = collections.deque(maxlen=20000)  # capture -> command sent to the Arm
        self.arrivals = collections.deque(maxlen=20000)  # capture -> twist arrived here
        self.hops = collections.deque(maxlen=20000)  # servo publish -> twist arrived here
        self._new_twist = threading.Event()
        self._last_sent_seq = -1
        self.moving = False
        self.stop_events = collections.deque(maxlen=20)
        self.last_motion = None  # the newest motion command sent: when, and the capture time of its data
        self.enabled = False
        self.arm_status = "unknown"
        # subscriptions last: their callbacks may run at once
        self.subscribe(keys.arm_cmd, self._on_twist)
        self.subscribe(keys.operator, self._on_operator)
        if self.watch:
            self._subs.append(session.liveliness().declare_subscriber(keys.alive("*"), self._on_alive))

    def _on_twist(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.TWIST, self.keys.arm_cmd)
        if m is None:
            return
        with self._lock:
            if self._twist is None or m.header.stamp_ns >= self._twist[1]:
                now = time.monotonic_ns()
                self._twist = (m.body.twist, m.header.stamp_ns, now, m.header.seq, m.body.status, m.body.reason)
                self.arrivals.append(now - m.header.stamp_ns)
                sent = sent_ns(sample)
                if sent:
                    self.hops.append(now - sent)
        self._new_twist.set()

    def _on_operator(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.OPERATOR, self.keys.operator)
        if m is None:
            return
        prev = self.op.value
        v = self.op.apply(m.body.command, m.body.reason, m.header.stamp_ns)
        if v == "stopped":
            if prev != "stopped" or self.moving:
                self._stop(f"operator stop: {m.body.reason}", None)  # at once, from the callback
        elif m.body.command is msg.OperatorCommand.ARM and prev != "running":
            self._want_enable = True  # on the transition only (the runtime repeats the operator state)

    def _latch_stop(self, reason: str, data_ns) -> None:
        """Stop here and tell the whole cell (an operator STOP with the reason): latched until ARM."""
        self.op.apply(msg.OperatorCommand.STOP, reason)
        self._stop(reason, data_ns)
        with contextlib.suppress(Exception):
            self.pub_op.put(msg.encode_operator(self.next_seq(self.keys.operator), time.monotonic_ns(),
                                                msg.OperatorCommand.STOP, f"arm node: {reason}"))

    def _on_alive(self, sample) -> None:
        import zenoh

        node = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE and node in self.watch:
            self.lost_nodes.append(node)
            with self._lock:
                tw = self._twist
            self._latch_stop(f"node {node} went away", tw[1] if tw else None)

    def _stop(self, reason: str, data_ns) -> None:
        with contextlib.suppress(Exception):
            self.arm.stop()
        if self.moving or not self.stop_events or self.stop_events[-1]["reason"] != reason:
            self.stop_events.append({"t_ns": time.monotonic_ns(), "data_stamp_ns": data_ns, "reason": reason})
        self.moving = False
        self.reason = reason
        self.counters["stops"] += 1

    def run(self, stop: threading.Event) -> None:
        """Fixed-rate cycles; a new twist is also forwarded at once (woken early, not a tick)."""
        loop = RateLoop(self.rate_hz, self.stats)
        self.state = "running"
        try:
            while not stop.is_set():
                while True:  # until the next deadline, forwarding new twists as they arrive
                    left = (loop.next_ns + loop.period_ns - time.monotonic_ns()) * 1e-9
                    if left <= 0 or stop.is_set() or not self._new_twist.wait(left):
                        break
                    self._new_twist.clear()
                    self._cycle(publish_state=False)
                if not loop.wait(stop):
                    break
                t0 = time.perf_counter()
                self._cycle()
                self.stats.done(time.perf_counter() - t0)
                self.maybe_health()
        finally:
            with contextlib.suppress(Exception):
                self.arm.stop()
            with contextlib.suppress(Exception):
                self.arm.close()

    def _cycle(self, publish_state: bool = True) -> None:
        if self._want_enable:
            self._want_enable = False
            ok = self.arm.enable(self.enable_timeout_s) if hasattr(self.arm, "enable") else True
            self.enabled = bool(ok)
            if not ok:
                st = self.arm.state()
                self._latch_stop(f"enable failed: {st.status.value} {st.reason}", None)
        st = self.arm.state()
        self.arm_status = st.status.value
        if publish_state:
            put(self.pub_state, msg.encode_arm_state(self.next_seq(self.keys.arm_state), st.timestamp_ns, st.T_base_tcp,
                                                     st.tcp_twist, st.status.value, st.reason))
        now = time.monotonic_ns()
        with self._lock:
            tw = self._twist
        op = self.op.value
        if op == "running" and self.enabled and st.status.value != "ready":
            # the driver disarmed itself (a fault, a stopped program, a stale stream): nothing moves
            # until an operator enable, so the whole cell stops and says why instead of idling
            self.enabled = False
            self._latch_stop(f"arm {st.status.value}: {st.reason}; clear it, then arm the cell again",
                             tw[1] if tw else None)
            return
        if op != "running":
            if self.moving or self.reason != f"cell {op}":
                self._stop(f"cell {op}", tw[1] if tw else None)
            return
        if tw is None:
            if self.moving:
                self._stop("no twist yet", None)
            return
        twist, stamp, arrival, seq, status, reason = tw
        if now - stamp > self.max_age_ns:
            why = f"stale twist: its data is {(now - stamp) * 1e-6:.0f} ms old (limit {self.max_age_ns * 1e-6:.0f} ms)"
            if self.moving or not self.reason.startswith("stale twist"):
                self._stop(why, stamp)
            return
        if now - arrival > self.twist_timeout_ns:
            if self.moving or not self.reason.startswith("no twist"):
                self._stop(f"no twist for {(now - arrival) * 1e-6:.0f} ms", stamp)
            return
        if status is not msg.TwistStatus.RUNNING:
            if self.moving or self.reason != f"law {status.name.lower()}: {reason}":
                self._stop(f"law {status.name.lower()}: {reason}", stamp)
            return
        if not np.all(np.isfinite(twist)):  # decode refuses them already: never send one
            self._stop("non-finite twist", stamp)
            return
        with self.op.lock:  # a STOP applied by the operator callback cannot slip between check and send
            if self.op.value != "running":
                return
            # the driver itself stops the arm once the data behind this twist is too old, even if this
            # thread is late (a loaded host): it streams from its own process at the arm's rate
            ok = self.arm.speed_camera(twist, expires_ns=stamp + self.max_age_ns)
        if ok:
            self.moving = True
            self.reason = ""
            self.last_motion = {"t_ns": time.monotonic_ns(), "data_stamp_ns": stamp}
            if seq != self._last_sent_seq:
                self._last_sent_seq = seq
                self.latencies.append(time.monotonic_ns() - stamp)
            self.counters["sent"] += 1
        else:
            self.counters["refused"] += 1
            self.reason = f"arm refused the command: {st.status.value} {st.reason}"

    def health(self) -> dict:
        h = super().health()
        h.update(operator=self.op.value, arm_status=self.arm_status, moving=self.moving, enabled=self.enabled,
                 latency=percentiles_ms(self.latencies), latency_arrival=percentiles_ms(self.arrivals),
                 hop={self.keys.arm_cmd: percentiles_ms(self.hops)},
                 stop_events=list(self.stop_events), last_motion=self.last_motion,
                 lost_nodes=self.lost_nodes)
        return h


# --- laser ----------------------------------------------------------------------------------------


class LaserNode(Node):
    """Switches the laser on .../laser/cmd (reliable); publishes .../laser/state at 5 Hz.

    The node keeps a *target* state and re-sends on / off every cycle until the driver reports it
    (a command lost to a serial timeout is retried, not forgotten). on_while_running: the task needs
    the beam (lines with depth control): the target follows the cell (on while running, off when
    stopped or idle; a pause keeps it), laser/cmd ON is refused unless the cell runs, OFF always
    taken; the beam is switched off when the node closes."""

    kind = "laser"

    def __init__(self, name, keys, session, port: str, baudrate: int = 115200, timeout_s: float = 0.2,
                 rate_hz: float = 5.0, on_while_running: bool = False) -> None:
        from servocell.drivers.laser import SerialLaser

        super().__init__(name, keys, session)
        self.laser = SerialLaser(port, baudrate=baudrate, timeout_s=timeout_s)
        self.rate_hz = rate_hz
        self.on_while_running = on_while_running
        self._lock = threading.Lock()
        self._target: bool | None = False if on_while_running else None  # None: no wish yet
        self._changed = threading.Event()
        self.op = OperatorState()
        self.subscribe(keys.laser_cmd, self._on_cmd)
        if on_while_running:
            self.subscribe(keys.operator, self._on_operator)
        self.pub = data_publisher(session, keys.laser_state)
        self.stats = LoopStats(1.0 / rate_hz)
        self.laser_status = "unknown"

    def _set_target(self, on: bool) -> None:
        with self._lock:
            self._target = on
        self._changed.set()

    def _on_cmd(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.LASER_CMD, self.keys.laser_cmd)
        if m is None:
            return
        if m.body.on and self.on_while_running and self.op.value != "running":
            self.counters["refused_on"] += 1
            self.reason = f"laser/cmd ON refused: the cell is {self.op.value} (the task switches the beam)"
            return
        self._set_target(m.body.on)

    def _on_operator(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.OPERATOR, self.keys.operator)
        if m is None:
            return
        v = self.op.apply(m.body.command, m.body.reason, m.header.stamp_ns)
        if v in ("running", "stopped", "idle"):  # every repeat re-asserts it (a lost OFF is sent again)
            with self._lock:
                changed = self._target != (v == "running")
            if changed:
                self._set_target(v == "running")

    def run(self, stop: threading.Event) -> None:
        from servocell.drivers.interfaces import LaserStatus

        self.state = "running"
        try:
            while not stop.is_set():
                self._changed.clear()
                with self._lock:
                    target = self._target
                st = self.laser.state()
                if target is not None and st.status is not (LaserStatus.ON if target else LaserStatus.OFF):
                    ok = (self.laser.on if target else self.laser.off)()
                    if not ok:
                        self.counters["switch_failures"] += 1
                        self.reason = f"could not switch the laser {'on' if target else 'off'}: {self.laser.state().reason}"
                    st = self.laser.state()
                self.laser_status = st.status.value
                put(self.pub, msg.encode_laser_state(self.next_seq(self.keys.laser_state), st.timestamp_ns,
                                                    st.status.value, st.reason))
                self.maybe_health()
                self._changed.wait(1.0 / self.rate_hz)  # woken early by a new target
                self.stats.tick(time.monotonic_ns())
        finally:
            if self.on_while_running:
                with contextlib.suppress(Exception):
                    self.laser.off()
            with contextlib.suppress(Exception):
                self.laser.close()

    def health(self) -> dict:
        h = super().health()
        h["laser_status"] = self.laser_status
        h["target"] = {None: "none", True: "on", False: "off"}[self._target]
        return h


# --- building and running ----------------------------------------------------------------------------

NODE_CLASSES = {"camera": CameraNode, "tracker": TrackerNode, "servo": ServoNode, "arm": ArmNode, "laser": LaserNode}
LINES_NODE_CLASSES = {"tracker": LinesTrackerNode, "servo": LinesServoNode}  # spec "task": "lines"


def build_node(spec: dict, keys: Keys, session) -> Node:
    spec = dict(spec)
    kind = spec.pop("kind")
    name = spec.pop("name")
    cls = LINES_NODE_CLASSES[kind] if spec.pop("task", "points") == "lines" else NODE_CLASSES[kind]
    return cls(name, keys, session, **spec)


def run_node(spec: dict, bus: BusConfig, stop: threading.Event, ready=None) -> None:
    """Open a session, build the node, run it until ``stop``; always close the node and the session."""
    with open_session(bus) as session:
        node = build_node(spec, Keys(bus.cell), session)
        import gc

        gc.collect()
        gc.freeze()  # the set-up's objects are never scanned again: shorter collector pauses in the loops
        try:
            node.maybe_health(force=True)
            if ready is not None:
                ready.set()
            node.run(stop)
        except Exception as exc:  # noqa: BLE001 - reported on health before the session closes
            node.state, node.reason = "failed", f"{type(exc).__name__}: {exc}"
            log.exception("node %s failed", spec.get("name"))
            node.maybe_health(force=True)
            raise
        finally:
            node.close()


def node_main(spec: dict, bus: BusConfig, stop, ready=None) -> None:
    """Entry point of a spawned node process."""
    import os
    import signal

    # Ctrl-C reaches the whole process group: the runtime stops the cell in order (arm first);
    # a node must not die on it halfway (the arm node would leave its driver without a stop)
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    # the cell's pipeline gets the CPU before other work on the host, the arm node (the last line of
    # defence) before the pipeline (drivers/realtime.py); said in every node's health
    from servocell.drivers.realtime import ARM_NICE, PIPELINE_NICE, raise_priority

    global PROCESS_PRIORITY
    PROCESS_PRIORITY = raise_priority(ARM_NICE if spec.get("kind") == "arm" else PIPELINE_NICE)
    parent = os.getppid()
    local_stop = threading.Event()

    def orphan_watch() -> None:  # the runtime died (killed): stop, close the session and the driver
        while not local_stop.is_set():
            if stop.is_set() or os.getppid() != parent:
                local_stop.set()
                return
            time.sleep(0.1)

    threading.Thread(target=orphan_watch, daemon=True, name="orphan-watch").start()
    try:
        run_node(spec, bus, local_stop, ready)
    except Exception:  # noqa: BLE001 - logged here (a failure to build the node is not logged by run_node)
        log.exception("node %s ended with an error", spec.get("name"))
        raise SystemExit(1)


class InProcessNode:
    """A node in a thread of this process (tests): same code, same session handling."""

    def __init__(self, spec: dict, bus: BusConfig) -> None:
        self.spec = spec
        self.stop_event = threading.Event()
        self.ready = threading.Event()
        self.thread = threading.Thread(target=self._main, args=(bus,), name=f"node-{spec['name']}", daemon=True)
        self.error = None

    def _main(self, bus) -> None:
        try:
            run_node(self.spec, bus, self.stop_event, self.ready)
        except Exception as exc:  # noqa: BLE001
            self.error = exc

    def start(self) -> None:
        self.thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self.stop_event.set()
        self.thread.join(timeout_s)
