"""Pieces shared by the control laws: gains, twist saturation, convergence, the command type.

Everything here is pure (no I/O, no clocks): a law maps features to a :class:`Command`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ConstantGain:
    value: float = 0.5

    def __post_init__(self) -> None:
        if not (np.isfinite(self.value) and self.value > 0):
            raise ValueError(f"gain must be finite and > 0, got {self.value}")

    def __call__(self, error_norm: float) -> float:
        return self.value


@dataclass(frozen=True)
class AdaptiveGain:
    """lambda(|e|) = (l0 - linf) exp(-slope0 |e| / (l0 - linf)) + linf, as ViSP's vpAdaptiveGain:
    l0 at zero error (fast final convergence), linf for large errors (no violent start), slope0 the
    slope at zero."""

    at_zero: float = 1.0
    at_infinity: float = 0.2
    slope_at_zero: float = 5.0

    def __post_init__(self) -> None:
        for name in ("at_zero", "at_infinity", "slope_at_zero"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"AdaptiveGain.{name} must be finite and > 0, got {v}")
        if self.at_zero < self.at_infinity:
            raise ValueError(f"AdaptiveGain: at_zero ({self.at_zero}) must be >= at_infinity ({self.at_infinity})")

    def __call__(self, error_norm: float) -> float:
        a = self.at_zero - self.at_infinity
        if a == 0.0:
            return self.at_infinity
        return float(a * np.exp(-self.slope_at_zero * error_norm / a) + self.at_infinity)


def saturate_twist(twist: np.ndarray, max_linear: float, max_angular: float) -> np.ndarray:
    """Scale the whole twist so that |v| <= max_linear and |w| <= max_angular: the direction of the
    6-vector is kept (clipping components separately would bend the trajectory)."""
    twist = np.asarray(twist, dtype=float).reshape(6)
    if not np.all(np.isfinite(twist)):
        raise ValueError(f"non-finite twist {twist}")
    nv, nw = float(np.linalg.norm(twist[:3])), float(np.linalg.norm(twist[3:]))
    scale = min(1.0, max_linear / nv if nv > 0 else 1.0, max_angular / nw if nw > 0 else 1.0)
    return twist * scale


class LawStatus(str, enum.Enum):
    RUNNING = "running"
    CONVERGED = "converged"
    STOPPED = "stopped"  # cannot compute a safe command: the twist is zero and `reason` says why


@dataclass
class Command:
    """What a law returns each frame. ``twist`` is the camera twist (v, w) in the camera frame;
    always finite and saturated; zero when ``status`` is STOPPED."""

    twist: np.ndarray
    status: LawStatus
    error: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reason: str = ""
    info: dict = field(default_factory=dict)

    @classmethod
    def stop(cls, reason: str, **info) -> "Command":
        return cls(np.zeros(6), LawStatus.STOPPED, reason=reason, info=info)


@dataclass
class ConvergenceCriterion:
    """Converged when the image error stays below ``threshold`` for ``frames`` consecutive frames."""

    threshold: float
    frames: int = 5
    _count: int = 0

    def update(self, error: float) -> bool:
        self._count = self._count + 1 if error < self.threshold else 0
        return self._count >= self.frames

    def reset(self) -> None:
        self._count = 0
