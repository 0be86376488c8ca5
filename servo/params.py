"""The parameters of the control laws, with their defaults: the one place each default is written.

    ConstantGain, AdaptiveGain   lambda of [MC00] eq. (9)
    ServoSpeedLimits   the saturation of every law's twist (servo.control.saturate_twist)
    TwoHalfDParams     2 1/2 D servoing from points, [MC00] (servo.two_half_d.TwoHalfDServo)
    LineLawParams      servoing from lines with laser depth control, [AEH01] (servo.line_laws.LineServo)

Everything else builds from these: the pydantic sections of cell/config.py take their defaults
from them and produce them (``ServoSection.params()``, ``LinesSection.params(servo)``), the
single-process loops (cell/loops/points.py, lines.py) and the ``servocell sim`` arguments default
from them; tests/test_params.py checks it. Why the defaults are what they are: docs/servo-points.md
("Defaults and why") and docs/servo-lines.md.

This module needs only the standard library (the CLI builds its argument defaults from it).
Every dataclass is frozen and checks itself: a bad value (negative gain, non-finite number,
inverted range, unknown option) raises ValueError naming the field. ``spec()`` gives the plain,
picklable dict the runtime's node specs carry; ``from_spec`` rebuilds the dataclass from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from numbers import Integral, Real


def _is_number(v) -> bool:
    return isinstance(v, Real) and not isinstance(v, bool)


def _positive(obj, *names: str) -> None:
    for name in names:
        v = getattr(obj, name)
        if not (_is_number(v) and math.isfinite(v) and v > 0):
            raise ValueError(f"{type(obj).__name__}.{name} must be a finite number > 0, got {v!r}")


def _non_negative(obj, *names: str) -> None:
    for name in names:
        v = getattr(obj, name)
        if not (_is_number(v) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{type(obj).__name__}.{name} must be a finite number >= 0, got {v!r}")


def _count(obj, name: str, minimum: int) -> None:
    v = getattr(obj, name)
    if isinstance(v, bool) or not isinstance(v, Integral) or v < minimum:
        raise ValueError(f"{type(obj).__name__}.{name} must be an integer >= {minimum}, got {v!r}")


def _choice(obj, name: str, options: tuple[str, ...]) -> None:
    v = getattr(obj, name)
    if v not in options:
        raise ValueError(f"{type(obj).__name__}.{name} must be one of {', '.join(options)}, got {v!r}")


@dataclass(frozen=True)
class ConstantGain:
    """lambda of [MC00] eq. (9), 1/s, whatever the error."""

    value: float

    def __post_init__(self) -> None:
        _positive(self, "value")

    def __call__(self, error_norm: float) -> float:
        return self.value


@dataclass(frozen=True)
class AdaptiveGain:
    """lambda(|e|) of [MC00] eq. (9), 1/s: (l0 - linf) exp(-slope0 |e| / (l0 - linf)) + linf, as
    ViSP's vpAdaptiveGain: l0 at zero error (fast final convergence), linf for large errors (no
    violent start), slope0 the slope at zero."""

    at_zero: float
    at_infinity: float
    slope_at_zero: float

    def __post_init__(self) -> None:
        _positive(self, "at_zero", "at_infinity", "slope_at_zero")
        if self.at_zero < self.at_infinity:
            raise ValueError(f"AdaptiveGain: at_zero ({self.at_zero}) must be >= at_infinity ({self.at_infinity})")

    def __call__(self, error_norm: float) -> float:
        a = self.at_zero - self.at_infinity
        if a == 0.0:
            return self.at_infinity
        return float(a * math.exp(-self.slope_at_zero * error_norm / a) + self.at_infinity)


@dataclass(frozen=True)
class ServoSpeedLimits:
    """The servo core's saturation: the whole twist is scaled so that |v| <= max_linear_speed and
    |w| <= max_angular_speed (servo.control.saturate_twist, direction kept). The arm driver enforces
    its own, looser limits (drivers.interfaces.ArmLimits)."""

    max_linear_speed: float = 0.1  # m/s, |v| of the camera twist
    max_angular_speed: float = 0.5  # rad/s, |w|

    def __post_init__(self) -> None:
        _positive(self, "max_linear_speed", "max_angular_speed")


SPEED_LIMITS = ServoSpeedLimits()


@dataclass(frozen=True)
class TwoHalfDParams:
    """[MC00] section 2: e = [x - x*, y - y*, log rho, theta u] (eq. 2), v = -lambda L_hat^-1 e (eq. 9)."""

    # Z*_hat (m): the operator's guess of the reference point's depth at the goal; it scales the
    # translational block of L_hat^-1, eq. (10) (a wrong guess changes the speed, not the goal)
    z_star_hat: float = 0.5
    # displacement estimate giving rho (eq. 34) and theta u (R): "hl" (section 4.2-4.3), "vp"
    # (virtual parallax, section 3.2.2) or "el" (essential matrix, eq. 18); servo.estimation
    method: str = "hl"
    # ML two-view refinement of the estimate (servo.refine; not in the paper): R, rho from every
    # point instead of three reference points taken as exact, with the plane model kept where the
    # general one explains the points no better (a planar object, t -> 0; docs/servo-points.md)
    refine: bool = True
    # the reference point of eq. (2): "centroid" (the seen mark nearest the marks' centre of
    # gravity, re-chosen each frame) or "fixed" (reference_index, or nearest the centroid at teach time)
    reference: str = "centroid"
    reference_index: int | None = None
    # lambda of eq. (9) (1/s): constant, or adaptive lambda(|e|) (servo.control.AdaptiveGain)
    gain: ConstantGain | AdaptiveGain = field(default_factory=lambda: AdaptiveGain(0.8, 0.8, 1.0))
    max_linear_speed: float = SPEED_LIMITS.max_linear_speed  # m/s, saturation of v of eq. (9)
    max_angular_speed: float = SPEED_LIMITS.max_angular_speed  # rad/s, saturation of w of eq. (9)
    # frames over which a change of reference point is blended (eq. 9's twist cannot jump)
    switch_blend_frames: int = 10
    # converged: the image error x - x* of eq. (2) in pixels, averaged as vectors over
    # converged_frames frames, has a mean norm over the marks below converged_px
    # (servo.control.ConvergenceCriterion)
    converged_px: float = 0.3
    converged_frames: int = 20
    # frames of the exponential average of each mark's image position fed to the estimate and the
    # law (servo.two_half_d.FeatureSmoother; not in the paper); 1: none. Near the goal the image
    # noise hides the translation / rotation pair that leaves the image nearly unchanged, and the
    # estimate takes it for no displacement (docs/servo-points.md, "Unknown objects").
    # smoothing_frames far from the goal (lag), smoothing_frames_near once the mean image error x - x*
    # is below smoothing_near_px (px), the weight 1/frames interpolated linearly up to twice that
    smoothing_frames: int = 10
    smoothing_frames_near: int = 40
    smoothing_near_px: float = 2.0
    # the estimator's implementation (servo.estimation.set_implementation): "compiled" (numba kernels)
    # or "numpy" (the reference they are tested against, about 10x slower; no compile at start-up)
    estimator_impl: str = "compiled"

    def __post_init__(self) -> None:
        _positive(self, "z_star_hat", "max_linear_speed", "max_angular_speed", "converged_px")
        _choice(self, "method", ("hl", "vp", "el"))
        _choice(self, "estimator_impl", ("compiled", "numpy"))
        _choice(self, "reference", ("fixed", "centroid"))
        if not isinstance(self.refine, bool):
            raise ValueError(f"TwoHalfDParams.refine must be true or false, got {self.refine!r}")
        if self.reference_index is not None:
            _count(self, "reference_index", 0)
        if not isinstance(self.gain, (ConstantGain, AdaptiveGain)):
            raise ValueError(f"TwoHalfDParams.gain must be a ConstantGain or an AdaptiveGain, got {self.gain!r}")
        _count(self, "switch_blend_frames", 0)
        _count(self, "converged_frames", 1)
        _count(self, "smoothing_frames", 1)
        _count(self, "smoothing_frames_near", 1)
        _positive(self, "smoothing_near_px")

    def spec(self) -> dict:
        """Plain values (picklable, JSON): the gain as (at_zero, at_infinity, slope_at_zero); a
        constant gain g is the adaptive gain (g, g, 1)."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        g = self.gain
        d["gain"] = ((g.value, g.value, 1.0) if isinstance(g, ConstantGain)
                     else (g.at_zero, g.at_infinity, g.slope_at_zero))
        return d

    @classmethod
    def from_spec(cls, spec: dict) -> "TwoHalfDParams":
        d = dict(spec)
        if "gain" in d:
            d["gain"] = AdaptiveGain(*d["gain"])
        return cls(**d)


@dataclass(frozen=True)
class LineLawParams:
    """[AEH01] sections 3 and 4.2: rotation (43), translation (49) or (47), laser depth (53), with the
    activation of section 3.2 (servo.line_laws)."""

    # 1/s, rotation gain of eq. (43): w = -mu_u sum u_i x u_i* (small-error rate 2 mu_u for three
    # orthogonal lines)
    mu_u: float = 0.5
    mu_h: float = 0.5  # 1/s, translation gain of eq. (49) / (47): v = mu_h sum eps_i h_bar_i (/ h_i)
    mu_l: float = 1.0  # 1/s with the measured k, depth gain of eq. (53): v_l = -(mu_l / k)(s - s*) u_l
    # "sequential": translation switched on (Heaviside, eq. 40) below rotation_done_deg, depth below
    # partial_pose_done as well; "simultaneous": translation ramps in from the start (smooth
    # transition over ramp_s), depth likewise once the partial pose is obtained (section 4.5)
    activation: str = "sequential"
    translation_law: str = "trihedron"  # eq. (49), depth independent; "general": eq. (47) with h_hat
    h_hat: float | tuple = 0.5  # m, the line depths h_i of eq. (47), one or one per line ("general" only)
    use_laser: bool = True  # depth from the laser spot, eq. (53); False: 5 of 6 dof
    # k of eq. (53), px per m of camera motion along u_l: measured at teach time (the sign is ours);
    # required by the law with use_laser (servo.line_laws.LineServo), not a default
    laser_k: float | None = None
    rotation_done_deg: float = 2.0  # deg, sum of angles(u_i, u_i*): the switch of eq. (40)
    partial_pose_done: float = 0.01  # sum |h_bar_i - h_bar_i*|: depth control starts below it
    ramp_s: float = 1.0  # s, duration of the smooth transition sigma (simultaneous)
    min_laser_confidence: float = 0.5  # a spot below this confidence is not trusted (0..1)
    max_laser_dropout_frames: int = 3  # depth phase: frames without a trusted spot before the law stops
    max_laser_dropout_s: float = 0.15  # s, ... and at most this long since the last trusted spot
    max_linear_speed: float = SPEED_LIMITS.max_linear_speed  # m/s, saturation of v
    max_angular_speed: float = SPEED_LIMITS.max_angular_speed  # rad/s, saturation of w
    # converged: over converged_frames frames, the averaged errors below these (deg, sum |h_bar
    # difference|, px of the spot along its epipolar line)
    converged_orientation_deg: float = 0.3
    converged_image: float = 0.0015
    converged_laser_px: float = 0.15
    converged_frames: int = 20

    def __post_init__(self) -> None:
        _choice(self, "activation", ("sequential", "simultaneous"))
        _choice(self, "translation_law", ("trihedron", "general"))
        _positive(self, "mu_u", "mu_h", "mu_l", "ramp_s", "max_linear_speed", "max_angular_speed",
                  "rotation_done_deg", "partial_pose_done", "converged_orientation_deg", "converged_image",
                  "converged_laser_px")
        _non_negative(self, "max_laser_dropout_s", "min_laser_confidence")
        if self.min_laser_confidence > 1:
            raise ValueError(f"LineLawParams.min_laser_confidence must be in 0..1, got {self.min_laser_confidence}")
        _count(self, "max_laser_dropout_frames", 0)
        _count(self, "converged_frames", 1)
        if not isinstance(self.use_laser, bool):
            raise ValueError(f"LineLawParams.use_laser must be true or false, got {self.use_laser!r}")
        try:
            h = (self.h_hat,) if _is_number(self.h_hat) else tuple(self.h_hat)
        except TypeError:
            h = ()
        if not h or not all(_is_number(v) and math.isfinite(v) and v > 0 for v in h):
            raise ValueError(f"LineLawParams.h_hat must be finite depths > 0 (m), got {self.h_hat!r}")
        if self.laser_k is not None and not (_is_number(self.laser_k) and math.isfinite(self.laser_k)
                                             and self.laser_k != 0):
            raise ValueError(f"LineLawParams.laser_k must be a finite non-zero number (px per m), got {self.laser_k!r}")

    def spec(self) -> dict:
        """Plain values (picklable, JSON) without laser_k, which travels beside them (it is
        measured at teach time: cell/runtime/plan.py puts it in the servo node's spec)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "laser_k"}

    @classmethod
    def from_spec(cls, spec: dict, laser_k: float | None = None) -> "LineLawParams":
        return cls(laser_k=laser_k, **spec)
