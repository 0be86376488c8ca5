"""The tracker nodes: frames -> marks (points) or the trihedron's edges and the laser spot (lines)."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import Keys, Latest, data_publisher, put
from servocell.cell.runtime.nodes.base import LoopStats, Node, percentiles_ms
from servocell.cell.runtime.specs import TrackerNodeSpec
from servocell.tracking.blobs import detect_blobs
from servocell.tracking.laser_spot import EpipolarLine, LaserSpotDetector, SpotTracker
from servocell.tracking.lines import TrihedronTracker
from servocell.tracking.marks import MarkTracker, MatchError


class TrackerNode(Node):
    """Frames -> blobs -> taught marks (tracking.marks) -> .../camera/<name>/features.

    desired: the taught marks (n, 2). start_points: their positions in the first frame (from the
    teach / move-away procedure); without them the first frame is matched statically (match_marks)."""

    kind = "tracker"

    def __init__(self, spec: TrackerNodeSpec, keys: Keys, session) -> None:
        if spec.desired is None:
            raise ValueError("points tracker: desired (the taught marks) is required")
        self._init_io(spec, keys, session, keys.features(spec.camera))
        self.tracker = MarkTracker(np.asarray(spec.desired, float), gate_px=spec.gate_px)
        if spec.start_points is not None:
            self.tracker.start_at(np.asarray(spec.start_points, float))

    def _init_io(self, spec: TrackerNodeSpec, keys: Keys, session, key_out: str) -> None:
        super().__init__(spec.name, keys, session)
        self.frames = Latest()
        self.key_in = keys.frame(spec.camera)
        self.key_out = key_out
        self.subscribe(self.key_in, self.frames)
        self.pub = data_publisher(session, self.key_out)
        self.budget = spec.frame_budget_s
        self.stats = LoopStats(spec.frame_budget_s)

    def track(self, img: np.ndarray, m) -> bytes:
        """One frame (mono8) -> the encoded message to publish."""
        detected = detect_blobs(img)
        blobs = detected.centroids
        status = msg.FeatureStatus.TRACKING
        if not self.tracker.initialised:
            try:
                self.tracker.initialise(blobs)
                pts = self.tracker.points.copy()
            except MatchError as exc:
                self.reason = f"initial matching failed: {exc}"
                pts, status = np.full(self.tracker.desired.shape, np.nan), msg.FeatureStatus.NOT_INITIALISED
        else:
            st = self.tracker.update(blobs, detected.areas)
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
                img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            put(self.pub, self.track(img, m))
            self.counters["published"] += 1
            self.counters["frames_overwritten"] = self.frames.overwritten
            self.counters["frames_received"] = self.frames.received
            self.counters["frames_in_shared_memory"] = self.frames.shared_memory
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

    def __init__(self, spec: TrackerNodeSpec, keys: Keys, session) -> None:
        if spec.junction_px is None or spec.ends_px is None:
            raise ValueError("lines tracker: junction_px and ends_px (the edges in the first frame) are required")
        self._init_io(spec, keys, session, keys.lines(spec.camera))
        self.start = (np.asarray(spec.junction_px, float).reshape(2), np.asarray(spec.ends_px, float).reshape(3, 2))
        self.tracker = TrihedronTracker()
        self.initialised = False
        self.spot = None
        if spec.epipolar_line is not None:
            self.spot = SpotTracker(LaserSpotDetector(EpipolarLine(spec.epipolar_line), tuple(spec.image_size)))
        self.spots_found = 0

    def track(self, img: np.ndarray, m) -> bytes:
        gray = img
        if img.ndim == 3:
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
            return msg.encode_lines(seq, stamp, nan[:2], nan[:6], nan, s, conf,
                                    msg.LineStatus.LOST if self.initialised else msg.LineStatus.NOT_INITIALISED,
                                    m.header.seq, self.reason)
        self.reason = ""
        return msg.encode_lines(seq, stamp, tr.junction, tr.ends, tr.lines, s, conf, msg.LineStatus.TRACKING,
                               m.header.seq)
