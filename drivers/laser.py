"""Laser pointer on a microcontroller, switched over a serial line (pyserial).

Protocol: ``docs/laser-protocol.md``. In short: ASCII lines ending in ``\\n``; the driver prefixes
each command with a decimal tag (``17 ON``) that the firmware echoes in its reply (``17 OK ON``), and
flushes its input before each command, so a late or stale reply is never taken for the answer to a
new command.

``SerialLaser`` implements ``drivers.interfaces.Laser``. It never raises out of ``on``/``off``/
``state`` for device trouble: they return False / a ``LaserState`` whose ``reason`` says what went
wrong. While the port is missing the status is GONE and the driver re-opens it with a capped
exponential back-off (attempted lazily, on the next call once the back-off has elapsed, so no thread
is needed); garbage or no answer gives UNKNOWN. All methods are thread-safe.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

import serial

try:
    import termios
    _TermiosError: type[BaseException] = termios.error
except ImportError:  # not POSIX
    class _TermiosError(Exception):  # type: ignore[no-redef]
        pass

from servocell.drivers.interfaces import LaserState, LaserStatus

log = logging.getLogger(__name__)

TAG_MODULO = 65536


def _describe(exc: BaseException) -> str:
    if isinstance(exc, _TermiosError) and len(exc.args) == 2:  # termios.error is (errno, text)
        return f"termios.error: [Errno {exc.args[0]}] {exc.args[1]}"
    return f"{type(exc).__name__}: {exc}"


class SerialLaser:
    """A laser pointer behind a serial port.

    port: device path (use a stable one, e.g. /dev/serial/by-id/...) or a pyserial URL (loop://,
      socket://host:port, spy://...), opened with ``serial.serial_for_url``.
    timeout_s: how long to wait for a reply to one command.
    retries: how many times a command that got no valid reply is re-sent (with a new tag).
    backoff_initial_s / backoff_max_s: re-open delay after a failure, doubled each failure, capped.
    settle_s: wait after opening (an Arduino resets when the port opens and boots for ~1-2 s).
    off_on_close: switch the laser off in ``close()`` (a safety default; the CLI's ``laser on``
      turns it off).
    connect: open at construction (a failure is recorded, not raised).
    serial_factory: for tests, called like ``serial.serial_for_url(port, **kwargs)``.
    """

    def __init__(self, port: str, *, baudrate: int = 115200, timeout_s: float = 0.2,
                 write_timeout_s: float = 0.2, retries: int = 1, backoff_initial_s: float = 0.05,
                 backoff_max_s: float = 2.0, settle_s: float = 0.0, off_on_close: bool = True,
                 connect: bool = True, name: str = "laser",
                 serial_factory: Callable[..., serial.SerialBase] | None = None):
        if timeout_s <= 0 or write_timeout_s <= 0:
            raise ValueError("SerialLaser: timeouts must be > 0")
        if backoff_initial_s <= 0 or backoff_max_s < backoff_initial_s:
            raise ValueError("SerialLaser: need 0 < backoff_initial_s <= backoff_max_s")
        self.port = port
        self.name = name
        self.baudrate = baudrate
        self.timeout_s = float(timeout_s)
        self.write_timeout_s = float(write_timeout_s)
        self.retries = int(retries)
        self.backoff_initial_s = float(backoff_initial_s)
        self.backoff_max_s = float(backoff_max_s)
        self.settle_s = float(settle_s)
        self.off_on_close = off_on_close
        self._factory = serial_factory or serial.serial_for_url
        self._lock = threading.RLock()
        self._ser: serial.SerialBase | None = None
        self._tag = 0
        self._backoff = self.backoff_initial_s
        self._next_attempt = 0.0  # time.monotonic() of the next allowed open attempt
        self._closed = False
        self._state = LaserState(LaserStatus.GONE, time.monotonic_ns(), "not opened yet")
        self.identity: str | None = None
        # counters, for tests and diagnostics
        self.stats = {"opens": 0, "open_failures": 0, "disconnects": 0, "stale_replies": 0,
                      "garbage_lines": 0, "timeouts": 0, "commands": 0}
        if connect:
            with self._lock:
                self._ensure_open()

    # --- public API (drivers.interfaces.Laser) ----------------------------------------

    def on(self) -> bool:
        """Switch the laser on; True only if the device acknowledged ``OK ON``."""
        return self._switch(True)

    def off(self) -> bool:
        """Switch the laser off; True only if the device acknowledged ``OK OFF``."""
        return self._switch(False)

    def state(self) -> LaserState:
        """Ask the device (``STATE?``) and return what it said; GONE/UNKNOWN with a reason otherwise."""
        with self._lock:
            if not self._ensure_open():
                return self._state
            reply = self._transact("STATE?", ("STATE ON", "STATE OFF"))
            if reply is not None:
                self._set(LaserStatus.ON if reply == "STATE ON" else LaserStatus.OFF)
            return self._state

    # --- more API -------------------------------------------------------------------

    @property
    def last_state(self) -> LaserState:
        """The last known state, without talking to the device."""
        return self._state

    @property
    def connected(self) -> bool:
        return self._ser is not None

    def identify(self) -> str | None:
        """``ID?``: the firmware's name and version (e.g. ``servocell-laser-emu 1.0.0``), or None."""
        with self._lock:
            if not self._ensure_open():
                return None
            reply = self._transact("ID?", None, prefix="ID ")
            if reply is not None:
                self.identity = reply[3:]
            return self.identity if reply is not None else None

    def reconnect_now(self) -> bool:
        """Forget the back-off and try to (re)open at once."""
        with self._lock:
            self._next_attempt = 0.0
            return self._ensure_open()

    def close(self) -> None:
        """Switch off (if ``off_on_close``) and close the port. Idempotent; never raises."""
        with self._lock:
            if self._closed:
                return
            if self.off_on_close and self._ser is not None:
                self._transact("OFF", ("OK OFF",))
            self._closed = True
            self._drop(f"{self.port}: closed", disconnect=False)

    def __enter__(self) -> "SerialLaser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # last resort; close() is the way
        try:
            if not self._closed and self._ser is not None:
                self._ser.close()
        except Exception:
            pass

    # --- internals --------------------------------------------------------------------

    def _set(self, status: LaserStatus, reason: str = "") -> None:
        self._state = LaserState(status, time.monotonic_ns(), reason)

    def _switch(self, want_on: bool) -> bool:
        cmd = "ON" if want_on else "OFF"
        with self._lock:
            if not self._ensure_open():
                return False
            reply = self._transact(cmd, (f"OK {cmd}",))
            if reply is None:
                return False
            self._set(LaserStatus.ON if want_on else LaserStatus.OFF)
            return True

    def _ensure_open(self) -> bool:
        """Caller holds the lock. True if the port is open (opening it if the back-off allows)."""
        if self._ser is not None:
            return True
        if self._closed:
            self._set(LaserStatus.GONE, f"{self.port}: driver closed")
            return False
        now = time.monotonic()
        if now < self._next_attempt:
            prev = self._state.reason.split("; next attempt")[0]
            self._set(LaserStatus.GONE, f"{prev}; next attempt in {self._next_attempt - now:.2f} s")
            return False
        try:
            ser = self._factory(self.port, baudrate=self.baudrate, timeout=min(0.05, self.timeout_s),
                                write_timeout=self.write_timeout_s, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            self.stats["open_failures"] += 1
            delay = self._backoff
            self._next_attempt = time.monotonic() + delay
            self._backoff = min(self._backoff * 2.0, self.backoff_max_s)
            self._set(LaserStatus.GONE, f"{self.port}: cannot open ({exc}); next attempt in {delay:.2f} s")
            log.debug("%s: open failed: %s", self.name, exc)
            return False
        self._ser = ser
        self.stats["opens"] += 1
        self._backoff = self.backoff_initial_s
        self._next_attempt = 0.0
        if self.settle_s > 0:
            time.sleep(self.settle_s)
        self._set(LaserStatus.UNKNOWN, f"{self.port}: opened, state not read yet")
        log.info("%s: opened %s", self.name, self.port)
        return True

    def _drop(self, reason: str, disconnect: bool = True) -> None:
        """Caller holds the lock. Close the port and go GONE; the next call may re-open it."""
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:
                pass
        if disconnect:
            self.stats["disconnects"] += 1
            self._next_attempt = time.monotonic() + self._backoff
            log.warning("%s: %s", self.name, reason)
        self._set(LaserStatus.GONE, reason)

    def _next_tag(self) -> str:
        self._tag = (self._tag + 1) % TAG_MODULO
        return str(self._tag)

    def _transact(self, cmd: str, accept: tuple[str, ...] | None, prefix: str | None = None) -> str | None:
        """Caller holds the lock and the port is open. Send ``cmd`` with a fresh tag and return the
        reply body if it is one of ``accept`` (or starts with ``prefix``); otherwise None, with the
        state set to UNKNOWN (no/garbled answer, ERR) or GONE (port failure)."""
        ser = self._ser
        assert ser is not None
        why = ""
        for _attempt in range(self.retries + 1):
            tag = self._next_tag()
            self.stats["commands"] += 1
            try:
                ser.reset_input_buffer()  # anything already waiting is stale by definition
                ser.write(f"{tag} {cmd}\n".encode("ascii"))
                ser.flush()
                body, why = self._await(ser, tag)
            except serial.SerialTimeoutException as exc:  # write blocked: device not draining
                why = f"write timed out ({exc})"
                body = None
            except (serial.SerialException, OSError, _TermiosError, TypeError, AttributeError) as exc:
                # TypeError/AttributeError: pyserial on a port whose fd was closed under it
                self._drop(f"{self.port}: device gone ({_describe(exc)})")
                return None
            if body is None:
                continue
            if body.startswith("ERR"):
                self._set(LaserStatus.UNKNOWN, f"{self.port}: {cmd} refused: {body}")
                return None
            if (accept is not None and body in accept) or (prefix is not None and body.startswith(prefix)):
                return body
            why = f"unexpected reply {body!r} to {cmd}"
            self.stats["garbage_lines"] += 1
        self._set(LaserStatus.UNKNOWN, f"{self.port}: {cmd}: {why}")
        return None

    def _await(self, ser: serial.SerialBase, tag: str) -> tuple[str | None, str]:
        """Read lines until one carries ``tag`` or ``timeout_s`` passes. Returns (body, why)."""
        deadline = time.monotonic() + self.timeout_s
        buf = b""
        last_bad = None
        while True:
            nl = buf.find(b"\n")
            while nl >= 0:
                raw, buf = buf[:nl].rstrip(b"\r"), buf[nl + 1:]
                nl = buf.find(b"\n")
                try:
                    line = raw.decode("ascii").strip()
                except UnicodeDecodeError:
                    self.stats["garbage_lines"] += 1
                    last_bad = raw
                    continue
                if not line:
                    continue
                head, _, body = line.partition(" ")
                if head == tag:
                    return body.strip(), ""
                if head.isdigit():
                    self.stats["stale_replies"] += 1  # a reply to an earlier command: ignore it
                elif line.startswith("ERR"):
                    # untagged error: the firmware could not parse our line at all
                    return line, ""
                elif not line.startswith("READY"):  # READY = boot banner, harmless
                    self.stats["garbage_lines"] += 1
                    last_bad = raw
            if len(buf) > 256:  # no terminator in sight: noise
                self.stats["garbage_lines"] += 1
                last_bad, buf = buf[:32], b""
            if time.monotonic() >= deadline:
                self.stats["timeouts"] += 1
                if last_bad is not None or buf:
                    return None, f"no valid reply within {self.timeout_s:.3f} s (got {(last_bad or buf)[:32]!r})"
                return None, f"no reply within {self.timeout_s:.3f} s"
            chunk = ser.read(ser.in_waiting or 1)  # blocks at most the port timeout (<= 50 ms)
            buf += chunk
