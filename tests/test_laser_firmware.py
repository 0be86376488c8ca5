"""The firmware emulator's protocol, spoken raw over its pty (no driver in between)."""

from __future__ import annotations

import os
import select
import time

import pytest
import serial

from servocell.sim.laser_firmware import LaserFirmwareEmulator

pytestmark = pytest.mark.timeout(20)


@pytest.fixture
def emu():
    e = LaserFirmwareEmulator(banner=True).start()
    yield e
    e.stop()


@pytest.fixture
def port(emu):
    s = serial.Serial(emu.link, timeout=0.3, exclusive=True)
    yield s
    s.close()


def ask(port, line: bytes) -> bytes:
    port.reset_input_buffer()
    port.write(line)
    return port.readline()


def test_replies(port):
    assert ask(port, b"ON\n") == b"OK ON\n"
    assert ask(port, b"?\n") == b"STATE ON\n"
    assert ask(port, b"off\r\n") == b"OK OFF\n"  # case-insensitive, CRLF tolerated
    assert ask(port, b"STATE?\n") == b"STATE OFF\n"
    assert ask(port, b"ID?\n").startswith(b"ID servocell-laser-emu ")
    assert ask(port, b"7 ON\n") == b"7 OK ON\n"  # tag echoed
    assert ask(port, b"65535 STATE?\n") == b"65535 STATE ON\n"


def test_error_replies(port):
    assert ask(port, b"BLINK\n") == b"ERR 1 unknown command\n"
    assert ask(port, b"3 BLINK\n") == b"3 ERR 1 unknown command\n"
    assert ask(port, b"99999999 ON\n") == b"ERR 2 bad tag\n"
    assert ask(port, b"12\n") == b"12 ERR 2 missing command\n"
    assert ask(port, b"\xff\xfe\n") == b"ERR 2 non-ASCII input\n"
    assert ask(port, b"A" * 100 + b"\n") == b"ERR 3 line too long\n"
    assert ask(port, b"STATE?\n") == b"STATE OFF\n"  # still in sync after the errors


def test_silent_and_garbage_modes(emu, port):
    emu.go_silent()
    assert ask(port, b"1 ON\n") == b""
    assert not emu.is_on
    emu.answer_garbage()
    replies = [ask(port, b"%d STATE?\n" % i) for i in range(8)]
    assert all(not r.startswith(b"%d STATE" % i) for i, r in enumerate(replies))
    emu.normal()
    assert ask(port, b"2 ON\n") == b"2 OK ON\n"


def test_vanish_and_come_back_repoints_the_link(emu):
    s = serial.Serial(emu.link, timeout=0.2)
    try:
        first = emu.port
        assert os.path.realpath(emu.link) == first
        emu.vanish()
        assert not os.path.lexists(emu.link) and emu.port is None
        with pytest.raises(serial.SerialException):
            s.write(b"ON\n")
            s.read(1)
    finally:
        s.close()
    new = emu.come_back()
    assert os.path.realpath(emu.link) == new
    s = serial.Serial(emu.link, timeout=0.3)
    try:
        s.write(b"?\n")
        assert s.readline().startswith(b"READY servocell-laser-emu")  # boot banner, untagged
        assert s.readline() == b"STATE OFF\n"
    finally:
        s.close()


def test_stop_removes_everything():
    e = LaserFirmwareEmulator().start()
    link, slave, thread = e.link, e.port, e._thread  # noqa: SLF001
    assert os.path.exists(slave)
    e.stop()
    assert not os.path.lexists(link)
    assert thread is not None and not thread.is_alive()
    e.stop()  # idempotent


def test_manual_mode_runs(tmp_path):
    import subprocess
    import sys

    link = tmp_path / "laser"
    p = subprocess.Popen([sys.executable, "-m", "servocell.sim.laser_firmware", "--link", str(link)],
                         stdout=subprocess.PIPE, text=True, cwd=os.path.dirname(os.path.dirname(__file__)))
    try:
        ready = select.select([p.stdout], [], [], 10)[0]
        assert ready, "emulator did not start"
        assert "laser firmware emulator on /dev/pts/" in p.stdout.readline()
        s = serial.Serial(str(link), timeout=1.0)
        try:
            s.write(b"1 ON\n")
            assert s.readline() == b"1 OK ON\n"
        finally:
            s.close()
    finally:
        p.terminate()
        p.wait(timeout=5)
    deadline = time.monotonic() + 2
    while os.path.lexists(link) and time.monotonic() < deadline:
        time.sleep(0.02)
