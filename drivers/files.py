"""Files that cannot be half-written: a file is replaced whole or not at all.

The new content goes to a temporary file in the same directory (the same file system, so the rename
is atomic), which is flushed and fsync'd, renamed over the target, and the directory fsync'd (so the
rename itself survives a power cut). A kill at any moment leaves either the old file or the new one,
never a prefix; at worst a hidden ``.NAME.*.tmp`` file is left next to it. The target keeps its
permission bits when it exists; a new file gets 0644.

    write_atomic(path, text_or_bytes)          # the whole content at once
    with replacing(path) as tmp: writer(tmp)   # a library writing by name (cv2.FileStorage)

Lowest layer of the package (no servocell import): drivers, calibration and cell all use it.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path
from typing import Iterator

NEW_FILE_MODE = 0o644


@contextlib.contextmanager
def replacing(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path next to ``path`` (same suffix, so writers that choose the format by the
    extension still do) to write the new content to; on a normal exit it is fsync'd and renamed over
    ``path``; on an exception it is removed and ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp" + path.suffix)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        _commit(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_atomic(path: str | os.PathLike, data: str | bytes, encoding: str = "utf-8") -> Path:
    """Replace ``path`` with ``data`` (text is encoded with ``encoding``) atomically; returns the path."""
    path = Path(path)
    raw = data.encode(encoding) if isinstance(data, str) else bytes(data)
    with replacing(path) as tmp:
        tmp.write_bytes(raw)
    return path


def _commit(tmp: Path, path: Path) -> None:
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
    except FileNotFoundError:
        mode = NEW_FILE_MODE
    os.chmod(tmp, mode)
    with open(tmp, "rb+") as f:  # the writer may have closed it without a flush to the disk
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# --- private run directories --------------------------------------------------------------------
# A process's own temporary directory (mode 0700) whose name carries its pid: a run killed before
# it could remove it leaves it behind, and the next run with the same prefix removes it.


def run_directory(prefix: str, root: str | None = None) -> Path:
    """A new private directory ``<root or tmp>/<prefix><pid>-XXXX`` (0700), after removing the ones of
    dead processes with the same prefix (:func:`remove_stale_run_directories`)."""
    remove_stale_run_directories(prefix, root)
    return Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-", dir=root))


def remove_stale_run_directories(prefix: str, root: str | None = None) -> list[str]:
    """Remove ``<prefix><pid>-*`` directories whose process is gone; returns them."""
    import shutil

    removed = []
    for p in Path(root or tempfile.gettempdir()).glob(f"{prefix}*"):
        try:
            pid = int(p.name[len(prefix):].split("-", 1)[0])
        except ValueError:
            continue
        if pid == os.getpid() or _pid_alive(pid) or not p.is_dir():
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(str(p))
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
