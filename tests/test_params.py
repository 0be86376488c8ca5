"""One value per law parameter: the config's, the loops' and the CLI's defaults are servo/params.py's."""

from __future__ import annotations

import argparse
import dataclasses
import math

import pytest

from servocell.cell.config import ConfigError, LinesSection, ServoSection, config_from_dict
from servocell.cell.devices import arm_limits
from servocell.cell.loops.lines import LinesRunConfig
from servocell.cell.loops.points import PointsRunConfig
from servocell.cell.runtime.plan import _lines_law, _points_law
from servocell.drivers.interfaces import ArmLimits
from servocell.servo.control import AdaptiveGain, ConstantGain
from servocell.servo.line_laws import LineLawConfig
from servocell.servo.params import LineLawParams, ServoSpeedLimits, TwoHalfDParams
from servocell.servo.two_half_d import TwoHalfDConfig

POINTS = TwoHalfDParams()
LINES = LineLawParams()
GAIN = (POINTS.gain.at_zero, POINTS.gain.at_infinity, POINTS.gain.slope_at_zero)


def _defaults(parser: argparse.ArgumentParser, *path: str) -> dict:
    """The argument defaults of the sub-command ``path`` of ``parser``."""
    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return {a.dest: a.default for a in parser._actions}


def test_the_laws_config_classes_are_the_params():
    assert TwoHalfDConfig is TwoHalfDParams and LineLawConfig is LineLawParams
    speeds = ServoSpeedLimits()
    for p in (POINTS, LINES):
        assert (p.max_linear_speed, p.max_angular_speed) == (speeds.max_linear_speed, speeds.max_angular_speed)


def test_config_sections_default_to_the_params_and_produce_them():
    servo = ServoSection()
    assert servo.params() == POINTS
    assert (servo.z_star, tuple(servo.gain), servo.method, servo.refine, servo.converged_px, servo.converged_frames,
            servo.max_linear_speed, servo.max_angular_speed) == (
        POINTS.z_star_hat, GAIN, POINTS.method, POINTS.refine, POINTS.converged_px, POINTS.converged_frames,
        POINTS.max_linear_speed, POINTS.max_angular_speed)
    assert LinesSection().params(servo) == LINES
    assert LinesSection().params(servo, laser_k=-250.0) == dataclasses.replace(LINES, laser_k=-250.0)


def test_config_values_reach_the_params():
    servo = ServoSection(z_star=0.7, gain=(1.0, 0.5, 2.0), refine=False, max_linear_speed=0.05, converged_frames=7)
    p = servo.params()
    assert (p.z_star_hat, p.gain, p.refine, p.max_linear_speed, p.converged_frames) == (
        0.7, AdaptiveGain(1.0, 0.5, 2.0), False, 0.05, 7)
    lines = LinesSection(mu_u=0.9, activation="simultaneous", max_laser_dropout_frames=5).params(servo)
    assert (lines.mu_u, lines.activation, lines.max_laser_dropout_frames, lines.max_linear_speed) == (
        0.9, "simultaneous", 5, 0.05)


def test_the_node_specs_are_the_params():
    servo, lines = ServoSection(), LinesSection()
    assert TwoHalfDParams.from_spec(_points_law(servo)) == POINTS
    assert _points_law(servo)["gain"] == GAIN
    assert "laser_k" not in _lines_law(lines, servo)
    assert LineLawParams.from_spec(_lines_law(lines, servo), laser_k=3.0) == dataclasses.replace(LINES, laser_k=3.0)
    assert TwoHalfDParams(gain=ConstantGain(0.4)).spec()["gain"] == (0.4, 0.4, 1.0)


def test_arm_limits_default_to_the_driver_limits():
    cfg = config_from_dict({"cell": {"name": "x"}, "arm": {"host": "h"}})
    assert ArmLimits(**arm_limits(cfg)) == ArmLimits()
    cfg = config_from_dict({"cell": {"name": "x"}, "arm": {"host": "h", "max_linear_speed": 0.2,
                                                           "workspace_min": [-0.5, -0.5, 0.0]}})
    lim = ArmLimits(**arm_limits(cfg))
    assert lim.max_linear_speed == 0.2 and lim.workspace_min == (-0.5, -0.5, 0.0)


def test_loop_configs_default_to_the_params():
    pc = PointsRunConfig()
    assert (pc.z_star, pc.method, pc.refine, tuple(pc.gain), pc.max_linear_speed, pc.max_angular_speed,
            pc.converged_px, pc.converged_frames) == (
        POINTS.z_star_hat, POINTS.method, POINTS.refine, GAIN, POINTS.max_linear_speed, POINTS.max_angular_speed,
        POINTS.converged_px, POINTS.converged_frames)
    # the lines run's law keys are None: the scenario's [lines_law], else LineLawParams' defaults
    assert LinesRunConfig().law_params() == LINES
    assert (LinesRunConfig(mu_u=0.3).law_params({"mu_u": 0.25, "mu_h": 0.4})
            == dataclasses.replace(LINES, mu_u=0.3, mu_h=0.4))


def test_cli_defaults_are_the_params():
    from servocell.cell.cli import build_parser

    parser = build_parser()
    pts = _defaults(parser, "sim", "points")
    assert (pts["zstar"], pts["method"], pts["refine"]) == (POINTS.z_star_hat, POINTS.method, POINTS.refine)
    lines = _defaults(parser, "sim", "lines")  # None: the scenario's [lines_law], else LineLawParams'
    assert all(lines[k] is None for k in ("activation", "mu_u", "mu_h", "mu_l", "max_linear_speed", "ramp_s",
                                          "translation_law"))
    for flag, refine in (("--no-refine", False), ("--refine", True)):
        assert parser.parse_args(["sim", "points", "--json", "x.json", flag]).refine is refine


@pytest.mark.parametrize("cls, field, bad", [
    (TwoHalfDParams, "z_star_hat", 0.0), (TwoHalfDParams, "z_star_hat", math.nan), (TwoHalfDParams, "method", "nl"),
    (TwoHalfDParams, "max_linear_speed", -0.1), (TwoHalfDParams, "converged_px", math.inf),
    (TwoHalfDParams, "converged_frames", 0), (TwoHalfDParams, "switch_blend_frames", -1),
    (TwoHalfDParams, "reference", "first"), (TwoHalfDParams, "gain", 0.8), (TwoHalfDParams, "refine", "yes"),
    (LineLawParams, "mu_u", -0.5), (LineLawParams, "mu_l", math.nan), (LineLawParams, "activation", "both"),
    (LineLawParams, "translation_law", "x"), (LineLawParams, "ramp_s", 0.0), (LineLawParams, "h_hat", (0.5, -1.0)),
    (LineLawParams, "max_laser_dropout_frames", -1), (LineLawParams, "max_laser_dropout_s", math.inf),
    (LineLawParams, "min_laser_confidence", 1.5), (LineLawParams, "laser_k", 0.0),
    (LineLawParams, "converged_frames", 0), (ServoSpeedLimits, "max_angular_speed", -1.0),
])
def test_a_bad_value_is_refused_naming_the_field(cls, field, bad):
    with pytest.raises(ValueError, match=field):
        cls(**{field: bad})


def test_an_inverted_gain_range_is_refused():
    with pytest.raises(ValueError, match="at_zero"):
        TwoHalfDParams(gain=AdaptiveGain(0.2, 0.8, 1.0))
    with pytest.raises(ConfigError, match="servo"):
        config_from_dict({"cell": {"name": "x"}, "servo": {"gain": [0.2, 0.8, 1.0]}})
    with pytest.raises(ConfigError, match="workspace_min"):
        config_from_dict({"cell": {"name": "x"}, "arm": {"host": "h", "workspace_min": [0, 0, 2.0]}})


def test_params_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        POINTS.refine = not POINTS.refine  # type: ignore[misc]
