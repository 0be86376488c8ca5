"""Scheduling priority for the cell's processes: the loops that stream to an arm (the URArm client,
the cell's arm node) first, then the pipeline (camera, tracker, servo core, laser nodes).

On a shared 2-core machine the arm's command stream competes with rendering, tracking and the law;
a late cycle is a late stop; and the pipeline competes with whatever else runs on the host: a late
frame is a stale twist. ur-rtde asks for real-time priority for its own threads when it may; we
ask the kernel for a higher CFS weight (``nice -10`` by default: about ten times the CPU share of a
default process under contention; the pipeline ``nice -5``, three times) for the whole process, before any thread is started (Linux threads
inherit it). Without the permission (CAP_SYS_NICE, or root) nothing changes and the caller reports
it. SCHED_FIFO is not used: a Python process with Zenoh's runtime threads at real-time priority
could starve the machine.
"""

from __future__ import annotations

import os

ARM_NICE = -10  # the URArm client process and the arm node
PIPELINE_NICE = -5  # camera, tracker, servo and laser nodes
DEFAULT_NICE = ARM_NICE


def raise_priority(nice: int = DEFAULT_NICE) -> str:
    """Lower this process's nice value to ``nice``; returns what it got ("nice -10", or "normal (...)")."""
    try:
        current = os.getpriority(os.PRIO_PROCESS, 0)
    except (AttributeError, OSError):
        return "normal (priorities not available here)"
    if current <= nice:
        return f"nice {current}"
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except PermissionError:
        return f"normal (nice {current}: no permission to raise the priority)"
    except OSError as exc:
        return f"normal (nice {current}: {exc})"
    return f"nice {os.getpriority(os.PRIO_PROCESS, 0)}"


BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_blas() -> None:
    """One BLAS thread for this process and its children, unless the user chose otherwise; takes
    effect only where numpy is not loaded yet (call it first). The cell's compute is small matrices
    on a loop's thread: a BLAS pool per process spins on the cores the other nodes need (the latency
    bench's capture -> arm p50: 51 ms with the pools, 15 ms without), and its threads sum in another
    order, so a replay in one process no longer reproduced the twists of the cell's processes
    (up to 7e-4 apart, exact on one thread)."""
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")
