"""USBCamera's device settings and frame timestamps (issue 17).

The file paths run OpenCV's real capture (FFmpeg on an .avi, CAP_IMAGES on a PNG sequence). The
device paths cannot run here (no V4L2 device, no v4l2loopback): they run against tests/_uvc.py, an
emulated UVC camera behind OpenCV's V4L2 backend at the cv2.VideoCapture interface (controls with
ranges and steps, inactive controls, buffer timestamps on CLOCK_MONOTONIC in CAP_PROP_POS_MSEC).
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from _uvc import EmulatedUVC, decode
from servocell.drivers.usb_camera import MAX_BUFFER_AGE_NS, USBCamera, buffer_time_ns

pytestmark = pytest.mark.timeout(30)

W, H, N = 160, 120, 30


@pytest.fixture
def uvc(monkeypatch):
    monkeypatch.setattr(EmulatedUVC, "clock", "monotonic")
    monkeypatch.setattr(EmulatedUVC, "last", None)
    monkeypatch.setattr(cv2, "VideoCapture", EmulatedUVC)
    return EmulatedUVC


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("vid") / "run.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (W, H))
    assert vw.isOpened()
    for i in range(N):
        img = np.full((H, W, 3), 40, np.uint8)
        cv2.circle(img, (20 + 4 * i, 60), 10, (255, 255, 255), -1)
        vw.write(img)
    vw.release()
    return path


def frames(cam, n: int, timeout_s: float = 2.0):
    out = []
    for _ in range(n):
        f = cam.read(timeout_s)
        assert f is not None, cam.last_error
        out.append(f)
    return out


# --- buffer time: the decision, table-driven ------------------------------------------------

NOW = 5_000_000_000_000  # ns: a machine up for 5000 s


@pytest.mark.parametrize("pos_msec, previous, expect", [
    (NOW / 1e6 - 8.0, None, NOW - 8_000_000),            # 8 ms before grab() returned: taken
    (NOW / 1e6 - 8.0, NOW - 40_000_000, NOW - 8_000_000),  # after the previous frame's
    (NOW / 1e6 + 0.0005, None, NOW),                     # rounding of the ms double: clamped to the grab time
    (0.0, None, None),                                   # OpenCV before the first frame / a driver that does not stamp
    (-1.0, None, None),                                  # a backend without the property
    (float("nan"), None, None),
    (NOW / 1e6 + 5.0, None, None),                       # ahead of the monotonic clock: another clock
    (1.7e12, None, None),                                # CLOCK_REALTIME in ms (2023 on): far ahead
    (NOW / 1e6 - 2500.0, None, None),                    # 2.5 s old: not this frame's
    (33.3, None, None),                                  # a file position: 33 ms after boot, no
    (NOW / 1e6 - 8.0, NOW - 8_000_000, None),            # did not move since the previous frame
])
def test_buffer_time_decision(pos_msec, previous, expect):
    assert buffer_time_ns(pos_msec, NOW, previous) == expect


def test_buffer_time_age_limit_is_a_parameter():
    assert buffer_time_ns(NOW / 1e6 - 1500.0, NOW, None) == NOW - 1_500_000_000  # within 2 s by default
    assert MAX_BUFFER_AGE_NS == 2_000_000_000
    assert buffer_time_ns(NOW / 1e6 - 1500.0, NOW, None, max_age_ns=1_000_000_000) is None


# --- settings on a (emulated) device ---------------------------------------------------------


def test_settings_reach_the_device_in_the_order_v4l2_needs_and_are_read_back(uvc):
    cam = USBCamera("/dev/video0", width=640, height=480, fps=30.0, fourcc="MJPG", exposure_s=0.005, gain=32,
                    autofocus=False, focus=100, buffer_size=2)
    with cam:
        dev = uvc.last
        assert frames(cam, 2)[0].image.shape == (480, 640, 3)
    assert dev.format == "MJPG" and dev.buffers == 2
    assert dev.auto_exposure == 1 and dev.ctrl[cv2.CAP_PROP_EXPOSURE] == 50  # 5 ms in 100 us units
    assert dev.ctrl[cv2.CAP_PROP_GAIN] == 32
    assert dev.autofocus == 0 and dev.ctrl[cv2.CAP_PROP_FOCUS] == 100
    order = [prop for prop, _ in dev.sets]
    # the format before the size; the mode before the exposure and the autofocus before the focus: the
    # device refuses a control that is inactive (the exposure under auto exposure, the focus under autofocus)
    assert order.index(cv2.CAP_PROP_FOURCC) < order.index(cv2.CAP_PROP_FRAME_WIDTH)
    assert order.index(cv2.CAP_PROP_AUTO_EXPOSURE) < order.index(cv2.CAP_PROP_EXPOSURE)
    assert order.index(cv2.CAP_PROP_AUTOFOCUS) < order.index(cv2.CAP_PROP_FOCUS)
    assert cam.accepted == {"fourcc": "MJPG", "buffer_size": 2, "auto_exposure": False, "exposure_s": pytest.approx(0.005),
                            "gain": 32.0, "autofocus": False, "focus": 100.0}
    assert cam.setting_differences == []
    info = cam.info
    assert info["backend"] == "V4L2" and info["fourcc"] == "MJPG" and info["is_device"]
    assert info["asked"]["exposure_s"] == 0.005 and info["differences"] == []


def test_what_the_device_does_not_take_is_named(uvc):
    cam = USBCamera("/dev/video0", fourcc="H264", exposure_s=0.0001, focus=123, gain=300, buffer_size=12)
    with cam:
        frames(cam, 1)
    d = "\n".join(cam.setting_differences)
    assert "fourcc: asked 'H264', the device refused it (cv2 set returned False) and reports 'YUYV'" in d
    assert "exposure_s: asked 0.0001 s, the device reports 0.0003 s" in d  # its minimum is 3 units
    assert "focus: asked 123, the device reports 125" in d  # its step is 5
    assert "gain: asked 300, the device reports 255" in d
    assert "buffer_size: asked 12, the device refused it (cv2 set returned False) and reports 4" in d
    assert len(cam.setting_differences) == 5  # auto_exposure (manual) and autofocus (off) were taken


def test_auto_exposure_and_autofocus_on(uvc, monkeypatch):
    monkeypatch.setattr(EmulatedUVC, "initial_auto_exposure", 1)  # a previous user left them off
    monkeypatch.setattr(EmulatedUVC, "initial_autofocus", 0)
    with USBCamera("/dev/video0", auto_exposure=True, autofocus=True) as cam:
        frames(cam, 1)
        dev = uvc.last
    assert dev.auto_exposure == 3 and dev.autofocus == 1
    assert cam.accepted == {"buffer_size": 1, "auto_exposure": True, "autofocus": True}
    assert cam.setting_differences == []


def test_auto_exposure_off_holds_the_exposure_the_device_has(uvc):
    with USBCamera("/dev/video0", auto_exposure=False) as cam:
        frames(cam, 1)
        dev = uvc.last
    assert dev.auto_exposure == 1 and dev.ctrl[cv2.CAP_PROP_EXPOSURE] == 156  # untouched
    assert cv2.CAP_PROP_EXPOSURE not in [prop for prop, _ in dev.sets]
    assert cam.accepted["auto_exposure"] is False and cam.setting_differences == []


def test_contradictory_settings_are_refused():
    with pytest.raises(ValueError, match="contradicts auto_exposure"):
        USBCamera(0, exposure_s=0.01, auto_exposure=True)
    with pytest.raises(ValueError, match="contradicts autofocus"):
        USBCamera(0, focus=10, autofocus=True)
    with pytest.raises(ValueError, match="gain must be finite"):
        USBCamera(0, gain=float("inf"))
    with pytest.raises(ValueError, match="buffer_size"):
        USBCamera(0, buffer_size=0)


# --- timestamps ----------------------------------------------------------------------------------


def test_a_v4l2_device_stamps_frames_with_its_buffer_time(uvc):
    with USBCamera("/dev/video0", fps=60.0) as cam:
        dev = uvc.last
        got = []
        for _ in range(8):
            f = cam.read(2.0)
            t_read = time.monotonic_ns()
            assert f is not None
            got.append((f, t_read))
    for f, t_read in got:
        # exactly the buffer's time (the microsecond of its timeval), before the frame was read
        assert f.timestamp_ns == dev.buffer_ns[decode(f.image)]
        assert f.timestamp_ns < t_read
    ts = [f.timestamp_ns for f, _ in got]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert cam.buffer_stamped >= 8 and cam.grab_stamped == 0
    assert cam.timestamps.startswith("device buffer time (V4L2 buffer timestamp through CAP_PROP_POS_MSEC")


@pytest.mark.parametrize("clock, words", [("realtime", "not a plausible buffer time"),
                                          ("none", "CAP_PROP_POS_MSEC = 0.000 ms")])
def test_a_buffer_time_not_on_the_monotonic_clock_falls_back_to_the_grab_time(uvc, monkeypatch, clock, words):
    monkeypatch.setattr(EmulatedUVC, "clock", clock)
    t0 = time.monotonic_ns()
    with USBCamera("/dev/video0", fps=60.0) as cam:
        fs = frames(cam, 4)
        dev = uvc.last
    t1 = time.monotonic_ns()
    assert all(t0 < f.timestamp_ns < t1 for f in fs)  # the monotonic clock, at grab time
    if clock == "none":  # later than the buffer time the device did not report
        assert all(f.timestamp_ns > dev.buffer_ns[decode(f.image)] for f in fs)
    assert cam.buffer_stamped == 0 and cam.grab_stamped >= 4
    assert cam.timestamps.startswith("grab time (time.monotonic_ns() when grab() returned") and words in cam.timestamps


def test_another_backend_is_stamped_at_grab_time(uvc, monkeypatch):
    monkeypatch.setattr(EmulatedUVC, "getBackendName", lambda self: "GSTREAMER")
    with USBCamera("/dev/video0", fps=60.0) as cam:
        frames(cam, 2)
    assert cam.buffer_stamped == 0
    assert "the GSTREAMER backend's CAP_PROP_POS_MSEC is not the V4L2 buffer time" in cam.timestamps


@pytest.mark.parametrize("kind", ["video", "sequence"])
def test_a_file_is_stamped_at_grab_time_and_ignores_device_settings(video, tmp_path, kind):
    if kind == "sequence":
        for i in range(5):
            cv2.imwrite(str(tmp_path / f"{i:04d}.png"), np.full((H, W, 3), 10 * i, np.uint8))
        source = str(tmp_path / "%04d.png")
    else:
        source = video
    t0 = time.monotonic_ns()
    with USBCamera(source, fps=100.0, pace=True, fourcc="MJPG", exposure_s=0.005, focus=10) as cam:
        fs = frames(cam, 3)
    t1 = time.monotonic_ns()
    assert all(t0 < f.timestamp_ns < t1 for f in fs)
    assert "position in the file, not a clock" in cam.timestamps and cam.buffer_stamped == 0
    assert cam.setting_differences == [f"fourcc, auto_exposure, exposure_s, autofocus, focus: not applied: "
                                       f"{cam._describe()} is not a camera device"]  # noqa: SLF001
    assert cam.accepted == {}


def test_a_file_without_settings_has_nothing_to_say_about_them(video):
    with USBCamera(video) as cam:
        frames(cam, 1)
    assert cam.setting_differences == [] and cam.info["asked"] == {"buffer_size": 1}


# --- from the [camera] section to the device -----------------------------------------------------


def test_the_camera_section_settings_reach_the_device_through_make_camera(uvc):
    from servocell.cell.config import config_from_dict
    from servocell.cell.devices import make_camera, real_camera_spec

    cfg = config_from_dict({"cell": {"name": "lab"}, "camera": {
        "kind": "usb", "source": "/dev/video0", "width": 320, "height": 240, "fps": 60, "fourcc": "MJPG",
        "exposure_s": 0.004, "gain": 12, "focus": 40, "buffer_size": 3}}, "cell.toml")
    cam = make_camera(real_camera_spec(cfg))
    with cam:
        frames(cam, 1)
        dev = uvc.last
    assert (dev.format, dev.size, dev.fps, dev.buffers) == ("MJPG", (320, 240), 60.0, 3)
    assert dev.auto_exposure == 1 and dev.ctrl[cv2.CAP_PROP_EXPOSURE] == 40
    assert dev.ctrl[cv2.CAP_PROP_GAIN] == 12 and dev.autofocus == 0 and dev.ctrl[cv2.CAP_PROP_FOCUS] == 40
    assert cam.setting_differences == []


def test_a_relative_file_source_is_next_to_the_config_file(tmp_path, video):
    from servocell.cell.config import config_from_dict
    from servocell.cell.devices import real_camera_spec

    spec = real_camera_spec(config_from_dict({"cell": {"name": "lab"}, "camera": {"kind": "usb", "source": "run.avi"}},
                                             str(tmp_path / "cell.toml")))
    assert spec["source"] == str(tmp_path / "run.avi")
    for source in ("/dev/video2", "0"):
        cfg = config_from_dict({"cell": {"name": "lab"}, "camera": {"kind": "usb", "source": source}},
                               str(tmp_path / "cell.toml"))
        assert real_camera_spec(cfg)["source"] == source


# --- a real UVC camera ------------------------------------------------------------------------------

HARDWARE = __import__("os").environ.get("SERVOCELL_HARDWARE") == "1"


@pytest.mark.hardware
@pytest.mark.skipif(not HARDWARE, reason="needs a UVC camera (SERVOCELL_USB_CAMERA, default 0): "
                    "set SERVOCELL_HARDWARE=1")
def test_real_device_buffer_timestamps_and_read_back():
    import os

    src = os.environ.get("SERVOCELL_USB_CAMERA", "0")
    with USBCamera(src, width=640, height=480, fps=30.0, fourcc="MJPG", exposure_s=0.01) as cam:
        fs = frames(cam, 10)
        f = cam.read(2.0)
        # the buffer time: before the read returned, and not older than a few frames at 30 fps
        assert f is not None and 0 < time.monotonic_ns() - f.timestamp_ns < 200_000_000
    assert cam.timestamps.startswith("device buffer time"), cam.timestamps
    assert all(b.timestamp_ns > a.timestamp_ns for a, b in zip(fs, fs[1:]))
    assert set(cam.accepted) >= {"fourcc", "exposure_s", "auto_exposure"}, cam.accepted
    print(cam.info)  # what this camera took (-s to see it)
