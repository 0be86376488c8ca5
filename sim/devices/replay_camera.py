"""A camera serving frames given in advance (ReplayCamera)."""

from __future__ import annotations

import time

import numpy as np

from servocell.drivers.interfaces import CameraIntrinsics, Frame, IntrinsicsUnavailable


class ReplayCamera:
    """Frames given in advance (a list of images), one per read, in a loop, stamped now (bench,
    tests). It gives a frame at once on every read: whoever reads it paces it. Implements
    drivers.interfaces.Camera (without intrinsics)."""

    def __init__(self, images, name: str = "cam0") -> None:
        if len(images) == 0:
            raise ValueError("ReplayCamera: no images")
        self.images = images
        self.name = name
        self._i = 0

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass

    @property
    def intrinsics(self) -> CameraIntrinsics:
        raise IntrinsicsUnavailable(f"{self.name}: a replay camera has no intrinsics")

    def read(self, timeout_s: float = 1.0) -> Frame:
        img = np.asarray(self.images[self._i % len(self.images)])
        self._i += 1
        return Frame(img, time.monotonic_ns(), self._i, self.name, "mono8" if img.ndim == 2 else "bgr8")
