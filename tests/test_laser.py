"""SerialLaser against the firmware emulator on a real pty: protocol, faults, reconnect."""

from __future__ import annotations

import os
import threading
import time

import pytest

from servocell.drivers.interfaces import Laser, LaserStatus
from servocell.drivers.laser import SerialLaser
from servocell.sim.laser_firmware import LaserFirmwareEmulator
from _util import wait_for  # noqa: E402

pytestmark = pytest.mark.timeout(20)


class WorldLaser:
    """Duck-typed stand-in for the simulated world's laser."""

    def __init__(self, fail: bool = False):
        self.lit = False
        self.fail = fail
        self.calls: list[str] = []

    def on(self):
        self.calls.append("on")
        if self.fail:
            raise RuntimeError("interlock open")
        self.lit = True

    def off(self):
        self.calls.append("off")
        self.lit = False


@pytest.fixture
def world():
    return WorldLaser()


@pytest.fixture
def emu(world):
    e = LaserFirmwareEmulator(world).start()
    yield e
    e.stop()


@pytest.fixture
def laser(emu):
    drv = SerialLaser(emu.link, timeout_s=0.1, retries=1, backoff_initial_s=0.02, backoff_max_s=0.16)
    yield drv
    drv.close()


def test_implements_laser_protocol(laser):
    assert isinstance(laser, Laser)


def test_on_off_state_switch_the_world(laser, emu, world):
    st = laser.state()
    assert st.status is LaserStatus.OFF and st.reason == ""
    assert laser.on() is True
    assert world.lit and emu.is_on
    assert laser.state().status is LaserStatus.ON
    assert laser.off() is True
    assert not world.lit
    assert laser.state().status is LaserStatus.OFF
    assert world.calls == ["on", "off"]


def test_commands_are_tagged_and_timestamps_monotonic(laser, emu):
    t0 = time.monotonic_ns()
    laser.on()
    s1 = laser.state()
    s2 = laser.state()
    assert t0 <= s1.timestamp_ns <= s2.timestamp_ns <= time.monotonic_ns()
    tagged = [line for line in emu.received if line.split()[0].isdigit()]
    assert len(tagged) == len(emu.received) >= 3
    tags = [int(line.split()[0]) for line in tagged]
    assert tags == sorted(set(tags))  # fresh tag per command


def test_identify(laser):
    assert laser.identify() == "servocell-laser-emu 1.0.0"


def test_exclusive_open(laser, emu):
    assert laser.state().status is LaserStatus.OFF
    other = SerialLaser(emu.link, timeout_s=0.1)
    try:
        st = other.state()
        assert st.status is LaserStatus.GONE
        assert "cannot open" in st.reason and emu.link in st.reason
        assert other.on() is False
    finally:
        other.close()
    assert laser.on() is True  # the owner is unaffected


def test_silent_device_is_unknown_within_timeout(laser, emu, world):
    emu.go_silent()
    t = time.monotonic()
    assert laser.on() is False
    elapsed = time.monotonic() - t
    assert elapsed < 0.1 * 2 + 0.15  # two attempts of timeout_s, plus slack
    st = laser.last_state
    assert st.status is LaserStatus.UNKNOWN and "no reply" in st.reason
    assert not world.lit
    assert laser.state().status is LaserStatus.UNKNOWN
    emu.normal()
    assert laser.on() is True and world.lit


def test_garbage_is_unknown_never_a_state(laser, emu):
    emu.answer_garbage()  # one of its noises is b"\xff\xfe STATE ON\n"
    for _ in range(6):
        st = laser.state()
        assert st.status is LaserStatus.UNKNOWN, st
        assert laser.on() is False
    assert laser.stats["garbage_lines"] > 0
    emu.normal()
    assert laser.state().status is LaserStatus.OFF


def test_stale_reply_never_taken_for_a_new_one(emu, world):
    drv = SerialLaser(emu.link, timeout_s=0.1, retries=0)
    try:
        emu.delay_replies(0.15)  # the ON reply arrives ~50 ms after the driver gave up
        assert drv.on() is False
        assert drv.last_state.status is LaserStatus.UNKNOWN
        emu.normal()
        # OFF is sent while "<tag> OK ON" is still on its way: the driver must skip it
        assert drv.off() is True
        assert drv.state().status is LaserStatus.OFF
        assert not world.lit
        assert drv.stats["stale_replies"] == 1  # it was seen, and skipped
    finally:
        drv.close()


def test_stale_bytes_in_the_input_are_flushed(emu):
    drv = SerialLaser(emu.link, timeout_s=0.1)
    try:
        assert drv.state().status is LaserStatus.OFF
        # the firmware pushes an unsolicited "ON" reply with the driver's next tag
        os.write(emu._pty.master, f"{drv._tag + 1} STATE ON\n".encode())  # noqa: SLF001
        time.sleep(0.05)
        assert drv.state().status is LaserStatus.OFF
    finally:
        drv.close()


def test_error_reply_from_device(emu):
    world = WorldLaser(fail=True)
    emu.laser = world
    drv = SerialLaser(emu.link, timeout_s=0.1)
    try:
        assert drv.on() is False
        st = drv.last_state
        assert st.status is LaserStatus.UNKNOWN
        assert "ERR 4" in st.reason and "interlock open" in st.reason
    finally:
        drv.close()


def test_world_laser_returning_false_is_an_error(emu):
    class Refusing:
        def on(self):
            return False

        def off(self):
            return True

    emu.laser = Refusing()
    drv = SerialLaser(emu.link, timeout_s=0.1)
    try:
        assert drv.on() is False
        assert "ERR 4 output did not switch" in drv.last_state.reason
        assert drv.state().status is LaserStatus.OFF
        assert drv.off() is True
    finally:
        drv.close()


def test_survives_vanished_and_returning_pty(laser, emu, world):
    assert laser.on() is True
    old_slave = emu.port
    emu.vanish()
    assert not world.lit  # the MCU lost power
    t = time.monotonic()
    assert laser.on() is False
    assert time.monotonic() - t < 0.5
    st = laser.state()
    assert st.status is LaserStatus.GONE and st.reason
    # while gone, calls return quickly and keep saying GONE
    for _ in range(5):
        t = time.monotonic()
        assert laser.state().status is LaserStatus.GONE
        assert time.monotonic() - t < 0.1
        time.sleep(0.03)
    assert laser.stats["open_failures"] >= 1
    emu.come_back()
    assert emu.port != old_slave or os.path.realpath(emu.link) == emu.port
    st = wait_for(lambda: laser.state().status is LaserStatus.OFF, 3.0)
    assert st, laser.last_state
    assert laser.on() is True and world.lit
    assert laser.stats["disconnects"] == 1 and laser.stats["opens"] == 2


def test_backoff_grows_and_is_capped(emu):
    drv = SerialLaser(emu.link, timeout_s=0.05, backoff_initial_s=0.01, backoff_max_s=0.04, connect=False)
    try:
        emu.vanish()
        delays, times = [], []
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline and len(delays) < 6:
            before = drv.stats["open_failures"]
            st = drv.state()
            assert st.status is LaserStatus.GONE
            if drv.stats["open_failures"] > before:  # an open attempt was made (and failed)
                times.append(time.monotonic())
                delays.append(float(st.reason.rsplit("next attempt in ", 1)[1].split()[0]))
            time.sleep(0.002)
        assert delays == [0.01, 0.02, 0.04, 0.04, 0.04, 0.04]  # doubling, capped
        gaps = [b - a for a, b in zip(times, times[1:])]
        assert all(g >= d - 0.002 for g, d in zip(gaps, delays)), (gaps, delays)  # no attempt too early
        emu.come_back()
        assert wait_for(lambda: drv.state().status is LaserStatus.OFF, 2.0)
        assert drv.reconnect_now() is True
    finally:
        drv.close()


def test_backoff_resets_after_a_good_open(emu):
    drv = SerialLaser(emu.link, timeout_s=0.05, backoff_initial_s=0.01, backoff_max_s=0.08)
    try:
        for _ in range(2):
            emu.vanish()
            assert drv.state().status is LaserStatus.GONE  # the I/O error
            fails = []
            while len(fails) < 3:
                before = drv.stats["open_failures"]
                st = drv.state()
                if drv.stats["open_failures"] > before:
                    fails.append(st.reason.rsplit("next attempt in ", 1)[1].split()[0])
                time.sleep(0.002)
            assert fails == ["0.01", "0.02", "0.04"]
            emu.come_back()
            assert wait_for(lambda: drv.state().status is LaserStatus.OFF, 2.0)
    finally:
        drv.close()


def test_vanish_during_a_command(emu, world):
    drv = SerialLaser(emu.link, timeout_s=1.0, retries=0)
    try:
        assert drv.state().status is LaserStatus.OFF
        emu.go_silent()
        threading.Timer(0.05, emu.vanish).start()
        t = time.monotonic()
        assert drv.on() is False
        assert time.monotonic() - t < 0.5  # the read failed at once, it did not wait for the timeout
        assert drv.last_state.status is LaserStatus.GONE
        emu.come_back()
        emu.normal()
        assert wait_for(lambda: drv.on(), 2.0)
        assert world.lit
    finally:
        drv.close()


def test_missing_port_at_start_is_gone_not_raise(tmp_path):
    drv = SerialLaser(str(tmp_path / "nope"), timeout_s=0.05)
    try:
        st = drv.state()
        assert st.status is LaserStatus.GONE and "nope" in st.reason
        assert drv.on() is False and drv.off() is False
        assert drv.identify() is None
    finally:
        drv.close()


def test_thread_safe_concurrent_callers(laser, emu):
    errors: list[BaseException] = []
    results: list[bool] = []

    def worker(n):
        try:
            for i in range(15):
                results.append(laser.on() if (i + n) % 2 else laser.off())
                assert laser.state().status in (LaserStatus.ON, LaserStatus.OFF)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(n,)) for n in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert not any(t.is_alive() for t in threads)
    assert not errors
    assert len(results) == 60 and all(results)
    assert laser.stats["stale_replies"] == 0 and laser.stats["timeouts"] == 0


def test_close_switches_off_and_is_idempotent(emu, world):
    drv = SerialLaser(emu.link, timeout_s=0.1)
    assert drv.on() is True and world.lit
    drv.close()
    assert not world.lit
    drv.close()
    assert drv.state().status is LaserStatus.GONE
    assert drv.on() is False


def test_close_can_leave_it_on(emu, world):
    drv = SerialLaser(emu.link, timeout_s=0.1, off_on_close=False)
    assert drv.on() is True
    drv.close()
    assert world.lit


def test_loop_url_is_accepted():
    # loop:// echoes our own command back: wrong tag body -> never a valid state
    drv = SerialLaser("loop://", timeout_s=0.05, retries=0)
    try:
        st = drv.state()
        assert st.status is LaserStatus.UNKNOWN
        assert drv.connected
    finally:
        drv.close()


@pytest.mark.hardware
@pytest.mark.skipif(os.environ.get("SERVOCELL_HARDWARE") != "1" or not os.environ.get("SERVOCELL_LASER_PORT"),
                    reason="needs the laser board: set SERVOCELL_HARDWARE=1 and SERVOCELL_LASER_PORT")
def test_real_laser_board():
    with SerialLaser(os.environ["SERVOCELL_LASER_PORT"], timeout_s=0.5, settle_s=2.0) as drv:
        assert drv.identify()
        assert drv.on() is True and drv.state().status is LaserStatus.ON
        assert drv.off() is True and drv.state().status is LaserStatus.OFF
