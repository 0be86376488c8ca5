"""servocell doctor against the emulators: the UR controller emulator, the laser firmware on a pty,
and the USB camera code reading an image sequence."""

import cv2
import numpy as np
import pytest

from cell.cli import main
from cell.config import ConfigError, config_from_dict, load_config
from drivers.camera_calibration import save_intrinsics
from drivers.interfaces import CameraIntrinsics
from sim.laser_firmware import LaserFirmwareEmulator
from sim.ur_controller import EmulatorProcess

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
