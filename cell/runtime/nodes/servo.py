"""The servo cores: features -> the 2 1/2 D law (points) or the line law (lines) -> camera twist."""

from __future__ import annotations

import collections
import contextlib
import threading
import time

import numpy as np

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import Keys, Latest, command_publisher, put
from servocell.cell.runtime.nodes.base import LoopStats, Node, OperatorMode, OperatorState, log, percentiles_ms
from servocell.cell.runtime.specs import ServoNodeSpec
from servocell.servo import estimation
from servocell.servo.control import LawStatus
from servocell.servo.line_laws import LineFeatures, LineServo
from servocell.servo.params import LineLawParams, TwoHalfDParams
from servocell.servo.trihedron import trihedron_orientations
from servocell.servo.two_half_d import TwoHalfDServo


class FrozenImageWatch:
    """A camera that goes on publishing the same image with fresh stamps (a stuck sensor or driver)
    passes every age check; what betrays it is an eye-in-hand camera whose features do not move while
    the arm, by its own measurement (arm/state: the controller's TCP twist), does. ``features``
    returns why the features look frozen once they have not changed by more than ``eps_px`` for
    ``window_s`` while the arm has turned by ``min_rotation`` (rad) or travelled ``min_translation``
    (m) since they last changed (the integral of the measured speeds: a jerky motion counts as much as
    a smooth one), else "". The arm's own motion, not the commanded twist: an arm held still by any
    other stop must not look like a frozen camera. 5 mrad is ~3 px at a 600 px focal length."""

    MAX_STATE_GAP_NS = 100_000_000  # a longer gap between arm states integrates nothing

    def __init__(self, window_s: float = 0.2, eps_px: float = 0.01, min_rotation: float = 0.005,
                 min_translation: float = 0.002) -> None:
        self.window_ns = int(window_s * 1e9)
        self.eps_px = eps_px
        self.min_rotation, self.min_translation = min_rotation, min_translation
        self.reset()

    def reset(self) -> None:
        self._ref: np.ndarray | None = None
        self._ref_ns = 0
        self._state_ns: int | None = None
        self.moved = [0.0, 0.0]  # m, rad since the features last changed

    def arm_state(self, t_ns: int, tcp_twist) -> None:
        tw = np.asarray(tcp_twist, float)
        if self._state_ns is not None and 0 < t_ns - self._state_ns <= self.MAX_STATE_GAP_NS:
            dt = (t_ns - self._state_ns) * 1e-9
            self.moved[0] += float(np.linalg.norm(tw[:3])) * dt
            self.moved[1] += float(np.linalg.norm(tw[3:])) * dt
        self._state_ns = t_ns

    def features(self, t_ns: int, values) -> str:
        v = np.asarray(values, float).ravel()
        ref = self._ref
        seen = np.isfinite(v)
        same = (ref is not None and ref.shape == v.shape and np.any(seen)
                and np.array_equal(seen, np.isfinite(ref))
                and float(np.max(np.abs(v[seen] - ref[seen]))) <= self.eps_px)
        if not same:
            self._ref, self._ref_ns = v, t_ns
            self.moved = [0.0, 0.0]
            return ""
        still = t_ns - self._ref_ns
        moved = self.moved[0] >= self.min_translation or self.moved[1] >= self.min_rotation
        if still < self.window_ns or not moved:
            return ""
        return (f"camera frozen? the features have not moved for {still * 1e-6:.0f} ms while the arm moved "
                f"{self.moved[0] * 1e3:.1f} mm, {np.degrees(self.moved[1]):.2f} deg")


class ServoNode(Node):
    """Features -> 2 1/2 D law (servo.two_half_d) -> camera twist on .../arm/cmd (reliable, high priority)."""

    kind = "servo"
    msg_type = msg.MsgType.FEATURES

    def __init__(self, spec: ServoNodeSpec, keys: Keys, session) -> None:
        if spec.desired is None or spec.K_hat is None:
            raise ValueError("points servo: desired (the taught marks) and K_hat are required")
        params = TwoHalfDParams.from_spec(spec.law)
        # the estimator's kernels compiled (or loaded from numba's cache) before the node is up
        # (_init_io declares it alive): no frame waits on a compile
        estimation.set_implementation(params.estimator_impl)
        if not estimation.kernels_cached():
            log.warning("%s: compiling the estimator's kernels (first run on this machine)", spec.name)
        estimation.warm_up()
        self._init_io(spec, keys, session, keys.features(spec.camera))
        self.law = TwoHalfDServo(np.asarray(spec.desired, float), np.asarray(spec.K_hat, float), params)
        self.error_px = float("nan")
        self.averaged_error_px = float("nan")  # the convergence criterion's (vectors averaged over frames)

    def _init_io(self, spec: ServoNodeSpec, keys: Keys, session, key_in: str) -> None:
        super().__init__(spec.name, keys, session)
        self.camera = spec.camera
        self.latched = ""  # a fault seen while running (lines lost, a frozen camera): stopped until ARM
        self.frozen = FrozenImageWatch()
        self.pub_op = command_publisher(session, keys.operator_of(spec.name), realtime=True)
        self.max_age_ns = int(spec.max_feature_age_s * 1e9)
        self.law_frames = spec.law_frames
        self.period_s = 1.0 / spec.rate_hz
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
        self.subscribe(keys.arm_state, self._on_arm_state)

    def _on_arm_state(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.ARM_STATE, self.keys.arm_state)
        if m is not None:
            self.frozen.arm_state(m.header.stamp_ns, m.body.tcp_twist)

    def feature_values(self, body) -> np.ndarray:
        """What the frozen-image watch compares frame to frame."""
        return body.points

    def latch(self, reason: str) -> None:
        """Stop the whole cell (an operator STOP with the reason): only a new ARM goes on."""
        self.latched = reason
        self.op.apply(msg.OperatorCommand.STOP, reason)
        with contextlib.suppress(Exception):
            put(self.pub_op, msg.encode_operator(self.next_seq("operator"), time.monotonic_ns(),
                                                msg.OperatorCommand.STOP, f"servo: {reason}"))

    def _on_operator(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.OPERATOR, self.keys.operator)
        if m is not None:
            prev = self.op.mode
            v = self.op.apply_message(m, str(sample.key_expr))
            if v is OperatorMode.RUNNING and prev is not OperatorMode.RUNNING and m.body.command is msg.OperatorCommand.ARM:
                self.on_arm()

    def on_arm(self) -> None:
        """A new ARM (not a RESUME): the task starts afresh."""
        self.latched = ""
        self.frozen.reset()

    def _publish(self, stamp_ns: int, twist, status: msg.TwistStatus, frame_seq: int, reason: str) -> None:
        put(self.pub, msg.encode_twist(self.next_seq(self.keys.arm_cmd), stamp_ns, twist, status, self.error_norm,
                                      frame_seq, reason))
        self.counters["published"] += 1
        if status is msg.TwistStatus.STOPPED:
            self.zero_reasons[reason.split(":")[0]] += 1

    def compute(self, m):
        """One fresh features message, the cell running -> a servo.control.Command (or None and a
        reason to stop)."""
        if m.body.status is not msg.FeatureStatus.TRACKING:
            return None, "tracker not initialised"
        if m.body.points.shape != self.law.p_star.shape:
            return None, "features do not match the taught marks"
        cmd = self.law.step(m.body.points)
        self.error_px = self.error_norm = float(cmd.info.get("image_error_px", float("nan")))
        self.averaged_error_px = float(cmd.info.get("averaged_image_error_px", float("nan")))
        return cmd, ""

    def run(self, stop: threading.Event) -> None:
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
            # the features' age: the stricter of their capture stamp and their arrival here (a stamp
            # up to MAX_FUTURE_NS ahead passed decode; it cannot make them younger than their arrival).
            # A frame-by-frame replay keeps the recorded stamps (the laws' clock)
            stamp = m.header.stamp_ns if self.law_frames is not None else min(m.header.stamp_ns, got[1])
            self.last_data_ns = max(self.last_data_ns, stamp)
            age = now - stamp
            op = self.op.mode
            fseq = m.body.frame_seq
            replayed = self.law_frames is not None
            if replayed and fseq not in self.law_frames:
                self._publish(stamp, np.zeros(6), msg.TwistStatus.STOPPED, fseq, "replay: no law step in the recording")
            elif not replayed and age > self.max_age_ns:
                self.reason = f"stale features: {age * 1e-6:.0f} ms old (limit {self.max_age_ns * 1e-6:.0f} ms)"
                self._publish(stamp, np.zeros(6), msg.TwistStatus.STOPPED, fseq, self.reason)
            elif not replayed and op is not OperatorMode.RUNNING:
                self.reason = f"cell {op}: {self.op.reason}"
                self._publish(stamp, np.zeros(6), msg.TwistStatus.STOPPED, fseq, self.reason)
            elif not replayed and (frozen := self.frozen.features(stamp, self.feature_values(m.body))):
                self.counters["frozen_images"] += 1
                self.latch(f"{frozen} (camera {self.camera}): re-arm the cell to continue")
                self.reason = self.latched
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
        h.update(operator=self.op.mode, law_status=self.law_status, converged=self.converged,
                 zero_reasons=dict(self.zero_reasons), error_text=self.error_text(), **self.errors(),
                 hop={self.key_in: percentiles_ms(self.features.hops)})
        return h


class LinesServoNode(ServoNode):
    """Lines (.../camera/<name>/lines) -> u_i, h_bar_i from one image (servo.trihedron, section 4.4)
    -> the line law of [AEH01] with laser depth control (servo.line_laws: eqs. 43, 49 / 47, 53)
    -> camera twist on .../arm/cmd.

    u_star, h_bar_star, s_star, laser_k: what teaching at the goal gave (cell/procedures/teach.py teach_lines);
    K: the camera matrix (the paper's calibrated camera); law: servocell.servo.params.LineLawParams.spec()."""

    kind = "servo"
    msg_type = msg.MsgType.LINES

    def __init__(self, spec: ServoNodeSpec, keys: Keys, session) -> None:
        if spec.u_star is None or spec.h_bar_star is None or spec.K is None:
            raise ValueError("lines servo: u_star, h_bar_star (taught) and K are required")
        self._init_io(spec, keys, session, keys.lines(spec.camera))
        cfg = LineLawParams.from_spec(spec.law, spec.laser_k)
        self.law = LineServo(np.asarray(spec.u_star, float), np.asarray(spec.h_bar_star, float), spec.s_star, cfg)
        self.K = np.asarray(spec.K, float)
        self.concave = spec.concave
        self.last_errors = {"orientation_error_deg": float("nan"), "image_line_error": float("nan"),
                            "laser_error_px": float("nan")}
        self.phase = "idle"

    def on_arm(self) -> None:
        # phases, ramps and the convergence window start again; a lost track must be re-armed, since a
        # re-lock is not checked against the track it lost
        super().on_arm()
        self.law.reset()

    def feature_values(self, body) -> np.ndarray:
        return np.concatenate([np.ravel(body.junction), np.ravel(body.ends)])

    def compute(self, m):
        b = m.body
        if self.latched:
            return None, self.latched
        if b.status is msg.LineStatus.LOST:
            # the whole cell stops (an operator STOP with the reason), so that only a new ARM goes on
            self.latch(f"lines lost ({b.reason}): re-arm the cell to continue")
            return None, self.latched
        if b.status is not msg.LineStatus.TRACKING:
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
