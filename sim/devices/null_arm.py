"""An Arm that records what it is told (NullArm)."""

from __future__ import annotations

import time

import numpy as np

from servocell.drivers.interfaces import ArmLimits, ArmState


class NullArm:
    """An Arm that records what it is told (bench, tests); implements drivers.interfaces.Arm."""

    def __init__(self) -> None:
        self.limits = ArmLimits()
        self.sent = 0
        self.stops = 0

    def state(self) -> ArmState:
        return ArmState(time.monotonic_ns(), np.eye(4))

    def enable(self, timeout_s: float) -> bool:
        return True

    def speed_base(self, twist_base, expires_ns: int | None = None) -> bool:
        self.sent += 1
        return True

    def speed_camera(self, twist_camera, expires_ns: int | None = None) -> bool:
        self.sent += 1
        return True

    def stop(self) -> None:
        self.stops += 1

    def close(self) -> None:
        pass
