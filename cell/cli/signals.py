"""SIGINT (Ctrl-C) and SIGTERM (systemd, docker stop, kill) as a request to stop, for the commands that
run for a while (``servocell run``, ``servocell record``).

A signal ends such a command the way the end of its ``--duration`` ends it: the cell stopped (the arm
at rest), the recording closed whole (summary and footer), the report written; the command then
exits 128 + the signal's number, 130 for SIGINT and 143 for SIGTERM (the shells' convention), so a
caller tells an interrupted run from a finished one. A second signal, or a stop that takes longer
than its grace period, cuts the waiting short: ``Interrupted`` is raised in the main thread and the
``with`` blocks on the way out still close the cell and the recording (no report then).

    with StopSignals() as stop:              # until told otherwise a signal raises Interrupted
        with Cell(plan) as cell:              # (Cell.start closes what it started on the way out)
            stop.request_mode(ask_cell_to_stop, grace_s=5.0)
            rep = cell.run(...)               # a signal: ask_cell_to_stop(signum) in a helper thread
            stop.finishing()                  # from here signals are only noted
    if stop.signum: return stop.exit_code

The handler itself only notes the signal (a handler runs between two bytecodes of the main thread,
possibly inside a lock the main thread holds: it takes none); the work is done by a helper thread.
"""

from __future__ import annotations

import logging
import signal
import threading
import time

log = logging.getLogger(__name__)

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_POLL_S = 0.05


def exit_code(signum: int) -> int:
    """128 + the signal's number: 130 for SIGINT, 143 for SIGTERM."""
    return 128 + int(signum)


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class Interrupted(BaseException):
    """Raised in the main thread to stop waiting (a BaseException, as KeyboardInterrupt: ``except
    Exception`` on the way out does not swallow it)."""

    def __init__(self, signum: int, why: str) -> None:
        self.signum = int(signum)
        self.name = signal_name(signum)
        self.exit_code = exit_code(signum)
        super().__init__(f"{self.name} {why}")


class StopSignals:
    """Handlers for SIGINT and SIGTERM while the block runs (the previous ones are put back after it).

    Three modes, in this order: ``raise`` (the start: the first signal raises :class:`Interrupted`),
    ``request`` (:meth:`request_mode`: the first signal is a request to stop, the second raises) and
    ``finishing`` (:meth:`finishing`: signals are only noted). :attr:`signum` is the first signal
    received (None: none), :attr:`requested` whether one was."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.count = 0
        self._mode = "raise"
        self._raised = False
        self._escalate = False
        self._on_request = None
        self._grace_s: float | None = None
        self._previous: dict[int, object] = {}
        self._done = threading.Event()
        self._helper: threading.Thread | None = None
        self._main = threading.main_thread().ident

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def exit_code(self) -> int | None:
        return None if self.signum is None else exit_code(self.signum)

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is not threading.main_thread():
            return self  # signal handlers can only be set from the main thread: nothing to do
        for s in SIGNALS:
            self._previous[s] = signal.signal(s, self._handler)
        self._helper = threading.Thread(target=self._help, daemon=True, name="stop-signals")
        self._helper.start()
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()
        if self._helper is not None:
            self._helper.join(1.0)

    def request_mode(self, on_request=None, grace_s: float | None = None) -> None:
        """From now on the first signal asks to stop: ``on_request(signum)`` is called in the helper
        thread (it returns False when the work cannot stop the normal way: then Interrupted at once);
        if the block has not reached :meth:`finishing` ``grace_s`` seconds later, Interrupted."""
        self._on_request, self._grace_s = on_request, grace_s
        self._mode = "request"

    def finishing(self) -> None:
        """The work is over (the report, closing): signals are only noted from now on."""
        self._mode = "finishing"

    def _handler(self, signum, _frame) -> None:
        if self.signum is None:
            self.signum = signum
        self.count += 1
        if self._raised or self._mode == "finishing":
            return
        if self._mode == "raise":
            why = "received before the run started"
        elif self._escalate:
            why = self._escalate
        elif self.count > 1:
            why = "received again"
        else:
            return  # the first one in request mode: the helper thread asks for the stop
        self._raised = True
        raise Interrupted(self.signum, why)

    def _interrupt_main(self, why: str) -> None:
        """Interrupted in the main thread (a signal to it, so a sleep there is cut short)."""
        self._escalate = why
        if not self._raised and self._mode != "finishing":
            signal.pthread_kill(self._main, self.signum)

    def _help(self) -> None:
        while not self._done.wait(_POLL_S):
            if not self.count:
                continue
            name = signal_name(self.signum)
            if self._raised:
                return
            if self._mode == "finishing":
                log.warning(f"{name} received while finishing: finishing first")
                return
            again = "Ctrl-C" if self.signum == signal.SIGINT else name
            log.warning(f"{name} received: stopping as at the end of --duration ({again} again stops at once)")
            try:
                ok = self._on_request is None or self._on_request(self.signum) is not False
            except Exception as exc:  # noqa: BLE001 - then the stop at once
                log.warning(f"{name}: the stop request failed ({type(exc).__name__}: {exc})")
                ok = False
            if not ok:
                self._interrupt_main("received while the cell was not running yet")
                return
            if self._grace_s is None:
                return
            end = time.monotonic() + self._grace_s
            while self._mode == "request" and not self._raised and time.monotonic() < end:
                if self._done.wait(_POLL_S):
                    return
            if self._mode == "request" and not self._raised:
                log.warning(f"{name}: not stopped within {self._grace_s:g} s: stopping at once")
                self._interrupt_main(f"received: the run did not stop within {self._grace_s:g} s")
            return
