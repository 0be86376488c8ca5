"""The processes of a running simulated cell seen from outside it, from /proc (no psutil): a process's
children and descendants, whether one is still running, its command line; the UR controller emulator
among them and its control channel (sim.ur_controller); `servocell run` itself in a subprocess, with
an emulator that outlives it (:class:`RuntimeProcess`). For fault campaigns that signal the cell's
processes (bench/faults.py, tests/test_faults.py, tests/test_recording.py). Linux only."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from servocell.sim.ur_controller import OWNER_ENV, control_request


def children(pid: int) -> list[int]:
    """A process's direct children (every thread's); [] once it is gone."""
    out: list[int] = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def descendants(pid: int) -> list[int]:
    """Every process below ``pid``: children, their children, ... (parents before their children)."""
    out: list[int] = []
    todo = [pid]
    while todo:
        kids = children(todo.pop())
        out += kids
        todo += kids
    return out


def cmdline(pid: int) -> str:
    """A process's command line, its arguments separated by spaces ("" once it is gone)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def alive(pid: int) -> bool:
    """Whether the process still runs (a zombie, finished but not yet reaped, does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


class EmulatorControl:
    """The control channel of a UR controller emulator that runs already (``python -m
    servocell.sim.ur_controller``, started by someone else: a cell's runtime): ``control(command)`` ->
    its JSON reply, ``state()``. Always close it."""

    def __init__(self, host: str, control_port: int, pid: int | None = None, timeout_s: float = 5.0) -> None:
        self.host, self.control_port, self.pid = host, control_port, pid
        self._sock = socket.create_connection((host, control_port), timeout=timeout_s)
        self._file = self._sock.makefile("rwb")
        self._lock = threading.Lock()  # one request and its reply at a time (as EmulatorProcess.control)

    @classmethod
    def of_process(cls, pid: int, timeout_s: float = 5.0) -> "EmulatorControl":
        """Attach to the emulator process ``pid`` (``--host``, ``--control-port``: its command line)."""
        args = cmdline(pid).split()
        try:
            host = args[args.index("--host") + 1]
            port = int(args[args.index("--control-port") + 1])
        except (ValueError, IndexError):
            raise ValueError(f"process {pid} is not a UR emulator with --host and --control-port: "
                             f"{' '.join(args)!r}") from None
        return cls(host, port, pid, timeout_s)

    def control(self, command: str) -> dict:
        return control_request(self._file, self._lock, command, f"{self.host}:{self.control_port}")

    def state(self) -> dict:
        return self.control("state")

    def close(self) -> None:
        for c in (self._file, self._sock):
            try:
                c.close()
            except OSError:
                pass


def find_emulator(pids) -> int:
    """The UR controller emulator among ``pids`` (e.g. a runtime's descendants); a LookupError if none."""
    for p in pids:
        if "servocell.sim.ur_controller" in cmdline(p):
            return p
    raise LookupError(f"no UR emulator among processes {list(pids)}")


# the command in this interpreter (the installed servocell script may belong to another environment)
SERVOCELL = [sys.executable, "-c", "import sys; from servocell.cell.cli import main; "
             "sys.exit(main(sys.argv[1:]))"]


class RuntimeProcess:
    """``servocell run ARGS`` in a subprocess (a session of its own, as from a terminal) whose UR
    emulator outlives it: the emulator goes with this process instead ($SERVOCELL_UR_EMULATOR_OWNER),
    so that the arm can be watched at the emulator after the runtime is killed. ``tmpdir``: the run's
    temporary folder (TMPDIR: what it and its nodes leave there can be listed). Its output (stdout
    and stderr, the nodes' logs included) is read into ``lines``, each line's arrival (monotonic ns)
    into ``stamps``.

    After :meth:`wait_running`: ``pids`` (the runtime's descendants then), ``emulator`` (its
    :class:`EmulatorControl`), ``endpoints`` (node name -> its Zenoh endpoint), ``keys`` (an
    ephemeral cell's keys directory). Always close it: the runtime, its descendants and the emulator
    are killed if still there."""

    def __init__(self, args: list[str], tmpdir: str | Path, env: dict | None = None) -> None:
        self.tmpdir = Path(tmpdir)
        env = {**os.environ, **(env or {}), OWNER_ENV: str(os.getpid()), "TMPDIR": str(self.tmpdir)}
        self.proc = subprocess.Popen([*SERVOCELL, "run", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)
        self.lines: list[str] = []
        self.stamps: list[int] = []
        self._running = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.pids: list[int] = []
        self.emulator: EmulatorControl | None = None
        self.endpoints: dict[str, str] = {}
        self.keys: str | None = None

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.stamps.append(time.monotonic_ns())
            self.lines.append(line)
            if "cell running" in line:
                self._running.set()

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def first(self, pattern: str, since_ns: int = 0) -> tuple[int, str] | None:
        """The first output line that arrived from since_ns on and matches ``pattern``: (its arrival, it)."""
        pat = re.compile(pattern)
        for t, line in zip(list(self.stamps), list(self.lines)):
            if t >= since_ns and pat.search(line):
                return t, line.strip()
        return None

    def wait_running(self, timeout_s: float = 60.0) -> "RuntimeProcess":
        """Wait for the cell to run; then find its processes, emulator, endpoints and keys."""
        if not self._running.wait(timeout_s):
            raise RuntimeError(f"servocell run did not run within {timeout_s} s: {self.output[-3000:]}")
        out = self.output
        m = re.search(r"node endpoints \([^)]*\): (.*)", out)
        if m:
            self.endpoints = dict(e.rsplit(" ", 1) for e in m.group(1).strip().split(", "))
        m = re.search(r"--keys (\S+)\)", out)
        self.keys = m.group(1) if m else None
        self.pids = descendants(self.proc.pid)
        self.emulator = EmulatorControl.of_process(find_emulator(self.pids))
        return self

    def nodes(self) -> list[int]:
        """The runtime's descendants but the emulator (its nodes, their children, its resource tracker)."""
        return [p for p in self.pids if self.emulator is None or p != self.emulator.pid]

    def operator(self, command: str, endpoint: str, cell: str = "sim", timeout_s: float = 30.0):
        """``servocell operator COMMAND --connect ENDPOINT`` as the cell's operator (its keys)."""
        args = [*SERVOCELL, "operator", command, "--cell", cell, "--connect", endpoint]
        if self.keys:
            args += ["--keys", self.keys]
        return subprocess.run(args, capture_output=True, text=True, timeout=timeout_s)

    def close(self) -> None:
        """Kill the runtime (continued first if stopped), then whatever of its processes is left and
        the emulator."""
        for pid in [self.proc.pid, *self.pids]:  # a stopped process is continued: no stopped orphan
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGCONT)
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10.0)
        for pid in self.pids:
            if alive(pid):
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGKILL)
        if self.emulator is not None:
            self.emulator.close()
        self._reader.join(5.0)
