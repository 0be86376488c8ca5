"""A UR-like arm whose TCP follows commanded base-frame twists, as ``speedL`` does.

Model (what a UR controller does with speedL, simplified to the TCP):
- the command is a TCP twist (v, w) in the base frame; it takes effect ``latency_s`` after it is given;
- the commanded twist is clamped to the speed limits (direction kept);
- the actual twist moves toward the commanded one with bounded linear / angular acceleration
  (the change of v and of w are each norm-limited per step, so a ramp keeps its direction);
- the pose integrates exactly for a piecewise-constant twist over a step:
  p <- p + v dt,  R <- exp([w]x dt) R  (w in the base frame, so it left-multiplies).

The arm keeps its own simulated clock (``time_ns``), advanced by :meth:`step`, so closed loops can
run faster or slower than real time. It implements :class:`drivers.interfaces.Arm` (its times,
such as ``expires_ns``, on that clock).
"""

from __future__ import annotations

import collections

import numpy as np

from servocell.drivers.interfaces import ArmLimits, ArmState, ArmStatus, clamp_twist
from servocell.servo.geometry import camera_twist_to_base, make_T, rotation_from_thetau


def _limit_change(current: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    delta = target - current
    n = np.linalg.norm(delta)
    if n <= max_step:
        return target.copy()
    return current + delta * (max_step / n)


class SimArm:
    """Kinematic TCP model with speed/acceleration limits and command latency."""

    def __init__(self, T_base_tcp: np.ndarray | None = None, limits: ArmLimits | None = None,
                 latency_s: float = 0.0, start_time_ns: int = 0, T_tcp_camera: np.ndarray | None = None) -> None:
        if latency_s < 0 or not np.isfinite(latency_s):
            raise ValueError(f"SimArm: latency_s must be finite and >= 0, got {latency_s}")
        self.limits = limits or ArmLimits()
        self.latency_s = float(latency_s)
        self.time_ns = int(start_time_ns)
        # the frame speed_camera moves, in the TCP frame (identity: the TCP itself)
        self.T_tcp_camera = np.eye(4) if T_tcp_camera is None else np.asarray(T_tcp_camera, dtype=float).copy()
        T = np.eye(4) if T_base_tcp is None else np.asarray(T_base_tcp, dtype=float).copy()
        self._R = T[:3, :3].copy()
        self._p = T[:3, 3].copy()
        self._twist = np.zeros(6)  # actual (v, w), base frame
        self._target = np.zeros(6)  # commanded, in effect now
        self._target_expires_ns: int | None = None
        self._pending: collections.deque[tuple[int, np.ndarray, int | None]] = collections.deque()
        self.status = ArmStatus.READY
        self.reason = ""

    # --- Arm interface (times: the simulated clock, time_ns) -------------------

    def state(self) -> ArmState:
        return ArmState(self.time_ns, self.T_base_tcp, self._twist.copy(), self.status, self.reason)

    def speed_base(self, twist_base: np.ndarray, expires_ns: int | None = None) -> bool:
        """Command a TCP twist in the base frame, in effect after ``latency_s`` and until the
        simulated clock reaches ``expires_ns`` (then the arm decelerates to rest). Refused (False)
        when not READY, non-finite or already expired."""
        tw = np.asarray(twist_base, dtype=float).reshape(6)
        if self.status is not ArmStatus.READY or not np.all(np.isfinite(tw)):
            return False
        if expires_ns is not None and not expires_ns > self.time_ns:
            return False
        cmd = clamp_twist(tw, self.limits.max_linear_speed, self.limits.max_angular_speed)
        self._pending.append((self.time_ns + int(round(self.latency_s * 1e9)), cmd, expires_ns))
        return True

    def speed_camera(self, twist_camera: np.ndarray, expires_ns: int | None = None) -> bool:
        """Command a twist of the camera (``T_tcp_camera``) in the camera frame; see :meth:`speed_base`."""
        tw = np.asarray(twist_camera, dtype=float).reshape(6)
        if not np.all(np.isfinite(tw)):
            return False
        return self.speed_base(camera_twist_to_base(tw, self.T_base_tcp, self.T_tcp_camera), expires_ns)

    def stop(self) -> None:
        """speedStop: decelerate to rest with the acceleration limits (also drops pending commands)."""
        self._pending.clear()
        self._target = np.zeros(6)
        self._target_expires_ns = None

    def enable(self, timeout_s: float = 0.0) -> bool:
        """Clear a fault: READY at once (``timeout_s`` is not needed by the model)."""
        self.status, self.reason = ArmStatus.READY, ""
        return True

    def close(self) -> None:
        """Nothing to release: the arm stops."""
        self.stop()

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
        self._target = np.zeros(6)
        self._target_expires_ns = None
        self._pending.clear()

    def fault(self, status: ArmStatus, reason: str) -> None:
        """Enter a fault state (protective stop etc.): the arm stops at once (as a UR does)."""
        self.status, self.reason = status, reason
        self._pending.clear()
        self._target = np.zeros(6)
        self._target_expires_ns = None
        self._twist[:] = 0.0

    def step(self, dt: float) -> None:
        """Advance the simulated clock by dt seconds and integrate the motion."""
        if not (dt > 0 and np.isfinite(dt)):
            raise ValueError(f"SimArm.step: dt must be finite and > 0, got {dt}")
        self.time_ns += int(round(dt * 1e9))
        while self._pending and self._pending[0][0] <= self.time_ns:
            _, self._target, self._target_expires_ns = self._pending.popleft()
        if self._target_expires_ns is not None and self.time_ns >= self._target_expires_ns:
            self._target, self._target_expires_ns = np.zeros(6), None
        lim = self.limits
        v = _limit_change(self._twist[:3], self._target[:3], lim.max_linear_accel * dt)
        w = _limit_change(self._twist[3:], self._target[3:], lim.max_angular_accel * dt)
        self._twist = np.concatenate([v, w])
        self._p = self._p + v * dt
        self._R = rotation_from_thetau(w * dt) @ self._R
