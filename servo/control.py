"""Pieces shared by the control laws: twist saturation, convergence, the command type (the gains are
servo.params.ConstantGain and AdaptiveGain, importable from here too).

Everything here is pure (no I/O, no clocks): a law maps features to a :class:`Command`. The laws'
parameters and their defaults are in servo.params.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from servocell.servo.params import AdaptiveGain, ConstantGain  # noqa: F401  (the gains of the laws, here too)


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


class ConvergenceCriterion:
    """Converged when the image error, averaged over the last ``frames`` frames *as vectors* (so
    zero-mean measurement noise cancels, as it does in the paper's plots near the goal), has a mean
    norm over the features below ``threshold`` -- and so has the average over each half of the
    window: an error that sweeps through zero within the window (an overshoot, a lagging loop) also
    averages to nothing, and was taken for convergence 1.3 px from the goal in a cell run. A mean of
    norms would never go below the noise floor (about 1.25 sigma for Gaussian noise of sigma per axis)."""

    def __init__(self, threshold: float, frames: int) -> None:
        if not (np.isfinite(threshold) and threshold > 0) or frames < 1:
            raise ValueError(f"ConvergenceCriterion: need threshold > 0 and frames >= 1, got {threshold}, {frames}")
        self.threshold = float(threshold)
        self.frames = int(frames)
        self._ring: np.ndarray | None = None  # (frames, n, d): the window's errors, oldest at _next
        self._count = 0
        self._next = 0
        self.averaged_error = float("inf")

    def update(self, errors: np.ndarray) -> bool:
        """errors: (n, d) error vectors of n features this frame (NaN rows: unseen)."""
        errors = np.asarray(errors, dtype=float)
        if self._ring is None or self._ring.shape[1:] != errors.shape:
            self._ring = np.empty((self.frames,) + errors.shape)
            self._count = self._next = 0
        self._ring[self._next] = errors
        self._next = (self._next + 1) % self.frames
        self._count = min(self._count + 1, self.frames)
        if self._count < self.frames:
            return False
        seen = np.isfinite(self._ring)
        values = np.where(seen, self._ring, 0.0)
        total, count = values.sum(axis=0), seen.sum(axis=0)
        self.averaged_error = self._mean_norm(total, count)
        if self.averaged_error >= self.threshold:
            return False
        half = self.frames // 2
        if half < 2:
            return True
        older = (self._next + np.arange(half)) % self.frames  # the window's first half, in time
        total_1, count_1 = values[older].sum(axis=0), seen[older].sum(axis=0)
        return max(self._mean_norm(total_1, count_1),
                   self._mean_norm(total - total_1, count - count_1)) < self.threshold

    @staticmethod
    def _mean_norm(total: np.ndarray, count: np.ndarray) -> float:
        """Mean over the features of the norm of their error averaged over the frames (sums and counts
        of the seen values, (n, d)); a feature unseen in every frame is left out, inf if all are."""
        mean = np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)
        norms = np.sqrt(np.einsum("ij,ij->i", mean, mean))
        finite = norms[np.isfinite(norms)]
        return float(finite.mean()) if finite.size else float("inf")

    def reset(self) -> None:
        self._count = self._next = 0
        self.averaged_error = float("inf")
