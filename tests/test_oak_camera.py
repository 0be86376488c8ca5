"""OakCamera (DepthAI v3): what runs without a device, and hardware tests marked as such.

Without a device: intrinsics conversion (a CalibrationHandler and an ImgTransformation built on the
host), the no-device error path (a clear CameraError within a few seconds) and a host-only pipeline
(ReplayVideo, dai.Pipeline(False)) replaying an mp4 written by OpenCV through the same queue -> Frame
path as the device camera.
"""

from __future__ import annotations

import datetime
import os
import time

os.environ.setdefault("DEPTHAI_DISABLE_FEEDBACK", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

dai = pytest.importorskip("depthai")

from servocell.drivers.interfaces import Camera, CameraIntrinsics  # noqa: E402
from servocell.drivers.oak_camera import (OakCamera, apply_initial_control, distortion_from_depthai,  # noqa: E402
                                          intrinsics_from_calibration, intrinsics_from_frame,
                                          intrinsics_from_transformation, reported_settings, scale_intrinsics,
                                          setting_differences)
from servocell.drivers.usb_camera import CameraError  # noqa: E402

pytestmark = pytest.mark.timeout(30)

HARDWARE = os.environ.get("SERVOCELL_HARDWARE") == "1"
needs_device = pytest.mark.skipif(not HARDWARE, reason="needs an OAK device on USB/PoE: set SERVOCELL_HARDWARE=1")

K0 = [[1000.0, 0.0, 960.0], [0.0, 1001.0, 540.0], [0.0, 0.0, 1.0]]
D14 = [0.1, -0.2, 0.001, 0.002, 0.05] + [0.0] * 9


def calib(dist=D14, model=None):
    c = dai.CalibrationHandler()
    c.setCameraIntrinsics(dai.CameraBoardSocket.CAM_A, K0, 1920, 1080)
    c.setDistortionCoefficients(dai.CameraBoardSocket.CAM_A, dist)
    if model is not None:
        c.setCameraType(dai.CameraBoardSocket.CAM_A, model)
    return c


# --- intrinsics conversion --------------------------------------------------------


def test_native_size():
    intr = intrinsics_from_calibration(calib(), "CAM_A")
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height) == (1000.0, 1001.0, 960.0, 540.0, 1920, 1080)
    assert np.allclose(intr.distortion, [0.1, -0.2, 0.001, 0.002, 0.05])
    assert len(intr.distortion) == 5


def test_stretch_matches_depthai():
    intr = intrinsics_from_calibration(calib(), "CAM_A", 640, 480, resize_mode="stretch")
    ref = np.array(calib().getCameraIntrinsics(dai.CameraBoardSocket.CAM_A, 640, 480, keepAspectRatio=False))
    assert np.allclose(intr.K, ref, atol=1e-3)


def test_crop_matches_depthai_transformation():
    intr = intrinsics_from_calibration(calib(), "CAM_A", 640, 480, resize_mode="crop")
    t = dai.ImgTransformation(1920, 1080, K0, dai.CameraModel.Perspective, D14)
    t.addCrop(240, 0, 1440, 1080)  # centre 4:3 crop of 16:9
    t.addScale(640 / 1440, 480 / 1080)
    assert np.allclose(intr.K, np.array(t.getIntrinsicMatrix()), atol=1e-3)
    assert (intr.width, intr.height) == (640, 480)
    assert np.allclose(intrinsics_from_transformation(t).K, intr.K, atol=1e-3)


def test_letterbox_matches_depthai():
    intr = intrinsics_from_calibration(calib(), "CAM_A", 640, 480, resize_mode="letterbox")
    ref = np.array(calib().getCameraIntrinsics(dai.CameraBoardSocket.CAM_A, 640, 480, keepAspectRatio=True))
    assert np.allclose(intr.K, ref, atol=1e-3)


def test_scale_keeps_principal_point_centred():
    for mode in ("crop", "stretch", "letterbox"):
        K = scale_intrinsics(K0, (1920, 1080), (1280, 800), mode)
        assert np.isclose(K[0, 2], 640.0) and np.isclose(K[1, 2], 400.0 + 0.0)


def test_distortion_conversion():
    assert distortion_from_depthai(D14) == pytest.approx((0.1, -0.2, 0.001, 0.002, 0.05))
    eight = distortion_from_depthai([1, 2, 3, 4, 5, 6, 7, 8] + [0] * 6)
    assert eight == (1, 2, 3, 4, 5, 6, 7, 8)
    with pytest.raises(CameraError, match="thin-prism"):
        distortion_from_depthai([0] * 8 + [0.1] + [0] * 5)
    with pytest.raises(CameraError, match="Fisheye is not supported"):
        distortion_from_depthai([0.1, 0.0, 0.0, 0.0], "Fisheye")


def test_fisheye_calibration_is_refused():
    with pytest.raises(CameraError, match="Fisheye"):
        intrinsics_from_calibration(calib(dist=[0.1, 0.0, 0.0, 0.0], model=dai.CameraModel.Fisheye), "CAM_A")


def test_missing_socket_in_calibration_is_clear():
    with pytest.raises(CameraError, match="no calibration for camera CAM_B"):
        intrinsics_from_calibration(calib(), "CAM_B", 640, 400)


def test_bad_socket_name():
    with pytest.raises(CameraError, match="unknown board socket 'CAM_Z'"):
        intrinsics_from_calibration(calib(), "CAM_Z")


# --- intrinsics from a frame's transformation (DepthAI 3) -----------------------------------


def host_frame(w=640, h=480, transformation=None):
    f = dai.ImgFrame()
    f.setCvFrame(np.zeros((h, w, 3), np.uint8), dai.ImgFrame.Type.BGR888i)
    if transformation is not None:
        f.setTransformation(transformation)
    return f


def crop_640x480(model=dai.CameraModel.Perspective, dist=D14):
    t = dai.ImgTransformation(1920, 1080, K0, model, dist)
    t.addCrop(240, 0, 1440, 1080)  # what the device does for a 4:3 output of a 16:9 sensor (crop mode)
    t.addScale(640 / 1440, 480 / 1080)
    return t


def test_intrinsics_from_a_frames_transformation():
    intr = intrinsics_from_frame(host_frame(transformation=crop_640x480()))
    assert intr is not None and (intr.width, intr.height) == (640, 480)
    assert np.allclose(intr.K, intrinsics_from_calibration(calib(), "CAM_A", 640, 480, "crop").K, atol=1e-3)
    assert intr.distortion == pytest.approx((0.1, -0.2, 0.001, 0.002, 0.05))
    # a sensor mode that crops the sensor further (here 10 % on each side): the frame knows, the
    # calibration-based scaling does not
    t = dai.ImgTransformation(1920, 1080, K0, dai.CameraModel.Perspective, D14)
    t.addCrop(192, 108, 1536, 864)
    t.addCrop(192, 0, 1152, 864)
    t.addScale(640 / 1152, 480 / 864)
    cropped = intrinsics_from_frame(host_frame(transformation=t))
    assert cropped.fx == pytest.approx(1000.0 * 640 / 1152, rel=1e-5)
    assert not np.allclose(cropped.K, intr.K, atol=1.0)


def test_a_frame_without_a_calibrated_transformation_gives_none():
    assert intrinsics_from_frame(host_frame()) is None  # no transformation set: invalid
    t = dai.ImgTransformation(640, 480)  # valid, but an identity camera matrix (a replayed frame's)
    assert intrinsics_from_frame(host_frame(transformation=t)) is None
    assert intrinsics_from_frame(host_frame(320, 240, transformation=crop_640x480())) is None  # another image's
    with pytest.raises(CameraError, match="Fisheye"):
        intrinsics_from_frame(host_frame(transformation=crop_640x480(dai.CameraModel.Fisheye, [0.1, 0, 0, 0])))


# --- settings: the initial control, what the frames report ------------------------------------


def test_initial_control_manual_exposure_and_focus_lock():
    c = dai.CameraControl()
    done = apply_initial_control(c, exposure_s=0.005, iso=400, focus=130)
    assert c.getExposureTime() == datetime.timedelta(milliseconds=5) and c.getSensitivity() == 400
    assert c.getCommand(dai.CameraControl.Command.AE_MANUAL)
    assert c.autoFocusMode == dai.CameraControl.AutoFocusMode.OFF and c.getCommand(dai.CameraControl.Command.AF_MODE)
    assert c.getLensPosition() == 130 and c.getCommand(dai.CameraControl.Command.MOVE_LENS)
    assert done == ["manual exposure 5000 us at ISO 400", "focus locked at lens position 130"]


@pytest.mark.parametrize("kwargs, command, check", [
    ({"auto_exposure": True}, "AE_AUTO", lambda c: True),
    ({"auto_exposure": False}, "AE_LOCK", lambda c: c.aeLockMode),
    ({"autofocus": True}, "AF_MODE", lambda c: c.autoFocusMode == dai.CameraControl.AutoFocusMode.CONTINUOUS_VIDEO),
    ({"autofocus": False}, "AF_MODE", lambda c: c.autoFocusMode == dai.CameraControl.AutoFocusMode.OFF),
])
def test_initial_control_modes(kwargs, command, check):
    c = dai.CameraControl()
    assert len(apply_initial_control(c, **kwargs)) == 1
    assert c.getCommand(getattr(dai.CameraControl.Command, command)) and check(c)
    assert not c.getCommand(dai.CameraControl.Command.AE_MANUAL)


def test_nothing_asked_leaves_the_control_alone():
    c = dai.CameraControl()
    assert apply_initial_control(c) == [] and c.cmdMask == dai.CameraControl().cmdMask


def test_reported_settings_and_differences():
    f = host_frame()
    cam = f.cam
    cam.exposureTimeUs, cam.sensitivityIso, cam.lensPosition = 4990, 400, 131
    f.cam = cam
    rep = reported_settings(f)
    assert rep == {"exposure_s": pytest.approx(0.00499), "iso": 400, "focus": 131}
    assert setting_differences({"exposure_s": 0.005, "iso": 400, "focus": 130}, rep) == []  # within a step
    diffs = setting_differences({"exposure_s": 0.008, "iso": 800, "focus": 200, "autofocus": False}, rep)
    assert diffs == ["exposure_s: asked 8 ms, the frames report 4.99 ms", "iso: asked 800, the frames report 400",
                     "focus: asked lens position 200, the frames report 131"]
    assert setting_differences({"exposure_s": 0.008, "iso": 800}, None) == [
        "exposure_s, iso: no frame yet to read them back from"]
    assert setting_differences({"auto_exposure": True}, rep) == []  # not reported by a frame


def test_settings_are_checked():
    with pytest.raises(ValueError, match="exposure_s and iso go together"):
        OakCamera(exposure_s=0.005)
    with pytest.raises(ValueError, match="iso must be within 100-1600"):
        OakCamera(exposure_s=0.005, iso=3200)
    with pytest.raises(ValueError, match=r"within 1 us and a frame \(1/fps = 0.03333 s\)"):
        OakCamera(exposure_s=0.05, iso=400, fps=30.0)
    with pytest.raises(ValueError, match="lens position"):
        OakCamera(focus=256)
    with pytest.raises(ValueError, match="contradicts autofocus"):
        OakCamera(focus=100, autofocus=True)


def test_the_camera_section_reaches_the_oak_driver_through_make_camera(tmp_path):
    from servocell.cell.config import config_from_dict
    from servocell.cell.devices import make_camera, real_camera_spec
    from servocell.drivers.camera_calibration import save_intrinsics

    intr = CameraIntrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    save_intrinsics(tmp_path / "oak.yaml", intr)
    cfg = config_from_dict({"cell": {"name": "lab"}, "camera": {
        "kind": "oak", "socket": "CAM_B", "fps": 30, "exposure_s": 0.01, "iso": 800, "focus": 90,
        "intrinsics": "oak.yaml"}}, str(tmp_path / "cell.toml"))
    spec = real_camera_spec(cfg)
    spec["search_timeout_s"] = 0.5
    cam = make_camera(spec)
    assert isinstance(cam, OakCamera)
    assert cam.settings == {"exposure_s": 0.01, "iso": 800, "focus": 90} and cam.socket == "CAM_B"
    assert cam.search_timeout_s == 0.5 and cam.intrinsics == intr and cam.intrinsics_source == "given"


# --- no device ----------------------------------------------------------------------


@pytest.mark.skipif(HARDWARE, reason="a device is attached")
def test_no_device_fails_fast_and_clearly(monkeypatch):
    monkeypatch.setenv("DEPTHAI_SEARCH_TIMEOUT", "12345")  # the user's value, restored after the search
    cam = OakCamera(search_timeout_s=0.5)
    t = time.monotonic()
    with pytest.raises(CameraError, match=r"no OAK device found within .*DEPTHAI_SEARCH_TIMEOUT=500 ms"):
        cam.start()
    assert time.monotonic() - t < 6.0
    assert cam.read(0.05) is None and not cam.running
    cam.stop()
    assert os.environ["DEPTHAI_SEARCH_TIMEOUT"] == "12345"


@pytest.mark.skipif(HARDWARE, reason="a device is attached")
def test_no_such_device_id_fails_fast():
    t = time.monotonic()
    with pytest.raises(CameraError, match=r"OAK device '1844301011B546F500' not found"):
        OakCamera(device_id="1844301011B546F500", search_timeout_s=0.5).start()
    assert time.monotonic() - t < 6.0


# --- host-only replay ------------------------------------------------------------------

W, H, N = 320, 240, 30


def synthetic(i):
    img = np.full((H, W, 3), 30, np.uint8)
    cv2.circle(img, (40 + 6 * i, 150), 14, (255, 255, 255), -1)
    for b in range(8):  # frame number in 16x16 blocks (robust to mp4v)
        img[0:16, b * 16:(b + 1) * 16] = 255 if (i >> b) & 1 else 0
    return img


def decode(img):
    mono = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return sum(1 << b for b in range(8) if mono[4:12, b * 16 + 4:b * 16 + 12].mean() > 128)


@pytest.fixture(scope="module")
def mp4(tmp_path_factory):
    path = tmp_path_factory.mktemp("oak") / "replay.mp4"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (W, H))
    assert vw.isOpened()
    for i in range(N):
        vw.write(synthetic(i))
    vw.release()
    return path


@pytest.mark.parametrize("encoding", ["bgr8", "mono8"])
def test_replay_host_only(mp4, encoding):
    intr = CameraIntrinsics(300.0, 300.0, 160.0, 120.0, W, H)
    cam = OakCamera(replay=mp4, width=W, height=H, fps=100.0, encoding=encoding, intrinsics=intr)
    assert isinstance(cam, Camera)
    frames = []
    t_start = time.monotonic_ns()
    with cam:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            f = cam.read(1.0)
            if f is None:
                break
            frames.append(f)
    t_end = time.monotonic_ns()
    assert len(frames) >= N // 2  # a size-1 queue may drop some, never repeat
    ids = [f.frame_id for f in frames]
    assert all(b > a for a, b in zip(ids, ids[1:])), ids
    assert [decode(f.image) for f in frames] == ids  # the id is the replayed frame's number
    ts = [f.timestamp_ns for f in frames]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert t_start - 1_000_000 <= ts[0] and ts[-1] <= t_end  # host monotonic clock
    f = frames[0]
    assert f.encoding == encoding and f.width == W and f.height == H
    assert f.image.ndim == (3 if encoding == "bgr8" else 2)
    assert cam.intrinsics == intr
    assert cam.read(0.1) is None  # stopped


def test_replay_newest_wins_with_slow_consumer(mp4):
    with OakCamera(replay=mp4, width=W, height=H, fps=60.0, loop=True,
                   intrinsics=CameraIntrinsics(300.0, 300.0, 160.0, 120.0, W, H)) as cam:
        got = []
        for _ in range(5):
            f = cam.read(2.0)
            assert f is not None
            got.append(f.frame_id)
            time.sleep(0.1)  # ~6 frames go by
    assert all(b - a >= 3 for a, b in zip(got[1:], got[2:])), got


def test_replay_read_timeout(mp4):
    with OakCamera(replay=mp4, width=W, height=H, fps=2.0,
                   intrinsics=CameraIntrinsics(300.0, 300.0, 160.0, 120.0, W, H)) as cam:
        first = cam.read(3.0)
        assert first is not None
        t = time.monotonic()
        assert cam.read(0.1) is None  # the next frame is 0.5 s away
        assert 0.08 <= time.monotonic() - t < 0.4
        nxt = cam.read(2.0)
        assert nxt is not None and nxt.frame_id > first.frame_id


def test_replay_without_intrinsics_gives_its_first_frame_first_and_no_settings(mp4):
    # start() reads the first frame for its transformation (a replayed frame's is uncalibrated: no
    # intrinsics from it), and the first read() hands it out unless a newer one came meanwhile
    cam = OakCamera(replay=mp4, width=W, height=H, fps=5.0, exposure_s=0.01, iso=400)
    with cam:
        assert cam._pending is not None  # noqa: SLF001
        first = cam.read(2.0)
        second = cam.read(2.0)
        assert first is not None and second is not None and second.frame_id > first.frame_id
        assert decode(first.image) == first.frame_id and first.frame_id <= 1  # 5 fps: the first, or the next
        with pytest.raises(CameraError, match="a replay has none"):
            _ = cam.intrinsics
        assert cam.intrinsics_source.startswith("none (a replay has no calibration")
        assert cam.setting_differences == ["exposure_s, iso: not applied: a replay has no sensor"]
        assert cam.accepted == {} and cam.applied == []


def test_replay_restart_continues_the_ids(mp4):
    # a new pipeline numbers its frames from 0 again: without the offset every frame after a restart
    # would look older than the last one handed out, and be skipped
    cam = OakCamera(replay=mp4, width=W, height=H, fps=30.0, intrinsics=CameraIntrinsics(300.0, 300.0, 160.0, 120.0, W, H))
    with cam:
        a = [cam.read(2.0) for _ in range(5)]
    with cam:
        b = cam.read(2.0)
    assert all(f is not None for f in a) and b is not None
    assert b.frame_id > a[-1].frame_id and decode(b.image) == b.frame_id - (a[-1].frame_id + 1)


def test_replay_missing_file(tmp_path):
    with pytest.raises(CameraError, match=r"replay file .*nope\.mp4' not found"):
        OakCamera(replay=tmp_path / "nope.mp4").start()


def test_replay_has_no_intrinsics_unless_given(mp4):
    with pytest.raises(CameraError, match="a replay has none"):
        _ = OakCamera(replay=mp4).intrinsics


def test_bad_arguments():
    with pytest.raises(ValueError):
        OakCamera(encoding="rgb8")
    with pytest.raises(ValueError):
        OakCamera(resize_mode="zoom")
    with pytest.raises(ValueError):
        OakCamera(fps=0)


# --- need a device ----------------------------------------------------------------------


@pytest.mark.hardware
@needs_device
@pytest.mark.parametrize("socket, encoding", [("CAM_A", "bgr8"), ("CAM_B", "mono8")])
def test_device_streams(socket, encoding):
    with OakCamera(socket=socket, width=640, height=400, fps=30.0, encoding=encoding, search_timeout_s=5) as cam:
        frames = [cam.read(3.0) for _ in range(10)]
        assert all(f is not None for f in frames)
        ids = [f.frame_id for f in frames]
        assert all(b > a for a, b in zip(ids, ids[1:]))
        now = time.monotonic_ns()
        assert 0 < now - frames[-1].timestamp_ns < 500_000_000  # host-synced, recent
        intr = cam.intrinsics
        assert (intr.width, intr.height) == (640, 400)
        assert 0 < intr.cx < 640 and 0 < intr.cy < 400


@pytest.mark.hardware
@needs_device
def test_device_calibration_matches_frame_transformation():
    import depthai

    with OakCamera(width=640, height=480, fps=30.0, search_timeout_s=5) as cam:
        f = cam._queue.get()  # noqa: SLF001  raw ImgFrame
        from_frame = intrinsics_from_transformation(f.getTransformation())
        # differs when the sensor mode crops the sensor: report, do not hide
        assert np.allclose(from_frame.K, cam.intrinsics.K, rtol=0.05), (from_frame.K, cam.intrinsics.K)
    assert depthai.__version__.startswith("3.")


@pytest.mark.hardware
@needs_device
def test_device_takes_the_initial_control_and_its_frames_give_the_intrinsics():
    with OakCamera(socket="CAM_A", width=640, height=480, fps=30.0, exposure_s=0.008, iso=400, focus=120,
                   search_timeout_s=5) as cam:
        for _ in range(15):  # a few frames for the control to settle
            assert cam.read(3.0) is not None
        assert cam.applied == ["manual exposure 8000 us at ISO 400", "focus locked at lens position 120"]
        # a fixed-focus CAM_A (some OAK models) reports another lens position: that is what doctor warns about
        assert not [d for d in cam.setting_differences if not d.startswith("focus")], cam.accepted
        assert cam.intrinsics_source.startswith("the frames' transformation"), cam.intrinsics_source
