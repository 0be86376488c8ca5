"""``servocell laser ...`` against the firmware emulator."""

from __future__ import annotations

import argparse

import pytest

from servocell.cell.cli import laser as cli_laser
from servocell.sim.laser_firmware import LaserFirmwareEmulator

pytestmark = pytest.mark.timeout(20)


def run(argv):
    parser = argparse.ArgumentParser(prog="servocell")
    cli_laser.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_on_status_off(capsys):
    with LaserFirmwareEmulator() as emu:
        assert run(["laser", "on", "--port", emu.link, "--timeout", "0.2"]) == 0
        assert emu.is_on  # not switched off again when the command exits
        assert capsys.readouterr().out.strip() == "on"
        assert run(["laser", "status", "--port", emu.link]) == 0
        assert capsys.readouterr().out.strip().startswith("on (servocell-laser-emu")
        assert run(["laser", "off", "--port", emu.link]) == 0
        assert not emu.is_on


def test_missing_device_fails_clearly(tmp_path, capsys):
    port = str(tmp_path / "ttyACM9")
    assert run(["laser", "status", "--port", port, "--timeout", "0.1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("gone:") and port in err


def test_silent_device_fails(capsys):
    with LaserFirmwareEmulator() as emu:
        emu.go_silent()
        assert run(["laser", "on", "--port", emu.link, "--timeout", "0.1"]) == 1
        assert "no reply" in capsys.readouterr().err
