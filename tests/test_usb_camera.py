"""USBCamera pointed at a video file and an image sequence made of synthetic frames.

Each synthetic frame carries its number in a row of 16 black/white 8x8 blocks (robust to MJPG) and
shows a bright disc moving left to right, so order, duplicates and newest-wins can be checked.
"""

from __future__ import annotations

import os
import threading
import time

import cv2
import numpy as np
import pytest

from servocell.drivers.camera_calibration import CalibrationError, save_intrinsics
from servocell.drivers.interfaces import Camera, CameraIntrinsics, Frame
from servocell.drivers.usb_camera import CameraError, USBCamera

pytestmark = pytest.mark.timeout(30)

HARDWARE = os.environ.get("SERVOCELL_HARDWARE") == "1"

W, H, N = 160, 120, 40
BITS, BLOCK = 16, 8


def synthetic(i: int) -> np.ndarray:
    img = np.full((H, W, 3), 40, np.uint8)
    img[:, :, 1] = 90  # a colour cast, so BGR and mono differ
    cv2.circle(img, (20 + 3 * i, 70), 10, (255, 255, 255), -1)
    for b in range(BITS):
        v = 255 if (i >> b) & 1 else 0
        img[0:BLOCK, b * BLOCK:(b + 1) * BLOCK] = v
    return img


def decode(img: np.ndarray) -> int:
    mono = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    n = 0
    for b in range(BITS):
        if mono[2:BLOCK - 2, b * BLOCK + 2:(b + 1) * BLOCK - 2].mean() > 128:
            n |= 1 << b
    return n


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("vid") / "run.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (W, H))
    assert vw.isOpened()
    for i in range(N):
        vw.write(synthetic(i))
    vw.release()
    return path


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    d = tmp_path_factory.mktemp("seq")
    for i in range(N):
        assert cv2.imwrite(str(d / f"{i:04d}.png"), synthetic(i))
    return str(d / "%04d.png")


def read_all(cam: USBCamera, timeout_s: float = 1.0, limit: int = 10 * N) -> list[Frame]:
    out = []
    while len(out) < limit:
        f = cam.read(timeout_s)
        if f is None:
            break
        out.append(f)
    return out


def test_is_a_camera(video):
    assert isinstance(USBCamera(video, intrinsics=CameraIntrinsics(100.0, 100.0, 80.0, 60.0, W, H)), Camera)


def test_decoder_self_check():
    assert [decode(synthetic(i)) for i in (0, 1, 5, 39, 1000)] == [0, 1, 5, 39, 1000]


@pytest.mark.parametrize("src", ["video", "sequence"])
def test_paced_file_gives_every_frame_in_order(request, src):
    source = request.getfixturevalue(src)
    with USBCamera(source, fps=100.0, pace=True) as cam:
        frames = read_all(cam)
    assert cam.frames_captured == N  # the grab thread lost nothing
    ids = [f.frame_id for f in frames]
    # a loaded machine may make this consumer miss a frame (newest wins), never repeat or reorder one
    assert len(ids) >= N // 2 and ids[-1] == N - 1
    assert all(b > a for a, b in zip(ids, ids[1:])), ids
    assert [decode(f.image) for f in frames] == ids  # frame_id = the frame's number in the file
    ts = [f.timestamp_ns for f in frames]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    # paced at 100 fps: ~10 ms apart per captured frame
    assert (ts[-1] - ts[0]) / (ids[-1] - ids[0]) > 8e6
    assert frames[0].encoding == "bgr8" and frames[0].image.shape == (H, W, 3)
    assert not cam.running and cam.ended


def test_mono_output(sequence):
    with USBCamera(sequence, encoding="mono8", fps=500.0, pace=True) as cam:
        f = cam.read(2.0)
    assert f is not None and f.encoding == "mono8" and f.image.shape == (H, W)
    expect = cv2.cvtColor(synthetic(decode(f.image)), cv2.COLOR_BGR2GRAY)
    assert np.array_equal(f.image, expect)  # PNG is lossless


def test_bgr_output_matches_source_exactly(sequence):
    with USBCamera(sequence) as cam:
        f = cam.read(2.0)
    assert f is not None and f.encoding == "bgr8"
    assert np.array_equal(f.image, synthetic(decode(f.image)))  # unpaced: any frame, but exact


def test_newest_wins_with_slow_consumer(video):
    with USBCamera(video, fps=100.0, pace=True) as cam:
        got = []
        for _ in range(6):
            newest_before = cam.frames_captured - 1
            f = cam.read(2.0)
            assert f is not None
            # never older than the newest frame captured before the call
            assert f.frame_id >= newest_before
            got.append(f)
            time.sleep(0.05)  # a slow consumer: ~5 frames captured meanwhile
    ids = [f.frame_id for f in got]
    assert all(b > a for a, b in zip(ids, ids[1:])), ids  # no duplicates, never back in time
    assert all(b - a >= 2 for a, b in zip(ids[1:], ids[2:])), ids  # old frames were dropped
    assert [decode(f.image) for f in got] == ids


def test_unpaced_file_runs_ahead_and_read_never_repeats(sequence):
    cam = USBCamera(sequence)
    cam.start()
    try:
        deadline = time.monotonic() + 5
        while not cam.ended and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cam.ended and cam.frames_captured == N
        last = cam.read(0.5)
        assert last is not None and last.frame_id == N - 1 and decode(last.image) == N - 1
        t = time.monotonic()
        assert cam.read(0.3) is None  # no stale frame again, and no waiting once ended
        assert time.monotonic() - t < 0.25
    finally:
        cam.stop()


def test_read_timeout_returns_none(video):
    with USBCamera(video, fps=2.0, pace=True) as cam:
        assert cam.read(2.0) is not None
        t = time.monotonic()
        assert cam.read(0.1) is None  # next frame is 0.5 s away
        assert 0.08 <= time.monotonic() - t < 0.4


def test_loop_restarts_file(sequence):
    with USBCamera(sequence, loop=True, fps=1000.0, pace=True) as cam:
        deadline = time.monotonic() + 5
        while cam.frames_captured < N + 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cam.frames_captured >= N + 5 and not cam.ended
    assert not cam.running


def test_stop_joins_thread(video):
    cam = USBCamera(video, fps=30.0, pace=True)
    cam.start()
    t = cam._thread  # noqa: SLF001
    assert t is not None and t.is_alive()
    assert cam.read(2.0) is not None
    cam.stop()
    assert not t.is_alive() and not cam.running
    assert cam.read(0.1) is None
    cam.stop()  # idempotent
    assert not any(th.name == "usb_camera-grab" and th.is_alive() for th in threading.enumerate())


def test_restart_continues_ids(sequence):
    cam = USBCamera(sequence, fps=500.0, pace=True)
    with cam:
        a = cam.read(2.0)
    with cam:
        b = cam.read(2.0)
    assert a is not None and b is not None and b.frame_id > a.frame_id


def test_missing_device_index_is_clear_error():
    cam = USBCamera(57)
    t = time.monotonic()
    with pytest.raises(CameraError, match=r"cannot open camera device 57"):
        cam.start()
    assert time.monotonic() - t < 5
    assert not cam.running


def test_missing_device_path_is_clear_error():
    with pytest.raises(CameraError, match=r"'/dev/video99': no such device"):
        USBCamera("/dev/video99").start()


def test_missing_file_is_clear_error(tmp_path):
    with pytest.raises(CameraError, match=r"video file .*nope\.avi'?: no such file"):
        USBCamera(str(tmp_path / "nope.avi")).start()


def test_missing_sequence_is_clear_error(tmp_path):
    with pytest.raises(CameraError, match=r"image sequence .*: no "):
        USBCamera(str(tmp_path / "%04d.png")).start()


def test_intrinsics_from_file(tmp_path, video):
    intr = CameraIntrinsics(150.0, 150.0, 80.0, 60.0, W, H)
    p = save_intrinsics(tmp_path / "cam.yaml", intr)
    cam = USBCamera(video, intrinsics=p)
    assert cam.intrinsics == intr
    with cam:
        assert cam.read(2.0) is not None


def test_intrinsics_size_mismatch(tmp_path, video):
    p = save_intrinsics(tmp_path / "cam.toml", CameraIntrinsics(500.0, 500.0, 320.0, 240.0, 640, 480))
    cam = USBCamera(video, intrinsics=p)
    with pytest.raises(CameraError, match=r"cam\.toml\) are for 640x480, but .* gives 160x120"):
        cam.start()
    assert not cam.running


def test_bad_calibration_file_names_it(tmp_path, video):
    with pytest.raises(CalibrationError, match=r"nope\.yaml"):
        USBCamera(video, intrinsics=tmp_path / "nope.yaml")


def test_no_intrinsics_is_clear_error(video):
    with pytest.raises(CameraError, match="no intrinsics"):
        _ = USBCamera(video).intrinsics


def test_file_size_request_mismatch(video):
    with pytest.raises(CameraError, match=r"is 160x120, asked for 640x480"):
        USBCamera(video, width=640, height=480).start()


def test_bad_arguments():
    with pytest.raises(ValueError):
        USBCamera(0, encoding="rgb8")
    with pytest.raises(ValueError):
        USBCamera(0, fourcc="MJPEG")
    with pytest.raises(ValueError):
        USBCamera(0, fps=0)


class FakeDevice:
    """Stands in for cv2.VideoCapture on a device that can be unplugged and plugged back."""

    plugged = True
    opens = 0

    def __init__(self, *args):
        self._open = False
        self.open(*args)

    def open(self, *args):
        FakeDevice.opens += 1
        self._open = FakeDevice.plugged
        self._i = 0
        return self._open

    def isOpened(self):
        return self._open

    def release(self):
        self._open = False

    def set(self, prop, value):
        return True

    def get(self, prop):
        return {cv2.CAP_PROP_FRAME_WIDTH: W, cv2.CAP_PROP_FRAME_HEIGHT: H, cv2.CAP_PROP_FPS: 100.0}.get(prop, 0.0)

    def getBackendName(self):
        return "FAKE"

    def grab(self):
        time.sleep(0.01)
        return self._open and FakeDevice.plugged

    def retrieve(self):
        self._i += 1
        return True, synthetic(self._i)


def test_device_unplugged_and_back_is_reopened(monkeypatch):
    monkeypatch.setattr(FakeDevice, "plugged", True)
    monkeypatch.setattr(FakeDevice, "opens", 0)
    monkeypatch.setattr(cv2, "VideoCapture", FakeDevice)
    with USBCamera(0, reopen_after_s=0.1, reopen_backoff_max_s=0.2) as cam:
        a = cam.read(1.0)
        assert a is not None
        FakeDevice.plugged = False
        time.sleep(0.05)
        while cam.read(0.01) is not None:  # drain what was captured before the unplug
            pass
        assert cam.read(0.4) is None  # no frames while unplugged, and no stale one
        assert "read fail" in (cam.last_error or "")
        assert FakeDevice.opens >= 2  # it tried to re-open
        FakeDevice.plugged = True
        b = cam.read(2.0)
        assert b is not None and b.frame_id > a.frame_id
        assert cam.reopens == 1 and cam.running


@pytest.mark.hardware
@pytest.mark.skipif(not HARDWARE, reason="needs a UVC camera (SERVOCELL_USB_CAMERA, default 0): "
                    "set SERVOCELL_HARDWARE=1")
def test_real_device_newest_frames():
    src = os.environ.get("SERVOCELL_USB_CAMERA", "0")
    with USBCamera(src, width=640, height=480, fps=30.0, fourcc="MJPG", encoding="mono8") as cam:
        frames = [cam.read(2.0) for _ in range(10)]
        assert all(f is not None for f in frames)
        ids = [f.frame_id for f in frames]
        assert all(b > a for a, b in zip(ids, ids[1:]))
        assert frames[0].image.shape == (480, 640)
        time.sleep(0.5)  # ~15 frames queue up in a naive reader; here only the newest is kept
        t = time.monotonic_ns()
        f = cam.read(2.0)
        assert f is not None and t - f.timestamp_ns < 100_000_000
