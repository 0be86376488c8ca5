"""The processes of a running simulated cell seen from outside it, from /proc (no psutil): a process's
children and descendants, whether one is still running, its command line; the UR controller emulator
among them and its control channel (sim.ur_controller). For fault campaigns that signal the cell's
processes (bench/faults.py, tests/test_faults.py, tests/test_recording.py). Linux only."""

from __future__ import annotations

import json
import socket
from pathlib import Path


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
        self._file.write(command.encode() + b"\n")
        self._file.flush()
        line = self._file.readline()
        if not line:
            raise ConnectionError(f"emulator control channel {self.host}:{self.control_port} closed")
        return json.loads(line)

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
