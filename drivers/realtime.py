"""Scheduling priority for the loops that stream to an arm (the URArm client, the cell's arm node).

On a shared 2-core machine the arm's command stream competes with rendering, tracking and the law;
a late cycle is a late stop. ur-rtde asks for real-time priority for its own threads when it may; we
ask the kernel for a higher CFS weight (``nice -10`` by default: about ten times the CPU share of a
default process under contention) for the whole process, before any thread is started (Linux threads
inherit it). Without the permission (CAP_SYS_NICE, or root) nothing changes and the caller reports
it. SCHED_FIFO is not used: a Python process with Zenoh's runtime threads at real-time priority
could starve the machine.
"""

from __future__ import annotations

import os

DEFAULT_NICE = -10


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
