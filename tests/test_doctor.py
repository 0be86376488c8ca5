"""servocell doctor against the emulators: the UR controller emulator, the laser firmware on a pty,
and the USB camera code reading an image sequence."""

import cv2
import numpy as np
import pytest

from servocell.cell.cli import main
from servocell.cell.config import ConfigError, config_from_dict, load_config
from servocell.drivers.camera_calibration import save_intrinsics
from servocell.drivers.interfaces import CameraIntrinsics
from servocell.sim.laser_firmware import LaserFirmwareEmulator
from servocell.sim.ur_controller import EmulatorProcess

pytestmark = pytest.mark.timeout(120)


def _frames(folder, n=12, size=(320, 240)):
    folder.mkdir()
    for k in range(n):
        img = np.zeros((size[1], size[0]), np.uint8)
        cv2.circle(img, (40 + 10 * k, 120), 12, 255, -1)
        cv2.imwrite(str(folder / f"{k:04d}.png"), img)
    return str(folder / "%04d.png")


def _write(tmp_path, text):
    p = tmp_path / "cell.toml"
    p.write_text(text)
    return p


def test_doctor_all_ok_against_emulators(tmp_path, capsys):
    pattern = _frames(tmp_path / "frames")
    save_intrinsics(tmp_path / "cam.yaml", CameraIntrinsics(300.0, 300.0, 160.0, 120.0, 320, 240))
    link = tmp_path / "laser"
    with EmulatorProcess() as emu, LaserFirmwareEmulator(link=str(link)) as fw:
        cfg = _write(tmp_path, f"""
[cell]
name = "ci"
[arm]
host = "{emu.host}"
[camera]
kind = "usb"
source = "{pattern}"
width = 320
height = 240
fps = 30
intrinsics = "cam.yaml"
[laser]
port = "{link}"
""")
        code = main(["doctor", "--config", str(cfg), "--timeout", "20"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "OK   arm" in out and "OK   camera" in out and "OK   laser" in out
    assert "320x240" in out and "fx=300.0" in out


def test_doctor_says_what_is_wrong(tmp_path, capsys):
    cfg = _write(tmp_path, f"""
[cell]
name = "ci"
[arm]
host = "127.0.0.254"
connect_timeout_s = 3
[camera]
kind = "usb"
source = "{tmp_path}/nothing_%04d.png"
[laser]
port = "{tmp_path}/no_such_tty"
""")
    code = main(["doctor", "--config", str(cfg), "--timeout", "3"])
    out = capsys.readouterr().out
    assert code == 1
    assert "FAIL arm" in out and "127.0.0.254" in out
    assert "FAIL camera" in out and "FAIL laser" in out and "gone" in out


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match=r"arm\.host"):
        config_from_dict({"cell": {"name": "x"}, "arm": {}})
    with pytest.raises(ConfigError, match=r"camera\.fsp.*Extra inputs"):
        config_from_dict({"cell": {"name": "x"}, "camera": {"kind": "usb", "fsp": 30}})
    with pytest.raises(ConfigError, match=r"arm\.max_linear_speed"):
        config_from_dict({"cell": {"name": "x"}, "arm": {"host": "h", "max_linear_speed": 5.0}})
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(_write(tmp_path, "[cell\nname="))
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config(tmp_path / "missing.toml")
    assert main(["doctor", "--config", str(tmp_path / "missing.toml")]) == 2


def test_example_workcell_config_is_valid():
    cfg = load_config("deploy/workcell.example.toml")
    assert cfg.arm.host and cfg.camera.kind == "usb" and cfg.laser.port


def test_real_cell_hand_eye_comes_from_the_calibration_file(tmp_path):
    from servocell.cell.config import load_hand_eye
    from servocell.cell.runtime.plan import plan_cell
    from servocell.servo.geometry import T_from_thetau

    (tmp_path / "hand_eye.toml").write_text("[hand_eye]\ntranslation = [0.03, -0.05, 0.08]\nrotation_deg = [2.0, -3.0, 88.0]\n")
    T = load_hand_eye(tmp_path / "hand_eye.toml")
    assert np.allclose(T, T_from_thetau([0.03, -0.05, 0.08], np.radians([2.0, -3.0, 88.0])))
    (tmp_path / "bad.toml").write_text("[hand_eye]\ntranslation = [0.03]\nrotation_deg = [1, 2, 3]\n")
    with pytest.raises(ConfigError, match="3 finite numbers"):
        load_hand_eye(tmp_path / "bad.toml")
    save_intrinsics(tmp_path / "cam.yaml", CameraIntrinsics(800.0, 800.0, 320.0, 240.0, 640, 480))
    (tmp_path / "taught.json").write_text("[[1, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12], [13, 14], [15, 16]]")
    base = ('[cell]\nname = "lab"\n[camera]\nkind = "usb"\nsource = "/dev/video0"\nintrinsics = "cam.yaml"\n'
            '[task]\ndesired = "taught.json"\n[arm]\nhost = "192.0.2.1"\n')
    with pytest.raises(ConfigError, match=r"arm\.hand_eye"):
        plan_cell(config_from_dict(__import__("tomllib").loads(base), str(tmp_path / "cell.toml")))
    cfg = config_from_dict(__import__("tomllib").loads(base + 'hand_eye = "hand_eye.toml"\ntcp_offset = [0, 0, 0.1, 0, 0, 0]\n'
                                                       'watchdog_hz = 25\nreconnect_after_s = 2.5\n'), str(tmp_path / "cell.toml"))
    plan = plan_cell(cfg)
    try:
        arm = next(s for s in plan.specs if s.kind == "arm").arm_spec
        T_tcp_camera = np.asarray(arm["T_tcp_camera"])
        assert np.allclose(T_tcp_camera[:3, 3], T[:3, 3] - [0, 0, 0.1])  # camera seen from a TCP 10 cm down the flange
        from servocell.cell.devices import make_arm

        assert arm["watchdog_hz"] == 25.0
        ur = make_arm(arm)  # the driver gets it (its client process connects lazily: closed at once)
        try:
            assert ur._cfg.watchdog_hz == 25.0 and ur._cfg.reconnect_after_s == 2.5
        finally:
            ur.close(timeout_s=1.0)
    finally:
        plan.close()
    with pytest.raises(ConfigError, match=r"reconnect_after_s .* longer than state_timeout_s"):
        config_from_dict(__import__("tomllib").loads(base + 'state_timeout_s = 0.5\nreconnect_after_s = 0.4\n'),
                         str(tmp_path / "cell.toml"))


def test_doctor_prints_what_the_camera_accepted_and_warns_on_differences(tmp_path, capsys, monkeypatch):
    # the device side of the USB driver against the emulated UVC camera (tests/_uvc.py: no V4L2 device here)
    from _uvc import EmulatedUVC

    monkeypatch.setattr(cv2, "VideoCapture", EmulatedUVC)
    save_intrinsics(tmp_path / "cam.yaml", CameraIntrinsics(500.0, 500.0, 320.0, 240.0, 640, 480))
    cfg = _write(tmp_path, """
[cell]
name = "ci"
[camera]
kind = "usb"
source = "/dev/video0"
width = 640
height = 480
fps = 60
intrinsics = "cam.yaml"
fourcc = "MJPG"
exposure_s = 0.005
gain = 20
focus = 123
""")
    code = main(["doctor", "--config", str(cfg), "--timeout", "10"])
    out = capsys.readouterr().out
    assert code == 0, out  # a setting the device rounds is a warning, not a failure
    assert "WARN camera  640x480 mono8" in out
    assert ("device: V4L2 backend, MJPG, 640x480 @ 60 fps; accepted: fourcc 'MJPG', buffer_size 1, auto_exposure off, "
            "exposure_s 5 ms, gain 20, autofocus off, focus 125") in out
    assert "timestamps: device buffer time (V4L2 buffer timestamp through CAP_PROP_POS_MSEC" in out
    assert "warning: focus: asked 123, the device reports 125" in out
    assert out.count("warning:") == 1


def test_doctor_says_a_file_does_not_take_camera_settings(tmp_path, capsys):
    pattern = _frames(tmp_path / "frames")
    save_intrinsics(tmp_path / "cam.yaml", CameraIntrinsics(300.0, 300.0, 160.0, 120.0, 320, 240))
    cfg = _write(tmp_path, f"""
[cell]
name = "ci"
[camera]
kind = "usb"
source = "{pattern}"
width = 320
height = 240
fps = 30
intrinsics = "cam.yaml"
fourcc = "MJPG"
exposure_s = 0.01
""")
    code = main(["doctor", "--config", str(cfg), "--timeout", "10"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "WARN camera" in out and "source: image sequence" in out
    assert "warning: fourcc, auto_exposure, exposure_s: not applied: image sequence" in out
    assert "timestamps: grab time" in out and "position in the file" in out
