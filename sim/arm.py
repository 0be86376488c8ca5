"""A UR-like arm whose TCP follows commanded base-frame twists, as ``speedL`` does.

Model (what a UR controller does with speedL, simplified to the TCP):
- the command is a TCP twist (v, w) in the base frame; it takes effect ``latency_s`` after it is given;
- the commanded twist is clamped to the speed limits (direction kept);
- the actual twist moves toward the commanded one with bounded linear / angular acceleration
  (the change of v and of w are each norm-limited per step, so a ramp keeps its direction);
- the pose integrates exactly for a piecewise-constant twist over a step:
  p <- p + v dt,  R <- exp([w]x dt) R  (w in the base frame, so it left-multiplies).

The arm keeps its own simulated clock (``time_ns``), advanced by :meth:`step`, so closed loops can
run faster or slower than real time. It implements :class:`drivers.interfaces.Arm`.
"""

from __future__ import annotations

import collections

import numpy as np

from servocell.drivers.interfaces import ArmLimits, ArmState, ArmStatus, clamp_twist
from servocell.servo.geometry import make_T, rotation_from_thetau


def _limit_change(current: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    delta = target - current
    n = np.linalg.norm(delta)
    if n <= max_step:
        return target.copy()
    return current + delta * (max_step / n)


class SimArm:
    """Kinematic TCP model with speed/acceleration limits and command latency."""

    def __init__(self, T_base_tcp: np.ndarray | None = None, limits: ArmLimits | None = None,
                 latency_s: float = 0.0, start_time_ns: int = 0) -> None:
        if latency_s < 0 or not np.isfinite(latency_s):
            raise ValueError(f"SimArm: latency_s must be finite and >= 0, got {latency_s}")
        self.limits = limits or ArmLimits()
        self.latency_s = float(latency_s)
        self.time_ns = int(start_time_ns)
        T = np.eye(4) if T_base_tcp is None else np.asarray(T_base_tcp, dtype=float).copy()
        self._R = T[:3, :3].copy()
        self._p = T[:3, 3].copy()
        self._twist = np.zeros(6)  # actual (v, w), base frame
        self._target = np.zeros(6)  # commanded, in effect now
        self._pending: collections.deque[tuple[int, np.ndarray]] = collections.deque()
        self.status = ArmStatus.READY
        self.reason = ""

    # --- Arm interface ---------------------------------------------------------

    def state(self) -> ArmState:
        return ArmState(self.time_ns, self.T_base_tcp, self._twist.copy(), self.status, self.reason)

    def speed_base(self, twist_base: np.ndarray) -> bool:
        if self.status is not ArmStatus.READY:
            return False
        cmd = clamp_twist(twist_base, self.limits.max_linear_speed, self.limits.max_angular_speed)
        self._pending.append((self.time_ns + int(round(self.latency_s * 1e9)), cmd))
        return True

    def stop(self) -> None:
        """speedStop: decelerate to rest with the acceleration limits (also drops pending commands)."""
        self._pending.clear()
        self._target = np.zeros(6)

    # --- simulation ------------------------------------------------------------

    @property
    def T_base_tcp(self) -> np.ndarray:
        return make_T(self._R, self._p)

    @property
    def twist(self) -> np.ndarray:
        return self._twist.copy()

    def set_pose(self, T_base_tcp: np.ndarray) -> None:
        """Teleport (for setting up scenarios); velocity and pending commands are cleared."""
        T = np.asarray(T_base_tcp, dtype=float)
        self._R, self._p = T[:3, :3].copy(), T[:3, 3].copy()
        self._twist[:] = 0.0
        self._target[:] = 0.0
        self._pending.clear()

    def fault(self, status: ArmStatus, reason: str) -> None:
        """Enter a fault state (protective stop etc.): the arm stops at once (as a UR does)."""
        self.status, self.reason = status, reason
        self._pending.clear()
        self._target[:] = 0.0
        self._twist[:] = 0.0

    def enable(self) -> None:
        self.status, self.reason = ArmStatus.READY, ""

    def step(self, dt: float) -> None:
        """Advance the simulated clock by dt seconds and integrate the motion."""
        if not (dt > 0 and np.isfinite(dt)):
            raise ValueError(f"SimArm.step: dt must be finite and > 0, got {dt}")
        self.time_ns += int(round(dt * 1e9))
        while self._pending and self._pending[0][0] <= self.time_ns:
            self._target = self._pending.popleft()[1]
        lim = self.limits
        v = _limit_change(self._twist[:3], self._target[:3], lim.max_linear_accel * dt)
        w = _limit_change(self._twist[3:], self._target[3:], lim.max_angular_accel * dt)
        self._twist = np.concatenate([v, w])
        self._p = self._p + v * dt
        self._R = rotation_from_thetau(w * dt) @ self._R
