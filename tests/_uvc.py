"""An emulated UVC camera behind OpenCV's V4L2 backend, at the interface the driver uses:
``cv2.VideoCapture`` (open, set, get, grab, retrieve, getBackendName).

There is no V4L2 device on the machines the tests run on (no /dev/video*, no v4l2loopback), so the
device side of ``USBCamera`` cannot run for real; this stands in for it with what OpenCV's V4L2
backend and a UVC camera do, as ``v4l2-ctl --list-ctrls`` lists them:

- controls with a range and a step: ``exposure_time_absolute`` (100 us units, 3..2047),
  ``gain`` (0..255), ``focus_absolute`` (0..250, step 5); values are clamped and rounded to the step,
  as the uvcvideo driver does;
- ``auto_exposure`` is a menu (1 manual, 3 aperture priority; others refused), and while it is 3
  ``exposure_time_absolute`` is inactive: setting it fails (OpenCV's ``set`` returns False);
  likewise ``focus_absolute`` under ``focus_automatic_continuous`` = 1;
- pixel formats MJPG and YUYV (another FOURCC: refused, the format unchanged), 640x480 and 320x240,
  30 or 60 fps; ``CAP_PROP_BUFFERSIZE`` 1..10 (OpenCV's MAX_V4L_BUFFERS);
- ``CAP_PROP_POS_MSEC``: 0 before the first frame, then the dequeued buffer's timestamp
  (``1000 * tv_sec + tv_usec / 1000``, the start of the frame on CLOCK_MONOTONIC, ``latency_s``
  before the buffer is dequeued); ``clock="realtime"`` stamps on CLOCK_REALTIME (old kernels),
  ``clock="none"`` leaves it 0 (a driver that does not stamp).

Each frame carries its number (:func:`numbered`, :func:`decode`); ``buffer_ns`` maps a frame's
number to its buffer time (ns, truncated to the microsecond as ``timeval`` is).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

CONTROLS = {  # cv2 property: (min, max, step)
    cv2.CAP_PROP_EXPOSURE: (3, 2047, 1),
    cv2.CAP_PROP_GAIN: (0, 255, 1),
    cv2.CAP_PROP_FOCUS: (0, 250, 5),
}
FORMATS = ("MJPG", "YUYV")
SIZES = ((640, 480), (320, 240))
RATES = (30.0, 60.0)


BITS, BLOCK = 16, 16


def numbered(i: int, w: int, h: int) -> np.ndarray:
    """A BGR frame carrying ``i`` in a row of black/white blocks."""
    img = np.full((h, w, 3), 60, np.uint8)
    for b in range(BITS):
        img[0:BLOCK, b * BLOCK:(b + 1) * BLOCK] = 255 if (i >> b) & 1 else 0
    return img


def decode(img: np.ndarray) -> int:
    mono = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return sum(1 << b for b in range(BITS) if mono[4:BLOCK - 4, b * BLOCK + 4:(b + 1) * BLOCK - 4].mean() > 128)


def fourcc_int(s: str) -> int:
    return int(cv2.VideoWriter_fourcc(*s))


class EmulatedUVC:
    """Replaces ``cv2.VideoCapture`` (monkeypatch ``cv2.VideoCapture``); ``EmulatedUVC.last`` is the
    latest instance, so a test can look at the device's state. Class attributes set the device."""

    clock = "monotonic"  # "monotonic" | "realtime" | "none"
    latency_s = 0.004  # start of frame -> buffer dequeued
    initial_auto_exposure = 3  # the modes the device opens in (what it kept from its last user)
    initial_autofocus = 1
    last: "EmulatedUVC | None" = None

    def __init__(self, *args):
        EmulatedUVC.last = self
        self.sets: list[tuple[int, float]] = []  # every set() call, in order
        self.buffer_ns: dict[int, int] = {}
        self._open = False
        self.open(*args)

    # --- cv2.VideoCapture -------------------------------------------------------------

    def open(self, source, api=None):
        self._open = True
        self.format, self.size, self.fps = "YUYV", (640, 480), 30.0
        self.buffers = 4
        self.ctrl = {cv2.CAP_PROP_EXPOSURE: 156, cv2.CAP_PROP_GAIN: 0, cv2.CAP_PROP_FOCUS: 0}
        self.auto_exposure = self.initial_auto_exposure
        self.autofocus = self.initial_autofocus
        self._n = 0
        self._pos_msec = 0.0
        self._next_t = time.monotonic()
        return True

    def isOpened(self):
        return self._open

    def release(self):
        self._open = False

    def getBackendName(self):
        return "V4L2"

    def set(self, prop, value):
        self.sets.append((prop, value))
        if prop == cv2.CAP_PROP_FOURCC:
            fmt = "".join(chr((int(value) >> (8 * k)) & 0xFF) for k in range(4))
            if fmt not in FORMATS:
                return False
            self.format = fmt
            return True
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            axis = 0 if prop == cv2.CAP_PROP_FRAME_WIDTH else 1
            match = [s for s in SIZES if s[axis] == int(value)]
            if not match:
                return False
            self.size = match[0]
            return True
        if prop == cv2.CAP_PROP_FPS:
            self.fps = min(RATES, key=lambda r: abs(r - value))
            return True
        if prop == cv2.CAP_PROP_BUFFERSIZE:
            if not 1 <= int(value) <= 10:
                return False
            self.buffers = int(value)
            return True
        if prop == cv2.CAP_PROP_AUTO_EXPOSURE:
            if int(value) not in (1, 3):
                return False
            self.auto_exposure = int(value)
            return True
        if prop == cv2.CAP_PROP_AUTOFOCUS:
            self.autofocus = 1 if value else 0
            return True
        if prop in CONTROLS:
            if (prop == cv2.CAP_PROP_EXPOSURE and self.auto_exposure == 3) or (
                    prop == cv2.CAP_PROP_FOCUS and self.autofocus):
                return False  # an inactive control: VIDIOC_S_CTRL fails
            lo, hi, step = CONTROLS[prop]
            v = min(max(float(value), lo), hi)
            self.ctrl[prop] = int(lo + round((v - lo) / step) * step)
            return True
        return False

    def get(self, prop):
        if prop == cv2.CAP_PROP_FOURCC:
            return float(fourcc_int(self.format))
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(self.size[0])
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(self.size[1])
        if prop == cv2.CAP_PROP_FPS:
            return self.fps
        if prop == cv2.CAP_PROP_BUFFERSIZE:
            return float(self.buffers)
        if prop == cv2.CAP_PROP_AUTO_EXPOSURE:
            return float(self.auto_exposure)
        if prop == cv2.CAP_PROP_AUTOFOCUS:
            return float(self.autofocus)
        if prop in CONTROLS:
            return float(self.ctrl[prop])
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self._pos_msec
        return -1.0  # OpenCV's V4L2 backend for a property it does not know

    def grab(self):
        if not self._open:
            return False
        delay = self._next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self._next_t = max(self._next_t + 1.0 / self.fps, time.monotonic())
        self._n += 1
        mono_ns = time.monotonic_ns() - int(self.latency_s * 1e9)
        us = (mono_ns if self.clock != "realtime" else time.time_ns() - int(self.latency_s * 1e9)) // 1000
        tv_sec, tv_usec = divmod(us, 1_000_000)
        self.buffer_ns[self._n] = us * 1000
        self._pos_msec = 0.0 if self.clock == "none" else 1000.0 * tv_sec + tv_usec / 1000.0
        return True

    def retrieve(self):
        return True, numbered(self._n, *self.size)

    def read(self):
        return (self.retrieve() if self.grab() else (False, None))
