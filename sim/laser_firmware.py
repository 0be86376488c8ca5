"""Emulator of the laser pointer's microcontroller firmware, served on a pseudo-terminal.

The real driver (``drivers.laser.SerialLaser``) opens the pty's slave side exactly as it opens a
USB-serial device, so its timeouts, reconnects and parsing are exercised for real. The protocol is
documented in ``docs/laser-protocol.md``.

A stable symlink (``.link``) is re-pointed at the current slave each time the emulator (re)appears,
as udev does with ``/dev/serial/by-id/...`` for a real USB device. Fault injection:

- ``go_silent()``: reads and drops every command, never answers (a hung firmware);
- ``answer_garbage()``: answers noise instead of replies and does not act (a baud-rate mismatch);
- ``delay_replies(s)``: answers correctly but ``s`` seconds late (replies then arrive stale);
- ``vanish()``: closes the pty and removes the link (the USB cable is pulled; the laser goes off);
- ``come_back()``: a new pty, the link re-pointed to it, a boot banner (the cable is plugged back);
- ``normal()``: back to correct, prompt answers.

Run ``python -m servocell.sim.laser_firmware --link /tmp/servocell-laser`` to serve it by hand.
"""

from __future__ import annotations

import argparse
import collections
import os
import random
import select
import shutil
import sys
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path

from servocell.drivers.files import run_directory
from servocell.sim.laser import LaserBeamLink

FIRMWARE_NAME = "servocell-laser-emu"
FIRMWARE_VERSION = "1.0.0"
MAX_LINE = 64  # bytes, without the terminator

# Error codes (docs/laser-protocol.md)
ERR_UNKNOWN_COMMAND = 1
ERR_MALFORMED = 2
ERR_LINE_TOO_LONG = 3
ERR_HARDWARE = 4


@dataclass
class _Pty:
    master: int
    slave: int  # kept open by the emulator so the master never reads EIO while the driver reconnects
    slave_path: str


class LaserFirmwareEmulator:
    """Serves the laser line protocol on a pty.

    laser: optional object with ``on()`` and ``off()`` (e.g. the simulated world's laser), switched
    when the emulated firmware is commanded. If it raises or returns False, the firmware answers
    ``ERR 4``.
    link: path of the stable symlink to the slave; a temporary directory is used if None.
    """

    def __init__(self, laser=None, *, link: str | None = None, name: str = FIRMWARE_NAME,
                 version: str = FIRMWARE_VERSION, banner: bool = True, seed: int = 0):
        self.laser = laser
        self.name = name
        self.version = version
        self.banner = banner
        self._tmpdir: Path | None = None
        if link is None:  # a private directory (a killed run's is removed by the next one)
            self._tmpdir = run_directory("servocell-laser-")
            link = os.path.join(self._tmpdir, "laser")
        self.link = os.path.abspath(link)
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._mode = "normal"
        self._reply_delay_s = 0.0
        self._is_on = False
        self._pty: _Pty | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        self.received: collections.deque[str] = collections.deque(maxlen=1000)  # last command lines
        self.switch_count = 0
        self._closed = False
        self._banner_pending = False

    # --- lifecycle ---------------------------------------------------------------

    def start(self) -> "LaserFirmwareEmulator":
        if self._closed:
            raise RuntimeError("LaserFirmwareEmulator: closed")
        if self._pty is None:
            self._appear(banner=False)
        return self

    def stop(self) -> None:
        """Stop serving, close the pty and remove the link (idempotent)."""
        self._disappear()
        if not self._closed:
            self._closed = True
            os.close(self._wake_r)
            os.close(self._wake_w)
            if self._tmpdir is not None:
                shutil.rmtree(self._tmpdir, ignore_errors=True)

    close = stop

    def __enter__(self) -> "LaserFirmwareEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- what the world sees -------------------------------------------------------

    @property
    def port(self) -> str | None:
        """Path of the current pty slave (e.g. /dev/pts/5); None while vanished."""
        p = self._pty
        return p.slave_path if p else None

    @property
    def present(self) -> bool:
        return self._pty is not None

    @property
    def is_on(self) -> bool:
        return self._is_on

    @property
    def mode(self) -> str:
        return self._mode

    # --- fault injection -----------------------------------------------------------

    def normal(self) -> None:
        with self._lock:
            self._mode = "normal"
            self._reply_delay_s = 0.0

    def go_silent(self) -> None:
        with self._lock:
            self._mode = "silent"

    def answer_garbage(self) -> None:
        with self._lock:
            self._mode = "garbage"

    def delay_replies(self, delay_s: float) -> None:
        """Answer correctly, but ``delay_s`` late (the serve loop sleeps, as a busy firmware would)."""
        with self._lock:
            self._mode = "normal"
            self._reply_delay_s = float(delay_s)

    def vanish(self) -> None:
        """Close the pty (the driver's reads and writes then fail) and remove the link.

        The microcontroller loses power with its USB link, so the laser goes off."""
        self._disappear()
        self._power_off()

    def come_back(self) -> str:
        """A new pty with the link re-pointed to it; returns the new slave path."""
        if self._pty is None:
            self._appear(banner=self.banner)
        return self.port  # type: ignore[return-value]

    # --- internals -----------------------------------------------------------------

    def _power_off(self) -> None:
        if self._is_on:
            self.switch_count += 1
        self._is_on = False
        if self.laser is not None:
            try:
                self.laser.off()
            except Exception:
                pass

    def _appear(self, banner: bool) -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        slave_path = os.ttyname(slave)
        self._pty = _Pty(master, slave, slave_path)
        tmp = f"{self.link}.tmp{os.getpid()}"
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        os.symlink(slave_path, tmp)
        os.replace(tmp, self.link)  # atomic re-point
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, args=(self._pty, banner),
                                        name="laser-firmware", daemon=True)
        self._thread.start()

    def _disappear(self) -> None:
        p = self._pty
        if p is None:
            return
        self._stop.set()
        os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        # drain the wake pipe
        while select.select([self._wake_r], [], [], 0)[0]:
            os.read(self._wake_r, 64)
        try:
            if os.path.islink(self.link) and os.readlink(self.link) == p.slave_path:
                os.unlink(self.link)
        except FileNotFoundError:
            pass
        self._pty = None
        for fd in (p.master, p.slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def _write(self, fd: int, data: bytes) -> None:
        try:
            os.write(fd, data)
        except OSError:
            pass

    def _serve(self, p: _Pty, banner: bool) -> None:
        # An untagged boot line, as a microcontroller prints after reset. A real one boots when the
        # port is opened (DTR), so its banner races the first command: the emulator sends it just
        # before its first reply (sent at once it would be flushed by the opening driver).
        self._banner_pending = banner
        buf = b""
        overflow = False
        while not self._stop.is_set():
            try:
                ready = select.select([p.master, self._wake_r], [], [], 0.5)[0]
            except (OSError, ValueError):
                return
            if self._stop.is_set():
                return
            if p.master not in ready:
                continue
            try:
                chunk = os.read(p.master, 4096)
            except OSError:  # no slave open: keep waiting
                time.sleep(0.01)
                continue
            if not chunk:
                continue
            buf += chunk
            while True:
                nl = buf.find(b"\n")
                if nl < 0:
                    if len(buf) > MAX_LINE:
                        if not overflow:
                            self._reply(p.master, None, f"ERR {ERR_LINE_TOO_LONG} line too long")
                        overflow = True
                        buf = b""
                    break
                raw, buf = buf[:nl], buf[nl + 1:]
                if overflow:  # tail of an over-long line: already answered
                    overflow = False
                    continue
                if len(raw) > MAX_LINE:
                    self._reply(p.master, None, f"ERR {ERR_LINE_TOO_LONG} line too long")
                    continue
                self._handle(p.master, raw.rstrip(b"\r"))

    def _reply(self, fd: int, tag: str | None, text: str) -> None:
        with self._lock:
            mode, delay = self._mode, self._reply_delay_s
        if mode == "silent":
            return
        if mode == "garbage":
            self._write(fd, self._garbage(tag))
            return
        if delay > 0:
            time.sleep(delay)
        if self._banner_pending:
            self._banner_pending = False
            self._write(fd, f"READY {self.name} {self.version}\n".encode())
        self._write(fd, (f"{tag} {text}\n" if tag is not None else f"{text}\n").encode())

    def _garbage(self, tag: str | None) -> bytes:
        r = self._rng
        kind = r.randrange(4)
        if kind == 0:  # binary noise with a terminator
            return bytes(r.randrange(256) for _ in range(r.randrange(3, 20))).replace(b"\n", b"") + b"\n"
        if kind == 1:  # the right tag, nonsense reply
            return f"{tag if tag is not None else ''} OK MAYBE\n".encode()
        if kind == 2:  # noise without a terminator
            return bytes(r.randrange(0x80, 0x100) for _ in range(r.randrange(3, 20)))
        return b"\xff\xfe STATE ON\n"

    def _handle(self, fd: int, raw: bytes) -> None:
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            self._reply(fd, None, f"ERR {ERR_MALFORMED} non-ASCII input")
            return
        if not line:
            return
        self.received.append(line)
        tokens = line.split()
        tag = None
        if tokens[0].isdigit():
            tag = tokens.pop(0)
            if len(tag) > 5 or int(tag) > 65535:
                self._reply(fd, None, f"ERR {ERR_MALFORMED} bad tag")
                return
            if not tokens:
                self._reply(fd, tag, f"ERR {ERR_MALFORMED} missing command")
                return
        with self._lock:
            acting = self._mode == "normal"
        cmd = " ".join(tokens).upper()
        if cmd in ("ON", "OFF"):
            if not acting:  # a hung or garbled firmware does not switch the laser
                self._reply(fd, tag, "")
                return
            want = cmd == "ON"
            try:
                ok = (self.laser.on if want else self.laser.off)() if self.laser is not None else True
            except Exception as exc:  # the world's laser refused
                self._reply(fd, tag, f"ERR {ERR_HARDWARE} {type(exc).__name__}: {exc}"[:MAX_LINE])
                return
            if ok is False:  # an on()/off() that reports failure by returning False
                self._reply(fd, tag, f"ERR {ERR_HARDWARE} output did not switch")
                return
            if self._is_on != want:
                self.switch_count += 1
            self._is_on = want
            self._reply(fd, tag, f"OK {cmd}")
        elif cmd in ("?", "STATE?"):
            self._reply(fd, tag, f"STATE {'ON' if self._is_on else 'OFF'}")
        elif cmd == "ID?":
            self._reply(fd, tag, f"ID {self.name} {self.version}")
        else:
            self._reply(fd, tag, f"ERR {ERR_UNKNOWN_COMMAND} unknown command")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m servocell.sim.laser_firmware",
                                 description="Serve the laser pointer's serial protocol on a pty.")
    ap.add_argument("--link", default="/tmp/servocell-laser",
                    help="stable symlink to the pty slave (default %(default)s)")
    ap.add_argument("--beam", help="also switch this beam flag file (sim.laser.LaserBeamLink), which a simulated "
                                   "camera ([camera] kind = 'sim', laser_link) reads to draw the spot")
    args = ap.parse_args(argv)
    beam = None
    if args.beam:
        beam = LaserBeamLink(args.beam, create=True)
    emu = LaserFirmwareEmulator(beam, link=args.link)
    emu.start()
    print(f"laser firmware emulator on {emu.port}, link {emu.link}; Ctrl-C to stop", flush=True)
    try:
        last = None
        while True:
            time.sleep(0.2)
            if emu.is_on != last:
                last = emu.is_on
                print(f"laser {'ON' if last else 'OFF'}", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
        if beam is not None:
            beam.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
