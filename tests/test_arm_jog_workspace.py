"""`servocell arm jog` keeps to a stated workspace box: the cell's with --config, else its own default
that never reaches below the base (issue 14, deliverable 3)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from servocell.cell.cli import arm as cli_arm
from servocell.cell.config import ConfigError
from _util import emulator  # noqa: E402

pytestmark = pytest.mark.timeout(60)


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="servocell")
    cli_arm.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


JOG = ["arm", "jog", "--twist", "0,0,0.02,0,0,0", "--seconds", "0.5"]


def _cell(tmp_path, host: str, arm_extra: str = "", sim: str = "") -> str:
    p = tmp_path / "cell.toml"
    p.write_text(f'[cell]\nname = "lab"\n{sim}[arm]\nhost = "{host}"\nmax_linear_speed = 0.03\n'
                 f'workspace_min = [-0.5, -0.5, 0.1]\nworkspace_max = [0.5, 0.5, 0.41]\n{arm_extra}')
    return str(p)


def test_without_config_the_default_box_stays_above_the_base():
    host, limits, where = cli_arm.jog_limits(parse(JOG + ["--host", "h"]))
    assert host == "h" and where == "the jog's default box"
    assert limits.workspace_min == (-1.0, -1.0, 0.0) and limits.workspace_max == (1.0, 1.0, 1.2)


def test_with_config_the_cells_box_host_and_tighter_limits(tmp_path):
    host, limits, where = cli_arm.jog_limits(parse(JOG + ["--config", _cell(tmp_path, "192.0.2.7")]))
    assert host == "192.0.2.7" and where.endswith("cell.toml [arm]")
    assert limits.workspace_min == (-0.5, -0.5, 0.1) and limits.workspace_max == (0.5, 0.5, 0.41)
    assert limits.max_linear_speed == 0.03  # the cell's 0.03 below the jog's 0.05
    assert limits.max_angular_speed == 0.2  # the jog's 0.2 below the cell's 1.0


@pytest.mark.parametrize("extra, sim, words", [
    (["--workspace-min", "0,0,0.2"], "", "give one or the other"),
    ([], '[sim]\ncontroller_version = "3.15.0"\n', "emulated: give --host"),
])
def test_with_config_an_ambiguous_jog_is_refused(tmp_path, extra, sim, words):
    with pytest.raises(ConfigError, match=words):
        cli_arm.jog_limits(parse(JOG + ["--config", _cell(tmp_path, "emulator", sim=sim)] + extra))


def test_without_host_or_config_it_says_what_to_give(capsys):
    assert cli_arm._jog(parse(JOG)) == 2
    assert "give --host" in capsys.readouterr().err


@pytest.fixture
def emu():
    yield from emulator()


def test_jog_with_config_stops_at_the_cells_box(emu, tmp_path, capsys):
    # the emulator's TCP starts at z = 0.4; the cell's box ends at z = 0.41
    args = parse(["arm", "jog", "--config", _cell(tmp_path, emu.host), "--twist", "0,0,0.03,0,0,0", "--seconds", "1.0"])
    assert args.func(args) == 0
    z = emu.state()["tcp_pose"][2]
    assert 0.405 < z <= 0.41 + 0.001, z  # 1.0 s at 0.03 m/s would end at 0.43
    assert np.allclose(emu.state()["tcp_twist"], 0.0)
    out = capsys.readouterr().out
    assert "workspace box [-0.5000, -0.5000, +0.1000] .. [+0.5000, +0.5000, +0.4100]" in out and "cell.toml [arm]" in out
