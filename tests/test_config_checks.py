"""Every value that would crash a node is refused by the config model, before anything starts, with
its key named (issue 14, deliverable 6); a real arm's controller watchdog is at least 10 Hz."""

import copy
import math

import pytest

from servocell.cell.config import (MIN_REAL_WATCHDOG_HZ, ConfigError, config_from_dict, load_config,
                                   shipped_config, shipped_configs)

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

SIM = tomllib.loads(shipped_config("sim").read_text())
SIM_LINES = tomllib.loads(shipped_config("sim-lines").read_text())
REAL = {"cell": {"name": "lab"}, "arm": {"host": "192.0.2.1"}}
USB = {"cell": {"name": "lab"}, "camera": {"kind": "usb", "source": "/dev/video0", "fps": 60}}
OAK = {"cell": {"name": "lab"}, "camera": {"kind": "oak", "fps": 30}}
SIM_CAMERA = {"cell": {"name": "lab"}, "camera": {"kind": "sim", "scenario": "pure_rotation", "emulator": "127.0.0.1"}}


def _with(base: dict, section: str, key: str, value) -> dict:
    data = copy.deepcopy(base)
    data.setdefault(section, {})[key] = value
    return data


BAD = [  # (base, section, key, value, words in the error besides the key)
    (SIM, "servo", "gain", [-0.8, -0.8, 1.0], "> 0"),
    (SIM, "servo", "gain", [0.8, 0.8, 0.0], "> 0"),
    (SIM, "servo", "gain", [0.4, 0.8, 1.0], "at_zero"),
    (SIM, "servo", "z_star", math.nan, "finite"),
    (SIM, "servo", "converged_px", math.inf, "finite"),
    (SIM, "servo", "converged_frames", 0, ""),
    (SIM, "servo", "focal_error_pct", -100.0, "-100"),
    (SIM, "servo", "focal_error_pct", math.inf, "finite"),
    (SIM, "sim", "controller_version", "banana", "emulator knows"),
    (SIM, "sim", "controller_version", "2.1.0", "emulator knows"),
    (SIM, "sim", "controller_version", "5", "emulator knows"),
    (SIM, "arm", "workspace_min", [0.0, 0.0, 2.0], "workspace_max"),
    (SIM, "arm", "max_linear_speed", -0.1, ""),
    (SIM, "arm", "max_linear_accel", math.inf, "finite"),
    (SIM, "arm", "command_timeout_s", 0.0, ""),
    (SIM, "arm", "connect_timeout_s", math.inf, "finite"),
    (SIM, "arm", "frequency_hz", math.nan, "finite"),
    (SIM, "runtime", "arm_rate_hz", 0.0, ""),
    (SIM, "runtime", "camera_rate_hz", math.inf, "finite"),
    (SIM, "runtime", "duration_s", math.inf, "finite"),
    (SIM, "runtime", "max_feature_age_s", -0.01, ""),
    (SIM, "runtime", "twist_timeout_s", math.nan, "finite"),
    (SIM_LINES, "lines", "mu_u", -1.0, ""),
    (SIM_LINES, "lines", "ramp_s", 0.0, ""),
    (SIM_LINES, "lines", "max_laser_dropout_s", math.inf, "finite"),
    (REAL, "laser", "timeout_s", math.inf, "finite"),
    (REAL, "arm", "watchdog_hz", 4.0, "10"),
    (REAL, "arm", "watchdog_hz", 9.9, "10"),
    # [camera] settings (issue 17): names, ranges, the kind each applies to, their agreement
    (OAK, "camera", "fourcc", "MJPG", "kind = 'usb' only, and this one is kind = 'oak'"),
    (OAK, "camera", "gain", 8.0, "kind = 'usb' only"),
    (OAK, "camera", "buffer_size", 2, "kind = 'usb' only"),
    (USB, "camera", "iso", 400, "kind = 'oak' only, and this one is kind = 'usb'"),
    (SIM_CAMERA, "camera", "exposure_s", 0.005, "kind = 'usb' or 'oak' only, and this one is kind = 'sim'"),
    (USB, "camera", "fourcc", "MJPEG", "not a FOURCC"),
    (USB, "camera", "fourcc", "mjpg", "did you mean 'MJPG'"),
    (USB, "camera", "exposure_s", 0.00005, "V4L2's exposure_time_absolute counts 100 us"),
    (USB, "camera", "exposure_s", 0.02, "longer than a frame at fps = 60"),
    (USB, "camera", "exposure_s", -0.01, "greater than 0"),
    (USB, "camera", "exposure_s", math.inf, "finite"),
    (USB, "camera", "gain", -1.0, "greater than or equal to 0"),
    (USB, "camera", "buffer_size", 11, "less than or equal to 10"),
    (USB, "camera", "focus", -5, "greater than or equal to 0"),
    (OAK, "camera", "focus", 256, "lens position (0-255)"),
    (OAK, "camera", "iso", 50, "greater than or equal to 100"),
    (OAK, "camera", "iso", 400, "needs exposure_s"),
    (OAK, "camera", "exposure_s", 0.005, "needs iso"),
    (OAK, "camera", "auto_exposure", "yes", "boolean"),  # true / false, not a word
    (USB, "camera", "autofocus", 1, "boolean"),
]


@pytest.mark.parametrize("base, section, key, value, words", BAD,
                         ids=[f"{s}.{k}={v!r}" for _, s, k, v, _ in BAD])
def test_a_bad_value_is_refused_with_its_key_named(base, section, key, value, words):
    data = _with(base, section, key, value)
    if section == "laser":
        data["laser"]["port"] = "/dev/ttyUSB0"
    with pytest.raises(ConfigError) as e:
        config_from_dict(data, "cell.toml")
    msg = str(e.value)
    assert msg.startswith("cell.toml: ")
    assert f"{section}.{key}" in msg or (f"{section}:" in msg and key in msg), msg
    assert words in msg, msg


def test_the_real_arm_watchdog_error_says_how_far_the_arm_would_move():
    # 0.25 m/s x (1/4 Hz + 0.25 m/s / 1 m/s^2) = 125 mm
    with pytest.raises(ConfigError, match=r"^<dict>: arm\.watchdog_hz = 4: a real arm needs >= 10 Hz .*0\.25 s, up to 125 mm"):
        config_from_dict(_with(_with(REAL, "arm", "watchdog_hz", 4.0), "arm", "max_linear_speed", 0.25))
    assert MIN_REAL_WATCHDOG_HZ == 10.0
    assert config_from_dict(_with(REAL, "arm", "watchdog_hz", 10.0)).arm.watchdog_hz == 10.0


def test_an_emulated_arm_may_run_a_slower_watchdog_and_a_real_one_is_what_the_config_says():
    cfg = config_from_dict(SIM)
    assert cfg.arm.watchdog_hz < MIN_REAL_WATCHDOG_HZ and not cfg.real_arm  # deploy/sim.toml says why
    assert config_from_dict(REAL).real_arm
    no_emulation = _with(SIM, "sim", "emulate_arm", False)
    with pytest.raises(ConfigError, match="arm.watchdog_hz"):
        config_from_dict(no_emulation)  # the arm is a real one then


@pytest.mark.parametrize("name", shipped_configs())
def test_every_shipped_config_passes_the_checks(name):
    load_config(shipped_config(name))


def test_the_default_workspace_box_does_not_reach_below_the_base():
    lim = config_from_dict(REAL).arm.limits()
    assert lim.workspace_min[2] >= 0.0
    assert set(config_from_dict({"cell": {"name": "x"}, "sim": {"controller_version": "3.15.0"},
                                 "arm": {"host": "emulator"}}).arm.limits().workspace_min) == {-1.0, 0.0}


@pytest.mark.parametrize("name", shipped_configs())
def test_each_shipped_config_states_its_worst_case_travel(name):
    """The comment next to watchdog_hz gives d_max = v (1/watchdog_hz + v/a) at the file's limits."""
    cfg = load_config(shipped_config(name))
    mm = cfg.arm.worst_case_travel_m() * 1000
    assert f"= {mm:.0f} mm" in shipped_config(name).read_text()
    assert not cfg.real_arm or cfg.arm.watchdog_hz >= MIN_REAL_WATCHDOG_HZ


@pytest.mark.parametrize("camera, words", [
    ({"exposure_s": 0.005, "auto_exposure": True}, "auto_exposure = true"),
    ({"focus": 40, "autofocus": True}, "autofocus = true"),
])
def test_camera_settings_that_contradict_each_other_are_refused(camera, words):
    with pytest.raises(ConfigError, match=r"^cell\.toml: camera: ") as e:
        config_from_dict({**USB, "camera": {**USB["camera"], **camera}}, "cell.toml")
    assert words in str(e.value)


def test_camera_settings_that_fit_are_what_make_camera_gets():
    from servocell.cell.devices import real_camera_spec

    usb = {"fourcc": "MJPG", "buffer_size": 2, "gain": 16.0, "exposure_s": 0.005, "autofocus": False, "focus": 40}
    cfg = config_from_dict({"cell": {"name": "lab"}, "camera": {**USB["camera"], **usb}})
    assert cfg.camera.settings() == usb and real_camera_spec(cfg)["settings"] == usb
    oak = {"exposure_s": 0.01, "iso": 800, "focus": 120, "auto_exposure": False}
    with pytest.raises(ConfigError, match="auto_exposure = true"):  # false holds the exposure: fine; true contradicts
        config_from_dict({"cell": {"name": "lab"}, "camera": {**OAK["camera"], **oak, "auto_exposure": True}})
    assert config_from_dict({"cell": {"name": "lab"}, "camera": {**OAK["camera"], **oak}}).camera.settings() == oak
    assert config_from_dict(USB).camera.settings() == {}  # nothing asked: the device keeps its own


def test_the_example_workcell_sets_mjpg_and_a_fixed_exposure():
    cam = load_config(shipped_config("workcell.example")).camera
    assert cam.kind == "usb" and cam.fourcc == "MJPG"
    assert cam.exposure_s is not None and cam.exposure_s < 1.0 / cam.fps and not cam.auto_exposure
