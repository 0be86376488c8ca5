"""A camera serving frames given in advance (ReplayCamera)."""

from __future__ import annotations

import time

import numpy as np

from servocell.drivers.interfaces import Frame


class ReplayCamera:
    """Frames given in advance (a list of images), served at ``fps``, stamped now (bench, tests)."""

    needs_pacing = True

    def __init__(self, images, fps: float = 60.0, name: str = "cam0") -> None:
        self.images = images
        self.fps = fps
        self.name = name
        self._i = 0
        self._k = 0
        self.playing = False  # holds the first image until the cell runs (set by the camera node)

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    @property
    def intrinsics(self):
        raise AttributeError("no intrinsics")

    def read(self, timeout_s: float = 1.0):
        img = np.asarray(self.images[self._k % len(self.images)])
        if self.playing:
            self._k += 1
        self._i += 1
        return Frame(img, time.monotonic_ns(), self._i, self.name, "mono8" if img.ndim == 2 else "bgr8")
