"""`servocell arm status` and `servocell arm jog` against the emulator (through cell.cli_arm.register)."""

from __future__ import annotations

import argparse
import time

import numpy as np
import pytest

from servocell.cell.cli import arm as cli_arm
from servocell.sim.ur_controller import free_loopback_address
from _util import emulator  # noqa: E402

pytestmark = pytest.mark.timeout(60)


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="servocell")
    cli_arm.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


@pytest.fixture(scope="module")
def emu():
    yield from emulator()


def test_status_prints_pose_and_modes(emu, capsys):
    assert run(["arm", "status", "--host", emu.host]) == 0
    out = capsys.readouterr().out
    assert "+0.4000, +0.0000, +0.4000" in out and "RUNNING" in out and "NORMAL" in out and "advancing" in out


def test_status_without_controller_fails_clearly(capsys):
    host = free_loopback_address()  # nothing listens there
    t0 = time.monotonic()
    assert run(["arm", "status", "--host", host, "--timeout", "5"]) == 1
    assert time.monotonic() - t0 < 5.5
    err = capsys.readouterr().err
    assert "cannot read status" in err and host in err


def test_jog_moves_clamped_then_stops(emu, capsys):
    p0 = np.array(emu.state()["tcp_pose"])
    rc = run(["arm", "jog", "--host", emu.host, "--twist", "0,0,0.2,0,0,0", "--seconds", "0.6",
              "--max-linear-speed", "0.05"])
    assert rc == 0
    st = emu.state()
    dz = st["tcp_pose"][2] - p0[2]
    assert dz == pytest.approx(0.05 * 0.6, abs=0.012)  # clamped to 0.05 m/s
    assert np.allclose(st["tcp_twist"], 0.0)
    out = capsys.readouterr().out
    assert "jog" in out and "stopped at" in out


def test_jog_rejects_bad_twist(emu):
    with pytest.raises(SystemExit):
        run(["arm", "jog", "--host", emu.host, "--twist", "1,2,3", "--seconds", "1"])
