"""The small interfaces that real and simulated hardware both implement.

Nothing here knows about servoing. Real drivers (``drivers/ur.py``, ``drivers/usb_camera.py``,
``drivers/oak_camera.py``, ``drivers/laser.py``) and the simulated ones in ``sim/`` implement
these, so the tracker, the servo core and the cell runtime are written once.

Units: SI. Time: monotonic nanoseconds (``time.monotonic_ns()``), stamped at capture.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

# --- camera --------------------------------------------------------------------


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics with optional OpenCV radial-tangential distortion (k1, k2, p1, p2, k3)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(vals)):
            raise ValueError(f"CameraIntrinsics: non-finite value in fx, fy, cx, cy = {vals}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"CameraIntrinsics: focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"CameraIntrinsics: image size must be > 0, got {self.width}x{self.height}")
        if len(self.distortion) not in (4, 5, 8):
            raise ValueError(f"CameraIntrinsics: distortion needs 4, 5 or 8 coefficients, got {len(self.distortion)}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(c != 0.0 for c in self.distortion)

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int, distortion=(0.0, 0.0, 0.0, 0.0, 0.0)) -> "CameraIntrinsics":
        K = np.asarray(K, dtype=float)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height),
                   tuple(float(c) for c in distortion))


@dataclass(frozen=True)
class Frame:
    """One image as every camera (real or synthetic) returns it.

    image: uint8 array, (h, w) for ``mono8`` or (h, w, 3) for ``bgr8``.
    timestamp_ns: monotonic ns at capture (exposure middle where the device says so).
    frame_id: counter from the camera, increasing by one per captured frame (gaps = drops).
    """

    image: np.ndarray
    timestamp_ns: int
    frame_id: int
    camera: str = "camera"
    encoding: str = "mono8"

    def __post_init__(self) -> None:
        if self.image.dtype != np.uint8:
            raise ValueError(f"Frame: image must be uint8, got {self.image.dtype}")
        expected_ndim = {"mono8": 2, "bgr8": 3}.get(self.encoding)
        if expected_ndim is None:
            raise ValueError(f"Frame: unknown encoding {self.encoding!r} (mono8 or bgr8)")
        if self.image.ndim != expected_ndim or (self.encoding == "bgr8" and self.image.shape[2] != 3):
            raise ValueError(f"Frame: image shape {self.image.shape} does not match encoding {self.encoding}")

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    def mono(self) -> np.ndarray:
        """The image as mono8 (converted from BGR with OpenCV's weights if needed)."""
        if self.encoding == "mono8":
            return self.image
        import cv2

        return cv2.cvtColor(self.image, cv2.COLOR_BGR2GRAY)


class CameraError(RuntimeError):
    """A camera could not be opened, configured or read."""


class IntrinsicsUnavailable(CameraError, AttributeError):
    """The camera has no intrinsics (an AttributeError too, so ``hasattr`` and protocol checks
    on Python 3.11 see a missing attribute instead of failing)."""


@runtime_checkable
class Camera(Protocol):
    """A source of frames. ``read`` blocks up to ``timeout_s`` for a frame newer than the last one
    returned, and returns None on timeout (never a stale frame)."""

    name: str

    def start(self) -> None:
        """Open the device and start capturing."""
        ...

    def stop(self) -> None:
        """Stop capturing (``start`` may be called again). Idempotent."""
        ...

    def read(self, timeout_s: float = 1.0) -> Frame | None: ...

    @property
    def intrinsics(self) -> CameraIntrinsics: ...

    def close(self) -> None:
        """Release the device for good. Idempotent."""
        ...


# --- arm -----------------------------------------------------------------------


class ArmStatus(str, enum.Enum):
    """What the arm can do now. Only READY accepts motion."""

    READY = "ready"  # connected, fresh state, program running, enabled
    DISABLED = "disabled"  # needs an operator re-enable (after a fault, a stop or a restart)
    STALE = "stale"  # state timestamp stopped advancing / commands too old
    PROTECTIVE_STOP = "protective_stop"
    EMERGENCY_STOP = "emergency_stop"
    PROGRAM_NOT_RUNNING = "program_not_running"
    DISCONNECTED = "disconnected"


@dataclass(frozen=True)
class ArmLimits:
    """Limits the arm driver enforces whatever the layer above asks for."""

    max_linear_speed: float = 0.25  # m/s, TCP
    max_angular_speed: float = 1.0  # rad/s
    max_linear_accel: float = 1.0  # m/s^2
    max_angular_accel: float = 4.0  # rad/s^2
    # m, base frame, TCP position; the default box stops at the base's plane (z = 0), never below it
    workspace_min: tuple[float, float, float] = (-1.0, -1.0, 0.0)
    workspace_max: tuple[float, float, float] = (1.0, 1.0, 1.2)
    command_timeout_s: float = 0.1  # stop if no fresh command for this long
    state_timeout_s: float = 0.05  # stop if the received state stops advancing for this long

    def __post_init__(self) -> None:
        for name in ("max_linear_speed", "max_angular_speed", "max_linear_accel", "max_angular_accel",
                     "command_timeout_s", "state_timeout_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"ArmLimits.{name} must be finite and > 0, got {v}")
        lo, hi = np.asarray(self.workspace_min, float), np.asarray(self.workspace_max, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError(f"ArmLimits: workspace_min {self.workspace_min} must be < workspace_max {self.workspace_max}")


@dataclass(frozen=True)
class ArmState:
    """Measured state. ``T_base_tcp``: TCP (flange + tool offset) pose in the base frame."""

    timestamp_ns: int
    T_base_tcp: np.ndarray
    tcp_twist: np.ndarray = field(default_factory=lambda: np.zeros(6))  # (v, w) in base frame
    status: ArmStatus = ArmStatus.READY
    reason: str = ""


def clamp_twist(twist: np.ndarray, max_linear: float, max_angular: float) -> np.ndarray:
    """Scale a twist (v, w) so that |v| <= max_linear and |w| <= max_angular, keeping its direction.

    A non-finite twist is replaced by zero: it must never reach an arm.
    """
    twist = np.asarray(twist, dtype=float).reshape(6)
    if not np.all(np.isfinite(twist)):
        return np.zeros(6)
    nv, nw = np.linalg.norm(twist[:3]), np.linalg.norm(twist[3:])
    scale = 1.0
    if nv > max_linear:
        scale = min(scale, max_linear / nv)
    if nw > max_angular:
        scale = min(scale, max_angular / nw)
    return twist * scale


@runtime_checkable
class Arm(Protocol):
    """An arm that follows TCP twists (v, w), as UR's speedL does. What the cell runtime calls.

    ``expires_ns`` (monotonic ns): when the data a command was computed from becomes too old; the
    arm stops by itself once it passes (None: only the arm's own command timeout applies)."""

    limits: ArmLimits

    def state(self) -> ArmState: ...

    def speed_base(self, twist_base: np.ndarray, expires_ns: int | None = None) -> bool:
        """Stream one TCP twist in the base frame; returns False if refused (not READY, not finite,
        already expired)."""
        ...

    def speed_camera(self, twist_camera: np.ndarray, expires_ns: int | None = None) -> bool:
        """Stream one camera twist in the camera frame (converted with the measured TCP pose and the
        arm's camera mounting); returns False if refused, as :meth:`speed_base`."""
        ...

    def stop(self) -> None:
        """Decelerate to rest (speedStop)."""
        ...

    def enable(self, timeout_s: float) -> bool:
        """Operator (re-)enable; True once READY."""
        ...

    def close(self) -> None:
        """Stop the arm and release the connection. Idempotent."""
        ...


# --- laser ---------------------------------------------------------------------


class LaserStatus(str, enum.Enum):
    ON = "on"
    OFF = "off"
    UNKNOWN = "unknown"  # no answer yet / answer not understood
    GONE = "gone"  # device vanished; driver is reconnecting


@dataclass(frozen=True)
class LaserState:
    status: LaserStatus
    timestamp_ns: int
    reason: str = ""


@runtime_checkable
class Laser(Protocol):
    def on(self) -> bool: ...

    def off(self) -> bool: ...

    def state(self) -> LaserState: ...
