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
