"""Scheduling priority for the cell's processes: the loops that stream to an arm (the URArm client,
the cell's arm node) first, then the pipeline (camera, tracker, servo core, laser nodes).

On a shared 2-core machine the arm's command stream competes with rendering, tracking and the law;
a late cycle is a late stop; and the pipeline competes with whatever else runs on the host: a late
frame is a stale twist. ur-rtde asks for real-time priority for its own threads when it may; we
ask the kernel for a higher CFS weight (``nice -10`` by default: about ten times the CPU share of a
default process under contention; the pipeline ``nice -5``, three times) for the whole process, before any thread is started (Linux threads
inherit it). Without the permission (CAP_SYS_NICE, or root) nothing changes and the caller reports
it.

SCHED_FIFO is given to one thread only, never to a process: the arm node's fixed-rate loop
(:func:`realtime_thread`, from the loop's own thread, after Zenoh's threads are running). That thread
sleeps to each deadline and works about 0.1 ms of each 2 ms period, so at real-time priority it
wakes on time instead of waiting for the CFS slice of whatever runs on its core (with nice -10 alone,
2 % of the 500 Hz cycles woke more than 1 ms late on the loaded 2-core machine). A whole process at
real-time priority (Zenoh's runtime threads, OpenCV's) could starve the machine; threads the loop
thread might start do not inherit the policy (SCHED_RESET_ON_FORK), and the kernel's real-time
throttling (``sched_rt_runtime_us``, 95 % by default) bounds a thread gone wrong.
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


ARM_LOOP_FIFO_PRIORITY = 10  # SCHED_FIFO priority of the arm node's loop thread (1..99; ur-rtde's own threads: higher)


def realtime_thread(priority: int = ARM_LOOP_FIFO_PRIORITY) -> str:
    """SCHED_FIFO at ``priority`` for the calling thread only (on Linux the policy is per thread);
    returns what it got ("SCHED_FIFO 10 (loop thread)", or "normal (...)" and why not)."""
    if not hasattr(os, "sched_setscheduler"):
        return "normal (SCHED_FIFO not available here)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except PermissionError:
        return "normal (no permission for SCHED_FIFO: CAP_SYS_NICE or an RLIMIT_RTPRIO)"
    except OSError as exc:
        return f"normal (SCHED_FIFO refused: {exc})"
    return f"SCHED_FIFO {priority} (loop thread)"


def normal_thread() -> None:
    """The calling thread back to SCHED_OTHER (its nice value unchanged); nothing if that fails."""
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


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
