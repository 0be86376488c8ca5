"""Luxonis OAK camera through DepthAI v3.

``OakCamera`` implements ``drivers.interfaces.Camera``: a ``dai.node.Camera`` on a board socket,
one output at the requested size, fps and type (BGR888i for bgr8, GRAY8 for mono8), read through a
host queue of size 1 that drops old frames (newest wins). Timestamps come from
``ImgFrame.getTimestamp(CameraExposureOffset.MIDDLE)``, which DepthAI already maps to the host's
monotonic clock (the same clock as ``time.monotonic_ns()``); ``frame_id`` is the device's sequence
number, so gaps are frames the host did not take (after a stop and a start, which restart the
device's numbering, it continues from the last id: ids never go back).

Intrinsics: given (``intrinsics=``), else those of the first frame's ``getTransformation()``
(DepthAI 3 tracks every crop and scale from the calibrated sensor to the output, a sensor mode that
crops the sensor included: :func:`intrinsics_from_frame`), else, when no frame comes within
``FIRST_FRAME_TIMEOUT_S`` of the start or it carries no calibrated transformation, the device's
calibration (EEPROM) converted for the output size and resize mode by ``intrinsics_from_calibration``
(both pure, testable with objects built on the host). ``intrinsics_source`` says which.

Settings (exposure_s with iso, auto_exposure, autofocus, focus) go in the Camera node's
``initialControl`` (:func:`apply_initial_control`); each frame reports the exposure time, ISO and
lens position the device used, which ``accepted`` and ``setting_differences`` compare with the asked.

``replay=`` swaps the device camera for a host-only ``ReplayVideo`` node (``dai.Pipeline(False)``),
so the queue -> Frame path runs without a device (tests, offline runs).

With no device, ``start()`` raises ``CameraError`` after ``search_timeout_s`` (it sets
``DEPTHAI_SEARCH_TIMEOUT``; DepthAI's default search takes ~11.5 s).
"""

from __future__ import annotations

import datetime
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np

from servocell.drivers.interfaces import CameraIntrinsics, Frame
from servocell.drivers.interfaces import CameraError, IntrinsicsUnavailable

log = logging.getLogger(__name__)

RESIZE_MODES = ("crop", "stretch", "letterbox")
FIRST_FRAME_TIMEOUT_S = 3.0  # start() waits this long for the frame whose transformation gives the intrinsics
ISO_RANGE = (100, 1600)  # depthai's CameraControl.setManualExposure: "usual range 100..1600"
LENS_RANGE = (0, 255)  # CameraControl.setManualFocus


def _dai():
    os.environ.setdefault("DEPTHAI_DISABLE_FEEDBACK", "1")
    import depthai as dai

    return dai


def _socket(dai, socket):
    if not isinstance(socket, str):
        return socket
    name = socket.upper()
    try:
        return getattr(dai.CameraBoardSocket, name)
    except AttributeError:
        raise CameraError(f"unknown board socket {socket!r} (CAM_A, CAM_B, CAM_C, ...)") from None


def distortion_from_depthai(coeffs, model_name: str = "Perspective") -> tuple[float, ...]:
    """DepthAI's 14 coefficients (k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tx ty, OpenCV's rational model)
    -> the 5 or 8 that ``CameraIntrinsics`` holds. Raises CameraError for what it cannot hold."""
    if model_name != "Perspective":
        raise CameraError(f"distortion model {model_name} is not supported (need Perspective, i.e. OpenCV "
                          "radial-tangential/rational)")
    c = [float(v) for v in coeffs]
    if len(c) < 4:
        raise CameraError(f"expected at least 4 distortion coefficients, got {len(c)}")
    if any(abs(v) > 0 for v in c[8:]):
        raise CameraError(f"thin-prism/tilt distortion terms {c[8:]} are not supported")
    c = (c + [0.0] * 8)[:8]
    return tuple(c[:5]) if not any(c[5:8]) else tuple(c)


def scale_intrinsics(K, src_size: tuple[int, int], dst_size: tuple[int, int],
                     resize_mode: str = "crop") -> np.ndarray:
    """The camera matrix of an image resized from ``src_size`` to ``dst_size`` (w, h) the way DepthAI's
    ``ImgResizeMode`` does it: ``crop`` (scale to cover, centre crop), ``stretch`` (scale each axis),
    ``letterbox`` (scale to fit, centre pad). Coordinates scale as DepthAI's own ``ImgTransformation``
    and ``CalibrationHandler.getCameraIntrinsics`` do: x_dst = s * x_src + offset."""
    if resize_mode not in RESIZE_MODES:
        raise ValueError(f"resize_mode must be one of {RESIZE_MODES}, got {resize_mode!r}")
    K = np.asarray(K, float)
    (w0, h0), (w, h) = src_size, dst_size
    if resize_mode == "stretch":
        sx, sy = w / w0, h / h0
        ox = oy = 0.0
    else:
        s = max(w / w0, h / h0) if resize_mode == "crop" else min(w / w0, h / h0)
        sx = sy = s
        ox, oy = (w - s * w0) / 2.0, (h - s * h0) / 2.0
    out = np.eye(3)
    out[0, 0], out[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    out[0, 1] = K[0, 1] * sx
    out[0, 2] = K[0, 2] * sx + ox
    out[1, 2] = K[1, 2] * sy + oy
    return out


def intrinsics_from_calibration(calib, socket="CAM_A", width: int | None = None, height: int | None = None,
                                resize_mode: str = "crop") -> CameraIntrinsics:
    """``CameraIntrinsics`` of the output (width x height) of camera ``socket`` from a
    ``dai.CalibrationHandler`` (from ``device.readCalibration()`` or built on the host).

    The calibration's own size is the full sensor view; the output is assumed to be that view resized
    with ``resize_mode`` (a sensor mode that crops the sensor is not accounted for: prefer
    ``intrinsics_from_transformation`` on a frame from the device when that matters)."""
    dai = _dai()
    sock = _socket(dai, socket)
    try:
        K0, w0, h0 = calib.getDefaultIntrinsics(sock)
        coeffs = calib.getDistortionCoefficients(sock)
        model = calib.getDistortionModel(sock)
    except RuntimeError as exc:
        raise CameraError(f"no calibration for camera {sock.name} in the device's EEPROM: {exc}") from exc
    w, h = int(width or w0), int(height or h0)
    K = scale_intrinsics(K0, (int(w0), int(h0)), (w, h), resize_mode)
    try:
        return CameraIntrinsics.from_K(K, w, h, distortion_from_depthai(coeffs, model.name))
    except ValueError as exc:
        raise CameraError(f"bad calibration for camera {sock.name}: {exc}") from exc


def intrinsics_from_transformation(transformation) -> CameraIntrinsics:
    """``CameraIntrinsics`` from an ``ImgFrame.getTransformation()`` (DepthAI v3 tracks the crops and
    scales from the calibrated sensor to each output, so this is exact for a device frame)."""
    K = np.asarray(transformation.getIntrinsicMatrix(), float)
    w, h = transformation.getSize()
    model = transformation.getDistortionModel()
    coeffs = transformation.getDistortionCoefficients()
    if not coeffs:
        coeffs = [0.0] * 5
    try:
        return CameraIntrinsics.from_K(K, int(w), int(h), distortion_from_depthai(coeffs, model.name))
    except ValueError as exc:
        raise CameraError(f"frame transformation has no usable intrinsics: {exc}") from exc


def intrinsics_from_frame(msg) -> CameraIntrinsics | None:
    """The intrinsics of an ``ImgFrame`` from its ``getTransformation()`` (DepthAI 3), or None when it
    has none that describes a calibrated camera for this image: no such method (DepthAI 2), an invalid
    transformation, one of another size than the image, or an uncalibrated one (an identity camera
    matrix: a host-made or replayed frame). A calibrated one with a model ``CameraIntrinsics`` cannot
    hold raises CameraError (intrinsics_from_transformation)."""
    get = getattr(msg, "getTransformation", None)
    if get is None:
        return None
    t = get()
    if t is None or not t.isValid():
        return None
    w, h = (int(v) for v in t.getSize())
    if (w, h) != (int(msg.getWidth()), int(msg.getHeight())):
        return None
    K = np.asarray(t.getIntrinsicMatrix(), float)
    if K.shape != (3, 3) or np.allclose(K, np.eye(3)):
        return None
    return intrinsics_from_transformation(t)


def apply_initial_control(ctrl, *, exposure_s: float | None = None, iso: int | None = None,
                          auto_exposure: bool | None = None, autofocus: bool | None = None,
                          focus: int | None = None) -> list[str]:
    """Put the settings in a ``dai.CameraControl`` (a Camera node's ``initialControl``); returns what
    was set, in words. exposure_s with iso: manual exposure (``setManualExposure(us, iso)``);
    auto_exposure True: auto exposure, False: auto exposure locked where it is; focus: autofocus off,
    the lens at that position (focus lock); autofocus True: continuous, False: off (the lens stays)."""
    dai = _dai()
    done = []
    if (exposure_s is None) != (iso is None):
        raise ValueError("exposure_s and iso go together (setManualExposure(us, iso))")
    if exposure_s is not None:
        us = int(round(exposure_s * 1e6))
        ctrl.setManualExposure(us, int(iso))
        done.append(f"manual exposure {us} us at ISO {int(iso)}")
    elif auto_exposure is True:
        ctrl.setAutoExposureEnable()
        done.append("auto exposure")
    elif auto_exposure is False:
        ctrl.setAutoExposureLock(True)
        done.append("auto exposure locked")
    if focus is not None:
        ctrl.setAutoFocusMode(dai.CameraControl.AutoFocusMode.OFF)
        ctrl.setManualFocus(int(focus))
        done.append(f"focus locked at lens position {int(focus)}")
    elif autofocus is True:
        ctrl.setAutoFocusMode(dai.CameraControl.AutoFocusMode.CONTINUOUS_VIDEO)
        done.append("continuous autofocus")
    elif autofocus is False:
        ctrl.setAutoFocusMode(dai.CameraControl.AutoFocusMode.OFF)
        done.append("autofocus off")
    return done


def reported_settings(msg) -> dict[str, object]:
    """What an ``ImgFrame`` says the sensor used: exposure_s, iso, focus (lens position)."""
    return {"exposure_s": msg.getExposureTime().total_seconds(), "iso": int(msg.getSensitivity()),
            "focus": int(msg.getLensPosition())}


def setting_differences(asked: dict, reported: dict | None) -> list[str]:
    """The asked settings that the frames do not show, in words (auto_exposure and autofocus are not
    reported by a frame: not compared)."""
    out = []
    compared = {k: v for k, v in asked.items() if k in ("exposure_s", "iso", "focus")}
    if not compared:
        return out
    if reported is None:
        return [f"{', '.join(compared)}: no frame yet to read them back from"]
    for key, want in compared.items():
        have = reported[key]
        if key == "exposure_s":
            same = abs(have - want) <= max(10e-6, 0.02 * want)
            show = f"asked {want * 1e3:.3g} ms, the frames report {have * 1e3:.3g} ms"
        elif key == "iso":
            same = abs(have - want) <= 0.05 * want
            show = f"asked {want}, the frames report {have}"
        else:
            same = abs(have - want) <= 1
            show = f"asked lens position {want}, the frames report {have}"
        if not same:
            out.append(f"{key}: {show}")
    return out


def _ns(td: datetime.timedelta) -> int:
    return (td.days * 86_400 + td.seconds) * 1_000_000_000 + td.microseconds * 1_000


class OakCamera:
    """An OAK camera (colour or mono) at a resolution and fps, or a host-only replay of a video.

    socket: board socket ("CAM_A" colour on most OAKs, "CAM_B"/"CAM_C" the mono pair on OAK-D).
    width, height, fps: the output; the sensor mode is chosen by DepthAI to cover it.
    encoding: "bgr8" (BGR888i output) or "mono8" (GRAY8 output).
    resize_mode: how the output is cut from the sensor view: "crop", "stretch" or "letterbox".
    device_id: a device's id or IP to open a given one; None: the first found.
    search_timeout_s: how long to look for a device before CameraError.
    intrinsics: override, a ``CameraIntrinsics`` or a calibration file (else the first frame's
      transformation, else the device's calibration; a replay has none without it).
    exposure_s, iso: a manual exposure (seconds, ISO 100-1600: both or neither); auto_exposure: True
      auto, False locked where the auto exposure put it; focus: lens position 0-255 (autofocus off:
      focus lock); autofocus: True continuous, False off. Through the Camera node's initialControl;
      a replay has no sensor: they are not applied there.
    replay: path of a video to replay host-only instead of a device camera.
    loop: loop the replay.
    """

    def __init__(self, *, name: str = "oak", socket: str = "CAM_A", width: int = 1280, height: int = 800,
                 fps: float = 30.0, encoding: str = "bgr8", resize_mode: str = "crop",
                 device_id: str | None = None, search_timeout_s: float = 3.0,
                 intrinsics: CameraIntrinsics | str | os.PathLike | None = None,
                 replay: str | os.PathLike | None = None, loop: bool = False, exposure_s: float | None = None,
                 iso: int | None = None, auto_exposure: bool | None = None, autofocus: bool | None = None,
                 focus: int | None = None):
        if encoding not in ("bgr8", "mono8"):
            raise ValueError(f"OakCamera: encoding must be 'bgr8' or 'mono8', got {encoding!r}")
        if resize_mode not in RESIZE_MODES:
            raise ValueError(f"OakCamera: resize_mode must be one of {RESIZE_MODES}, got {resize_mode!r}")
        if not (width > 0 and height > 0 and fps > 0):
            raise ValueError(f"OakCamera: need width, height, fps > 0, got {width}x{height} @ {fps}")
        if (exposure_s is None) != (iso is None):
            raise ValueError("OakCamera: exposure_s and iso go together (depthai's setManualExposure(us, iso))")
        if exposure_s is not None and not (1e-6 <= exposure_s <= 1.0 / fps):
            raise ValueError(f"OakCamera: exposure_s must be within 1 us and a frame (1/fps = {1.0 / fps:.4g} s), "
                             f"got {exposure_s}")
        if iso is not None and not ISO_RANGE[0] <= iso <= ISO_RANGE[1]:
            raise ValueError(f"OakCamera: iso must be within {ISO_RANGE[0]}-{ISO_RANGE[1]}, got {iso}")
        if focus is not None and not LENS_RANGE[0] <= focus <= LENS_RANGE[1]:
            raise ValueError(f"OakCamera: focus (lens position) must be within {LENS_RANGE[0]}-{LENS_RANGE[1]}, "
                             f"got {focus}")
        if exposure_s is not None and auto_exposure:
            raise ValueError("OakCamera: exposure_s is a manual exposure: it contradicts auto_exposure=True")
        if focus is not None and autofocus:
            raise ValueError("OakCamera: focus locks the lens: it contradicts autofocus=True")
        self.name = name
        self.socket = socket
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.encoding = encoding
        self.resize_mode = resize_mode
        self.device_id = device_id
        self.search_timeout_s = float(search_timeout_s)
        self.replay = Path(replay) if replay is not None else None
        self.loop = loop
        if intrinsics is not None and not isinstance(intrinsics, CameraIntrinsics):
            from servocell.drivers.camera_calibration import load_intrinsics

            intrinsics = load_intrinsics(intrinsics)  # CalibrationError names the file
        self._intrinsics = intrinsics
        self._given_intrinsics = intrinsics
        self.intrinsics_source = "given" if intrinsics is not None else "none yet"
        self.settings = {k: v for k, v in (("exposure_s", exposure_s), ("iso", iso), ("auto_exposure", auto_exposure),
                                           ("autofocus", autofocus), ("focus", focus)) if v is not None}
        self.applied: list[str] = []  # what went in the initialControl, in words
        self._reported: dict | None = None  # the newest frame's exposure, ISO, lens position
        self._pending = None  # the frame start() read for its transformation, until read() takes it
        self._pipeline = None
        self._device = None
        self._queue = None
        self._last_id = -1  # the last frame_id handed out
        self._last_seq = -1  # the last device sequence number handed out, in this pipeline
        self._id_base = 0  # frame_id = _id_base + the device's sequence number
        self._ended = False
        self._read_lock = threading.Lock()
        self.calibration = None  # dai.CalibrationHandler once started on a device
        self.device_info: str | None = None

    # --- Camera protocol ---------------------------------------------------------

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            raise IntrinsicsUnavailable(
                f"{self.name}: no intrinsics yet: they are read from the device's calibration in start()"
                + (" (a replay has none: pass intrinsics=)" if self.replay else ""))
        return self._intrinsics

    @property
    def running(self) -> bool:
        return self._pipeline is not None and not self._ended

    @property
    def accepted(self) -> dict[str, object]:
        """What the newest frame reports the sensor used (exposure_s, iso, focus); {} before a frame."""
        return dict(self._reported or {})

    @property
    def setting_differences(self) -> list[str]:
        """The asked settings the frames do not show, in words (a replay: not applied)."""
        if self.replay is not None and self.settings:
            return [f"{', '.join(self.settings)}: not applied: a replay has no sensor"]
        return setting_differences(self.settings, self._reported)

    @property
    def info(self) -> dict[str, object]:
        return {"device": self.device_info, "asked": dict(self.settings), "applied": list(self.applied),
                "accepted": self.accepted, "differences": self.setting_differences,
                "intrinsics": self.intrinsics_source,
                "timestamps": "device time of the exposure's middle, mapped by DepthAI to the host's monotonic clock"}

    def start(self) -> None:
        """Build and start the pipeline. Raises CameraError (no device, bad file, bad settings)."""
        if self._pipeline is not None:
            return
        dai = _dai()
        frame_type = dai.ImgFrame.Type.GRAY8 if self.encoding == "mono8" else dai.ImgFrame.Type.BGR888i
        try:
            if self.replay is not None:
                pipeline, out = self._build_replay(dai, frame_type)
            else:
                pipeline, out = self._build_device(dai, frame_type)
            self._queue = out.createOutputQueue(maxSize=1, blocking=False)
            self._id_base, self._last_seq = self._last_id + 1, -1  # a new pipeline numbers from 0 again
            pipeline.start()
            if self._given_intrinsics is None:
                self._intrinsics_from_first_frame()
        except CameraError:
            self._close()
            raise
        except RuntimeError as exc:
            self._close()
            raise CameraError(f"{self.name}: cannot start the DepthAI pipeline: {exc}") from exc
        self._pipeline = pipeline
        self._ended = False

    def stop(self) -> None:
        """Stop the pipeline and close the device. Idempotent."""
        self._close()

    def close(self) -> None:
        """Release the device for good (the same as :meth:`stop`: nothing else is held)."""
        self._close()

    def read(self, timeout_s: float = 1.0) -> Frame | None:
        """The newest frame newer than the last returned, within ``timeout_s``; None on timeout or
        once the stream has ended."""
        with self._read_lock:
            return self._read(timeout_s)

    def _intrinsics_from_first_frame(self) -> None:
        """Wait for the first frame; its transformation gives the intrinsics when it has a calibrated
        one (else those of the calibration stay). The frame is kept for the first read()."""
        try:
            msg = self._queue.get(datetime.timedelta(seconds=FIRST_FRAME_TIMEOUT_S))
        except Exception as exc:  # MessageQueue.QueueException: closed (a replay that ended already)
            log.warning("%s: no first frame (%s): intrinsics from the %s", self.name, exc, self.intrinsics_source)
            return
        if msg is None:
            log.warning("%s: no frame within %.0f s of the start: intrinsics from the %s", self.name,
                        FIRST_FRAME_TIMEOUT_S, self.intrinsics_source)
            return
        intr = intrinsics_from_frame(msg)
        if intr is not None:
            self._intrinsics = intr
            self.intrinsics_source = "the frames' transformation (ImgFrame.getTransformation)"
        self._pending = msg

    def _read(self, timeout_s: float) -> Frame | None:
        q = self._queue
        if q is None or self._ended:
            return None
        if self._pending is not None:  # the first frame, unless a newer one came meanwhile
            msg, self._pending = self._pending, None
            try:
                newer = q.tryGet()
            except Exception:  # noqa: BLE001 - closed: the pending frame is still the newest
                newer = None
            msg = newer if newer is not None else msg
            seq = int(msg.getSequenceNum())
            if seq > self._last_seq:
                return self._hand_out(msg, seq)
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                msg = q.get(datetime.timedelta(seconds=remaining))
            except Exception as exc:  # MessageQueue.QueueException: the pipeline closed the queue
                if "closed" in str(exc).lower():
                    self._ended = True
                    return None
                raise CameraError(f"{self.name}: reading the output queue failed: {exc}") from exc
            if msg is None:
                return None
            seq = int(msg.getSequenceNum())
            if seq <= self._last_seq:  # cannot happen with a FIFO, but never hand out a stale frame
                continue
            return self._hand_out(msg, seq)

    def _hand_out(self, msg, seq: int) -> Frame:
        frame = self._to_frame(dai_msg=msg, seq=self._id_base + seq)
        self._last_seq, self._last_id = seq, frame.frame_id
        return frame

    def __enter__(self) -> "OakCamera":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- internals ------------------------------------------------------------------

    def _to_frame(self, dai_msg, seq: int) -> Frame:
        if self.replay is None:
            try:
                self._reported = reported_settings(dai_msg)
            except (AttributeError, RuntimeError):
                pass
        img = dai_msg.getCvFrame()
        if self.encoding == "mono8" and img.ndim == 3:
            import cv2

            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif self.encoding == "bgr8" and img.ndim == 2:
            import cv2

            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        try:
            dai = _dai()
            ts = dai_msg.getTimestamp(dai.CameraExposureOffset.MIDDLE)
        except (TypeError, RuntimeError):
            ts = dai_msg.getTimestamp()
        return Frame(np.ascontiguousarray(img, dtype=np.uint8), _ns(ts), seq, self.name, self.encoding)

    def _build_replay(self, dai, frame_type):
        path = self.replay
        assert path is not None
        if not path.is_file():
            raise CameraError(f"{self.name}: replay file {str(path)!r} not found")
        pipeline = dai.Pipeline(False)  # host only: no device search
        node = pipeline.create(dai.node.ReplayVideo)
        node.setReplayVideoFile(path)
        node.setOutFrameType(frame_type)
        node.setSize((self.width, self.height))
        node.setFps(self.fps)
        node.setLoop(self.loop)
        self._pipeline = pipeline
        self.device_info = f"replay {path}"
        if self._given_intrinsics is None:
            self.intrinsics_source = "none (a replay has no calibration: pass intrinsics=)"
        return pipeline, node.out

    def _build_device(self, dai, frame_type):
        sock = _socket(dai, self.socket)
        timeout_ms = str(max(1, int(self.search_timeout_s * 1000)))
        previous = os.environ.get("DEPTHAI_SEARCH_TIMEOUT")
        os.environ["DEPTHAI_SEARCH_TIMEOUT"] = timeout_ms  # read by DepthAI at each search
        t0 = time.monotonic()
        try:
            if self.device_id is not None:
                self._device = dai.Device(dai.DeviceInfo(self.device_id))
                pipeline = dai.Pipeline(self._device)
            else:
                pipeline = dai.Pipeline()  # connects to the first device found
                self._device = pipeline.getDefaultDevice()
        except RuntimeError as exc:
            which = f"OAK device {self.device_id!r} not" if self.device_id else "no OAK device"
            raise CameraError(f"{self.name}: {which} found within {time.monotonic() - t0:.1f} s "
                              f"(DEPTHAI_SEARCH_TIMEOUT={timeout_ms} ms): {exc}") from exc
        finally:
            if previous is None:
                os.environ.pop("DEPTHAI_SEARCH_TIMEOUT", None)
            else:
                os.environ["DEPTHAI_SEARCH_TIMEOUT"] = previous
        self._pipeline = pipeline
        try:
            self.device_info = f"{self._device.getDeviceName()} {self._device.getDeviceId()}"
        except Exception:
            self.device_info = "OAK"
        if self._given_intrinsics is None:
            self.calibration = self._device.readCalibration()
            self._intrinsics = intrinsics_from_calibration(self.calibration, sock, self.width, self.height,
                                                           self.resize_mode)
            self.intrinsics_source = f"the device's calibration, scaled to {self.width}x{self.height} ({self.resize_mode})"
        cam = pipeline.create(dai.node.Camera).build(sock)
        self.applied = apply_initial_control(cam.initialControl, **self.settings)
        mode = {"crop": dai.ImgResizeMode.CROP, "stretch": dai.ImgResizeMode.STRETCH,
                "letterbox": dai.ImgResizeMode.LETTERBOX}[self.resize_mode]
        out = cam.requestOutput((self.width, self.height), type=frame_type, resizeMode=mode, fps=self.fps)
        return pipeline, out

    def _close(self) -> None:
        p, self._pipeline = self._pipeline, None
        if p is not None:
            try:
                p.stop()
                if hasattr(p, "wait"):
                    p.wait()
            except Exception as exc:  # closing must not raise
                log.debug("%s: pipeline stop: %s", self.name, exc)
        d, self._device = self._device, None
        if d is not None:
            try:
                d.close()
            except Exception:
                pass
        self._queue = None
        self._pending = None
        self._ended = True
