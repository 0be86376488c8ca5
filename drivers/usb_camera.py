"""USB/UVC camera through OpenCV (V4L2 on Linux), and video files / image sequences through the
same code path.

``USBCamera`` implements ``drivers.interfaces.Camera``. A grab thread reads continuously and keeps
only the newest frame, so a slow consumer never gets a stale one (V4L2 queues 4 buffers by default).
Frames are numbered by a counter of captured frames (gaps in the ids a consumer sees = frames it did
not take) and stamped on the ``time.monotonic_ns()`` clock:

- a V4L2 device: with the driver's buffer time, ``CAP_PROP_POS_MSEC`` (OpenCV's V4L2 backend returns
  the dequeued ``v4l2_buffer.timestamp`` in ms, which Linux takes on CLOCK_MONOTONIC, the clock of
  ``time.monotonic_ns()``), when it is plausible (:func:`buffer_time_ns`: not 0, not in the future,
  not older than ``MAX_BUFFER_AGE_NS``, increasing); else, frame by frame, the grab time;
- a file, or another backend: the grab time (``time.monotonic_ns()`` as soon as ``grab()`` returns):
  their ``CAP_PROP_POS_MSEC`` is a position in the stream, not a clock.

``timestamps`` (and ``info``) says which the frames got. Device settings (fourcc, exposure, gain,
focus, buffers) are set in the order V4L2 needs and read back with ``cap.get``: ``accepted`` holds
what the device reports, ``setting_differences`` what differs from what was asked.

Sources: a device index (``0``), a device path (``/dev/video0``, ``/dev/v4l/by-id/...``), a video
file (``run.avi``) or an image-sequence pattern (``frames/%04d.png``, read with ``cv2.CAP_IMAGES``).
A file is read as fast as the grab thread can go unless ``pace=True``, which paces it at ``fps``
(or the file's own rate), as a real camera would be.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
import time

import cv2
import numpy as np

from servocell.drivers.interfaces import CameraError, CameraIntrinsics, Frame, IntrinsicsUnavailable  # noqa: F401 (re-exported)


log = logging.getLogger(__name__)


# a buffer time older than this at grab time is not taken for one (another clock, a stale value)
MAX_BUFFER_AGE_NS = 2_000_000_000
_FUTURE_TOLERANCE_NS = 1_000_000  # CAP_PROP_POS_MSEC is a double of ms: allow rounding, not a clock ahead


def buffer_time_ns(pos_msec: float, grab_ns: int, previous_ns: int | None,
                   max_age_ns: int = MAX_BUFFER_AGE_NS) -> int | None:
    """The monotonic time (ns) of a frame from its V4L2 buffer timestamp (``CAP_PROP_POS_MSEC``, ms on
    CLOCK_MONOTONIC), or None when it is not plausible: 0 or negative (OpenCV before the first
    frame, a driver that does not stamp), not finite, after ``grab_ns`` (when ``grab()`` returned;
    another clock, e.g. CLOCK_REALTIME on old kernels), older than ``max_age_ns``, or not after the
    previous frame's (``previous_ns``: the property did not move)."""
    try:
        ms = float(pos_msec)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(ms) or ms <= 0.0:
        return None
    t = int(round(ms * 1e6))
    if t > grab_ns + _FUTURE_TOLERANCE_NS or grab_ns - t > max_age_ns:
        return None
    t = min(t, grab_ns)
    if previous_ns is not None and t <= previous_ns:
        return None
    return t


def _fourcc_str(v: float) -> str:
    """A FOURCC from ``cap.get(CAP_PROP_FOURCC)``; "" for none (0, -1: not supported)."""
    i = int(v) if math.isfinite(v) else 0
    if i <= 0:
        return ""
    s = "".join(chr((i >> (8 * k)) & 0xFF) for k in range(4))
    return s if s.isascii() and s.isprintable() else ""


V4L2_MANUAL, V4L2_AUTO = 1, 3  # V4L2_CID_EXPOSURE_AUTO: V4L2_EXPOSURE_MANUAL, V4L2_EXPOSURE_APERTURE_PRIORITY


def _auto_exposure(v: float) -> bool:
    """V4L2_CID_EXPOSURE_AUTO read back: 0 (auto) and 3 (aperture priority) expose by themselves; 1
    (manual) and 2 (shutter priority) hold the exposure time."""
    return int(v) in (0, 3)


def _same_setting(key: str, want, have) -> bool:
    if key in ("fourcc", "auto_exposure", "autofocus", "buffer_size"):
        return want == have
    if key == "exposure_s":  # V4L2 counts 100 us: half a unit, or 2 % of a long exposure
        return abs(float(have) - float(want)) <= max(0.5e-4, 0.02 * float(want))
    return abs(float(have) - float(want)) <= 0.5  # gain, focus: device units


def _show(key: str, v) -> str:
    if key == "exposure_s":
        return f"{float(v):.4g} s"
    if key == "fourcc":
        return repr(v) if v else "none"
    if isinstance(v, bool):
        return "on" if v else "off"
    return f"{v:g}" if isinstance(v, float) else str(v)


class USBCamera:
    """A camera (or file) behind ``cv2.VideoCapture``.

    source: device index, /dev/video* path, video file, or image-sequence pattern with ``%``.
    width, height, fps: requested capture settings (devices); ``fps`` also sets the pacing of files.
    fourcc: e.g. "MJPG", "YUYV", "GREY" (devices; set before the size, as V4L2 wants).
    exposure_s: manual exposure time in seconds (V4L2 ``exposure_time_absolute``, 100 us units;
      switches auto exposure off); ``auto_exposure=True`` switches it on instead, ``False`` (without
      ``exposure_s``) switches it off, holding the exposure the device has.
    gain: V4L2 ``gain`` (``CAP_PROP_GAIN``), in the device's units.
    autofocus: V4L2 ``focus_automatic_continuous`` (``CAP_PROP_AUTOFOCUS``); ``focus``: V4L2
      ``focus_absolute`` (``CAP_PROP_FOCUS``, device units; switches autofocus off).
    encoding: "bgr8" or "mono8" for the frames returned.
    intrinsics: a ``CameraIntrinsics`` or the path of a calibration file
      (``drivers.camera_calibration``); its size must match the frames.
    pace: pace a file at ``fps`` (default: False: files are read unpaced).
    loop: restart a file at its end.
    buffer_size: CAP_PROP_BUFFERSIZE for devices (the grab thread keeps only the newest anyway).
    The settings apply to devices; a file ignores them (``setting_differences`` says so).
    reopen_after_s: a device whose reads keep failing this long (unplugged, USB reset) is released
      and re-opened with the same settings, retrying with a back-off doubling up to
      ``reopen_backoff_max_s``; meanwhile ``read()`` times out and ``last_error`` says why.
    """

    def __init__(self, source: int | str | os.PathLike, *, name: str = "usb_camera",
                 width: int | None = None, height: int | None = None, fps: float | None = None,
                 fourcc: str | None = None, exposure_s: float | None = None,
                 auto_exposure: bool | None = None, gain: float | None = None,
                 autofocus: bool | None = None, focus: float | None = None, encoding: str = "bgr8",
                 intrinsics: CameraIntrinsics | str | os.PathLike | None = None,
                 pace: bool = False, loop: bool = False, buffer_size: int | None = 1,
                 api_preference: int | None = None, reopen_after_s: float = 1.0,
                 reopen_backoff_max_s: float = 5.0):
        if encoding not in ("bgr8", "mono8"):
            raise ValueError(f"USBCamera: encoding must be 'bgr8' or 'mono8', got {encoding!r}")
        if fourcc is not None and len(fourcc) != 4:
            raise ValueError(f"USBCamera: fourcc must be 4 characters, got {fourcc!r}")
        if fps is not None and not fps > 0:
            raise ValueError(f"USBCamera: fps must be > 0, got {fps}")
        for key, v in (("exposure_s", exposure_s), ("gain", gain), ("focus", focus)):
            if v is not None and not (math.isfinite(v) and (v > 0 if key == "exposure_s" else v >= 0)):
                raise ValueError(f"USBCamera: {key} must be finite and {'> 0' if key == 'exposure_s' else '>= 0'}, "
                                 f"got {v}")
        if exposure_s is not None and auto_exposure:
            raise ValueError("USBCamera: exposure_s is a manual exposure: it contradicts auto_exposure=True")
        if focus is not None and autofocus:
            raise ValueError("USBCamera: focus fixes the lens: it contradicts autofocus=True")
        if buffer_size is not None and buffer_size < 1:
            raise ValueError(f"USBCamera: buffer_size must be >= 1, got {buffer_size}")
        self.name = name
        self.source = source
        self.width, self.height, self.fps = width, height, fps
        self.fourcc = fourcc
        self.exposure_s = exposure_s
        self.auto_exposure = auto_exposure
        self.gain = gain
        self.autofocus = autofocus
        self.focus = focus
        self.encoding = encoding
        self.pace = pace
        self.loop = loop
        self.buffer_size = buffer_size
        self.reopen_after_s = float(reopen_after_s)
        self.reopen_backoff_max_s = float(reopen_backoff_max_s)
        self.reopens = 0
        self._kind, self._open_arg, self._api = self._classify(source, api_preference)
        self._intrinsics_src = intrinsics
        self._intrinsics: CameraIntrinsics | None = None
        if isinstance(intrinsics, CameraIntrinsics):
            self._intrinsics = intrinsics
        elif intrinsics is not None:
            from servocell.drivers.camera_calibration import load_intrinsics

            self._intrinsics = load_intrinsics(intrinsics)  # CalibrationError names the file
        self._cap: cv2.VideoCapture | None = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._last_returned_id = -1
        self._next_id = 0
        self._ended = False
        self.last_error: str | None = None
        self.actual: dict[str, object] = {}  # what the backend reports after configuration
        self.accepted: dict[str, object] = {}  # the asked settings as the device reports them (cv2 get)
        self.setting_differences: list[str] = []  # asked vs accepted, in words
        self.frames_captured = 0
        self.buffer_stamped = 0  # frames stamped with the device's buffer time
        self.grab_stamped = 0  # frames stamped with the grab time
        self._last_buffer_ns: int | None = None
        self._last_stamp_ns = 0
        self._grab_reason = ""  # why the frames are stamped at grab time

    # --- Camera protocol -----------------------------------------------------------

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            raise IntrinsicsUnavailable(f"{self.name}: no intrinsics: pass intrinsics= (a CameraIntrinsics or a "
                              "calibration file) to USBCamera")
        return self._intrinsics

    def asked(self) -> dict[str, object]:
        """The device settings asked for (None: left as the device has them), in the [camera] keys."""
        want_auto = self.auto_exposure if self.auto_exposure is not None else (
            False if self.exposure_s is not None else None)
        want_af = self.autofocus if self.autofocus is not None else (False if self.focus is not None else None)
        asked = {"fourcc": self.fourcc, "buffer_size": self.buffer_size, "auto_exposure": want_auto,
                 "exposure_s": self.exposure_s, "gain": self.gain, "autofocus": want_af, "focus": self.focus}
        return {k: v for k, v in asked.items() if v is not None}

    @property
    def timestamps(self) -> str:
        """Which time the frames carry (device buffer time or grab time), and why."""
        if self.buffer_stamped == 0 and self.grab_stamped == 0:
            return "no frame yet"
        buf = ("device buffer time (V4L2 buffer timestamp through CAP_PROP_POS_MSEC, CLOCK_MONOTONIC)"
               if self.buffer_stamped else "")
        grab = f"grab time (time.monotonic_ns() when grab() returned: {self._grab_reason})" if self.grab_stamped else ""
        if buf and grab:
            return f"{buf} for {self.buffer_stamped} frames, {grab} for {self.grab_stamped}"
        return buf or grab

    @property
    def info(self) -> dict[str, object]:
        """What the backend reports (size, fps, fourcc, backend), the settings asked and accepted, how
        they differ, and the timestamps' source."""
        return {**self.actual, "source": self._describe(), "is_device": self._kind == "device",
                "asked": self.asked(), "accepted": dict(self.accepted),
                "differences": list(self.setting_differences), "timestamps": self.timestamps}

    @property
    def is_file(self) -> bool:
        return self._kind in ("file", "images")

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def ended(self) -> bool:
        """True once a file has been read to its end (without ``loop``) or the grab thread died."""
        return self._ended

    def start(self) -> None:
        """Open the source, apply the settings, start the grab thread. Raises CameraError."""
        if self.running:
            return
        cap = cv2.VideoCapture(self._open_arg, self._api)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"{self.name}: cannot open {self._describe()} "
                              f"(cv2.VideoCapture(..., {self._api_name()}) returned isOpened() False)")
        try:
            self._configure(cap)
            self._check_intrinsics_size()
        except Exception:
            cap.release()
            raise
        self._cap = cap
        self._ended = False
        self.last_error = None
        self._running.set()
        self._thread = threading.Thread(target=self._grab_loop, name=f"{self.name}-grab", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop and join the grab thread and release the capture. Idempotent."""
        self._running.clear()
        t, self._thread = self._thread, None
        if t is not None:
            t.join(timeout=5.0)
            if t.is_alive():  # a backend read blocked; release anyway
                log.warning("%s: grab thread did not stop within 5 s", self.name)
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()
        with self._cond:
            self._latest = None  # stopped: nothing is fresh any more
            self._cond.notify_all()

    def close(self) -> None:
        """Release the device for good (the same as :meth:`stop`: nothing else is held)."""
        self.stop()

    def read(self, timeout_s: float = 1.0) -> Frame | None:
        """The newest frame newer than the last one returned, waiting up to ``timeout_s``;
        None on timeout or when the source has ended. Never a stale frame."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while True:
                f = self._latest
                if f is not None and f.frame_id > self._last_returned_id:
                    self._last_returned_id = f.frame_id
                    return f
                if self._ended or not self.running:
                    return None
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def __enter__(self) -> "USBCamera":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- internals -------------------------------------------------------------------

    @staticmethod
    def _classify(source, api_preference):
        linux = sys.platform.startswith("linux")
        dev_api = cv2.CAP_V4L2 if linux else cv2.CAP_ANY
        if isinstance(source, (int, np.integer)) or (isinstance(source, str) and source.isdigit()):
            return "device", int(source), api_preference if api_preference is not None else dev_api
        s = os.fspath(source)
        if s.startswith("/dev/"):
            return "device", s, api_preference if api_preference is not None else dev_api
        if "%" in s:
            return "images", s, api_preference if api_preference is not None else cv2.CAP_IMAGES
        return "file", s, api_preference if api_preference is not None else cv2.CAP_ANY

    def _describe(self) -> str:
        s = self.source
        if self._kind == "device":
            extra = "" if isinstance(self._open_arg, int) or os.path.exists(self._open_arg) else ": no such device"
            return f"camera device {s!r}{extra}"
        if self._kind == "images":
            first = None
            try:
                first = self._open_arg % 0, self._open_arg % 1
            except (TypeError, ValueError):
                return f"image sequence {s!r}: bad pattern (use e.g. frames/%04d.png)"
            if not any(os.path.exists(p) for p in first):
                return f"image sequence {s!r}: no {first[0]!r} or {first[1]!r}"
            return f"image sequence {s!r}"
        if not os.path.exists(self._open_arg):
            return f"video file {s!r}: no such file"
        return f"video file {s!r}"

    def _api_name(self) -> str:
        return {cv2.CAP_V4L2: "CAP_V4L2", cv2.CAP_IMAGES: "CAP_IMAGES", cv2.CAP_ANY: "CAP_ANY"}.get(
            self._api, str(self._api))

    def _configure(self, cap: cv2.VideoCapture) -> None:
        refused: set[str] = set()

        def put(key: str, prop: int, value: float) -> None:
            if not cap.set(prop, value):
                refused.add(key)

        asked = self.asked()
        if self._kind == "device":
            if self.buffer_size is not None:
                put("buffer_size", cv2.CAP_PROP_BUFFERSIZE, self.buffer_size)
            if self.fourcc is not None:  # before the size: V4L2 picks sizes per format
                put("fourcc", cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc))
                if self.fourcc in ("GREY", "Y800", "Y16 "):
                    cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
            if self.width is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            if self.height is not None:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            if self.fps is not None:
                cap.set(cv2.CAP_PROP_FPS, self.fps)
            # the mode first: a UVC camera refuses exposure_time_absolute while in auto exposure
            if asked.get("auto_exposure") is not None:
                put("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_AUTO if asked["auto_exposure"] else V4L2_MANUAL)
            if self.exposure_s is not None:
                put("exposure_s", cv2.CAP_PROP_EXPOSURE, self.exposure_s * 1e4)  # 100 us units
            if self.gain is not None:
                put("gain", cv2.CAP_PROP_GAIN, self.gain)
            if asked.get("autofocus") is not None:  # before the focus: it is inactive under autofocus
                put("autofocus", cv2.CAP_PROP_AUTOFOCUS, 1 if asked["autofocus"] else 0)
            if self.focus is not None:
                put("focus", cv2.CAP_PROP_FOCUS, self.focus)
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.actual = {"width": w, "height": h, "fps": float(cap.get(cv2.CAP_PROP_FPS)),
                       "fourcc": _fourcc_str(cap.get(cv2.CAP_PROP_FOURCC)),
                       "backend": cap.getBackendName()}
        self.accepted, self.setting_differences = self._read_back(cap, asked, refused)
        for d in self.setting_differences:
            log.warning("%s: %s", self.name, d)
        if self._kind == "device":
            for key, want in (("width", self.width), ("height", self.height)):
                if want is not None and self.actual[key] != want:
                    raise CameraError(f"{self.name}: {self._describe()} gives {key} {self.actual[key]}, "
                                      f"asked for {want}")
            if self.fps is not None and abs(float(self.actual["fps"]) - self.fps) > 0.5:
                log.warning("%s: asked for %.1f fps, device says %.1f", self.name, self.fps, self.actual["fps"])
        elif (self.width is not None and self.width != w) or (self.height is not None and self.height != h):
            raise CameraError(f"{self.name}: {self._describe()} is {w}x{h}, asked for "
                              f"{self.width}x{self.height} (files are not resized)")

    def _read_back(self, cap: cv2.VideoCapture, asked: dict, refused: set[str]) -> tuple[dict, list[str]]:
        """The asked settings as the device reports them, and the differences in words."""
        if not asked:
            return {}, []
        if self._kind != "device":
            named = [k for k in asked if k != "buffer_size"]  # the driver's own default: a file has no buffers
            return {}, ([f"{', '.join(named)}: not applied: {self._describe()} is not a camera device"] if named else [])
        got: dict[str, object] = {}
        for key in asked:
            if key == "fourcc":
                got[key] = _fourcc_str(cap.get(cv2.CAP_PROP_FOURCC))
            elif key == "buffer_size":
                got[key] = int(cap.get(cv2.CAP_PROP_BUFFERSIZE))
            elif key == "auto_exposure":
                got[key] = _auto_exposure(cap.get(cv2.CAP_PROP_AUTO_EXPOSURE))
            elif key == "exposure_s":
                got[key] = float(cap.get(cv2.CAP_PROP_EXPOSURE)) * 1e-4
            elif key == "gain":
                got[key] = float(cap.get(cv2.CAP_PROP_GAIN))
            elif key == "autofocus":
                got[key] = bool(cap.get(cv2.CAP_PROP_AUTOFOCUS))
            elif key == "focus":
                got[key] = float(cap.get(cv2.CAP_PROP_FOCUS))
        diffs = []
        for key, want in asked.items():
            have = got[key]
            if not _same_setting(key, want, have):
                what = "refused it (cv2 set returned False) and reports" if key in refused else "reports"
                diffs.append(f"{key}: asked {_show(key, want)}, the device {what} {_show(key, have)}")
            elif key in refused:
                diffs.append(f"{key}: the device refused it (cv2 set returned False) but reports {_show(key, have)}")
        return got, diffs

    def _check_intrinsics_size(self) -> None:
        intr = self._intrinsics
        w, h = self.actual.get("width"), self.actual.get("height")
        if intr is None or not w or not h:
            return
        if (intr.width, intr.height) != (w, h):
            src = self._intrinsics_src if not isinstance(self._intrinsics_src, CameraIntrinsics) else "given"
            raise CameraError(f"{self.name}: intrinsics ({src}) are for {intr.width}x{intr.height}, "
                              f"but {self._describe()} gives {w}x{h}")

    def _period_s(self) -> float | None:
        if not (self.is_file and self.pace):
            return None
        fps = self.fps or float(self.actual.get("fps") or 0.0)
        if not fps > 0:
            raise CameraError(f"{self.name}: pace=True but no fps given and {self._describe()} has none")
        return 1.0 / fps

    def _convert(self, img: np.ndarray) -> np.ndarray:
        if img.dtype != np.uint8:  # 16-bit mono etc.
            img = cv2.convertScaleAbs(img, alpha=255.0 / max(1, int(img.max())))
        if img.ndim == 3 and img.shape[2] == 1:
            img = img[:, :, 0]
        if self.encoding == "mono8":
            if img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
        elif img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
        return np.ascontiguousarray(img)

    def _reopen(self, cap: cv2.VideoCapture) -> bool:
        """Release and re-open a device with the same settings (grab thread only)."""
        cap.release()
        try:
            if not cap.open(self._open_arg, self._api):
                return False
            self._configure(cap)
        except (CameraError, cv2.error) as exc:
            self.last_error = f"re-open: {exc}"
            cap.release()
            return False
        self.reopens += 1
        log.warning("%s: %s re-opened", self.name, self._describe())
        return True

    def _stamp(self, cap: cv2.VideoCapture, grab_ns: int) -> int:
        """The frame's time: the device's buffer time where it is one (module docstring), else ``grab_ns``."""
        t = None
        if self._kind != "device":
            if not self._grab_reason:
                self._grab_reason = (f"{self._describe()}: its CAP_PROP_POS_MSEC is a position in the file, "
                                     "not a clock")
        elif self.actual.get("backend") != "V4L2":
            if not self._grab_reason:
                self._grab_reason = (f"the {self.actual.get('backend')} backend's CAP_PROP_POS_MSEC is not the V4L2 "
                                     "buffer time")
        else:
            pos = cap.get(cv2.CAP_PROP_POS_MSEC)
            t = buffer_time_ns(pos, grab_ns, self._last_buffer_ns)
            if t is None:
                self._grab_reason = (f"CAP_PROP_POS_MSEC = {pos:.3f} ms is not a plausible buffer time on the "
                                     f"monotonic clock (0, ahead of it, more than {MAX_BUFFER_AGE_NS / 1e9:g} s old "
                                     "or not increasing)")
            else:
                self._last_buffer_ns = t
        if t is None:
            self.grab_stamped += 1
            t = grab_ns
        else:
            self.buffer_stamped += 1
        t = max(t, self._last_stamp_ns + 1)  # strictly increasing, whichever source stamped the last one
        self._last_stamp_ns = t
        return t

    def _grab_loop(self) -> None:
        cap = self._cap
        assert cap is not None
        period = self._period_s()
        next_t = time.monotonic()
        failures = 0
        first_failure = next_reopen = 0.0
        backoff = 0.1
        try:
            while self._running.is_set():
                if period is not None:
                    delay = next_t - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    next_t = max(next_t + period, time.monotonic() - period)
                ok = cap.grab()
                t_ns = time.monotonic_ns()
                if ok:
                    ok, img = cap.retrieve()
                    if ok and img is not None:
                        t_ns = self._stamp(cap, t_ns)
                if not ok or img is None:
                    if self.is_file:
                        if self.loop and self.frames_captured > 0:
                            cap.release()  # rewind by re-opening: works for videos and sequences
                            if cap.open(self._open_arg, self._api):
                                continue
                            self.last_error = f"{self._describe()}: cannot re-open to loop"
                        break  # end of file
                    now = time.monotonic()
                    if failures == 0:
                        first_failure, next_reopen, backoff = now, now + self.reopen_after_s, 0.1
                    failures += 1
                    self.last_error = f"{self._describe()}: read failed ({failures} in a row)"
                    if failures in (1, 10, 100) or failures % 1000 == 0:
                        log.warning("%s: %s", self.name, self.last_error)
                    if now >= next_reopen:
                        if self._reopen(cap):
                            failures = 0
                            continue
                        next_reopen = time.monotonic() + backoff
                        backoff = min(2.0 * backoff, self.reopen_backoff_max_s)
                        self.last_error = (f"{self._describe()}: read failing for {now - first_failure:.1f} s, "
                                           f"re-open failed; next try in {next_reopen - time.monotonic():.1f} s")
                    time.sleep(0.01)
                    continue
                failures = 0
                frame = Frame(self._convert(img), t_ns, self._next_id, self.name, self.encoding)
                self._next_id += 1
                self.frames_captured += 1
                with self._cond:
                    self._latest = frame  # newest wins: the previous one is dropped if unread
                    self._cond.notify_all()
        except Exception as exc:  # never die silently
            self.last_error = f"grab thread: {type(exc).__name__}: {exc}"
            log.exception("%s: grab thread failed", self.name)
        finally:
            with self._cond:
                self._ended = True
                self._cond.notify_all()
