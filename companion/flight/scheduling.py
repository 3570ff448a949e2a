"""The companion's CPU scheduling (``--realtime``): SCHED_FIFO for the whole process, Linux only."""

from __future__ import annotations

import os

REALTIME_PRIORITIES = (1, 98)       # SCHED_FIFO's range below 99, which the kernel's own watchdogs use


def set_realtime(priority: int) -> str | None:
    """Run this thread, and every thread it starts afterwards, at SCHED_FIFO ``priority``.

    Returns None on success, else why not (no SCHED_FIFO on this system, or no permission: it takes root or
    CAP_SYS_NICE, or an RLIMIT_RTPRIO of at least ``priority``). Call it before the link opens its threads.
    """
    if not hasattr(os, "sched_setscheduler"):
        return "this system has no SCHED_FIFO"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return "not permitted (it takes root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the priority)"
    except OSError as exc:
        return exc.strerror or str(exc)
    return None
