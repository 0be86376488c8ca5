"""One byte in a memory-mapped file shared between processes of the simulated cell (sim.laser's
LaserBeamLink, sim/devices/cell_camera.py's CameraFaultLink)."""

from __future__ import annotations

import contextlib
import mmap
import os
import tempfile


class ByteLink:
    """``ByteLink(prefix=...)`` creates the file (a temporary one, or at ``path`` with ``create=True``;
    its owner removes it on ``close()``), ``ByteLink(path)`` attaches to an existing one (a ValueError
    saying ``missing``, ``{path}`` replaced, when there is none). ``value`` reads and writes the byte."""

    def __init__(self, path: str | None = None, create: bool = False, *, prefix: str = "servocell-link-",
                 missing: str = "no such link {path}") -> None:
        self._owner = path is None or create
        if self._owner:
            if path is None:
                fd, path = tempfile.mkstemp(prefix=prefix)
            else:
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
            os.write(fd, b"\0")
        else:
            try:
                fd = os.open(path, os.O_RDWR)
            except FileNotFoundError:
                raise ValueError(f"{type(self).__name__}: " + missing.format(path=repr(path))) from None
        try:
            self._map = mmap.mmap(fd, 1)
        finally:
            os.close(fd)
        self.path = path

    @property
    def value(self) -> int:
        return self._map[0]

    @value.setter
    def value(self, v: int) -> None:
        self._map[0] = v

    def close(self) -> None:
        if self._map is None:
            return
        with contextlib.suppress(Exception):
            self._map.close()
        self._map = None
        if self._owner:
            with contextlib.suppress(OSError):
                os.remove(self.path)
