"""Simulated laser pointer: a ray rigidly fixed to the camera, switched on and off.

The ray is ``X(s) = origin + s * direction`` (s >= 0) in the *camera frame*. Because the origin is not
the optical centre, the image of the spot moves along a fixed line as the depth of the hit surface
changes: the image of the ray, the "laser epipolar line" of [AEH01] (section 4.2). In homogeneous
pixels it is the line through K o and K d (the image of the origin and the vanishing point of the
ray): l ~ (K o) x (K d) ~ K^-T (o x d).

Implements :class:`drivers.interfaces.Laser`. The World renders the spot and provides its ground
truth; ``gone()`` emulates the device disappearing (on/off then fail, state GONE).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from servocell.drivers.interfaces import LaserState, LaserStatus
from servocell.sim.byte_link import ByteLink
from servocell.sim.camera import image_line


class SimLaser:
    def __init__(self, origin=(0.05, 0.0, 0.0), direction=(0.0, 0.0, 1.0), spot_sigma_px: float = 1.5,
                 spot_peak: float = 255.0, clock: Callable[[], int] | None = None, on: bool = False) -> None:
        o = np.asarray(origin, float).reshape(3)
        d = np.asarray(direction, float).reshape(3)
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d)) and np.linalg.norm(d) > 1e-12):
            raise ValueError(f"SimLaser: origin must be finite and direction non-zero, got {o}, {d}")
        if not (spot_sigma_px > 0 and np.isfinite(spot_sigma_px)):
            raise ValueError(f"SimLaser: spot_sigma_px must be > 0, got {spot_sigma_px}")
        if not (0 <= spot_peak <= 1e4):
            raise ValueError(f"SimLaser: spot_peak must be in [0, 1e4], got {spot_peak}")
        self.origin = o
        self.direction = d / np.linalg.norm(d)
        self.spot_sigma_px = float(spot_sigma_px)
        self.spot_peak = float(spot_peak)
        self.clock = clock or (lambda: 0)
        self._on = bool(on)
        self._gone = False
        self._t = self.clock()

    # --- drivers.interfaces.Laser ------------------------------------------------------------

    def on(self) -> bool:
        if self._gone:
            return False
        self._on, self._t = True, self.clock()
        return True

    def off(self) -> bool:
        if self._gone:
            return False
        self._on, self._t = False, self.clock()
        return True

    def state(self) -> LaserState:
        if self._gone:
            return LaserState(LaserStatus.GONE, self._t, "simulated device vanished")
        return LaserState(LaserStatus.ON if self._on else LaserStatus.OFF, self._t)

    # --- simulation ----------------------------------------------------------------------

    @property
    def is_on(self) -> bool:
        return self._on and not self._gone

    def gone(self, gone: bool = True) -> None:
        """Emulate the device vanishing (True) or coming back (False, off)."""
        self._gone, self._t, self._on = gone, self.clock(), False

    def epipolar_line(self, K: np.ndarray) -> np.ndarray | None:
        """(a, b, c), a^2 + b^2 = 1: the image line every spot lies on (ideal pinhole pixels).
        None if the ray passes through the optical centre (the spot then never moves)."""
        return image_line(self.origin, self.direction, K)

    def point_at_depth(self, z: float) -> np.ndarray:
        """The point of the ray at camera depth z (camera frame)."""
        if abs(self.direction[2]) < 1e-12:
            raise ValueError("SimLaser: ray parallel to the image plane")
        s = (z - self.origin[2]) / self.direction[2]
        return self.origin + s * self.direction



class LaserBeamLink(ByteLink):
    """One byte, memory-mapped, between the laser firmware emulator and the simulated camera.

    In the simulated cell the firmware (sim.laser_firmware, in the runtime's process) and the camera
    that renders the spot (sim/devices/cell_camera.py SimCellCamera, in the camera node's process) are apart: the
    firmware switches the beam here (``on()`` / ``off()``: the ``laser`` object it drives) and the
    camera reads ``is_on`` before each render. So the spot in the image follows what the real driver
    commanded over the serial line, and nothing else. ``LaserBeamLink()`` creates the link file (its
    owner removes it on ``close()``; ``create=True`` creates it at ``path``); ``LaserBeamLink(path)``
    attaches to an existing one."""

    def __init__(self, path: str | None = None, create: bool = False) -> None:
        super().__init__(path, create, prefix="servocell-beam-",
                         missing="no laser link {path} (is the firmware emulator running?)")

    def on(self) -> bool:
        self.value = 1
        return True

    def off(self) -> bool:
        self.value = 0
        return True

    @property
    def is_on(self) -> bool:
        return self.value == 1

