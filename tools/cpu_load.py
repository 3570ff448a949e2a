"""A stand-in for a slower machine: take a share of every core at SCHED_FIFO, in short bursts.

A load at normal priority takes nothing from real-time threads, and PX4 SITL as root runs its threads at
SCHED_FIFO up to 99; this one takes ``SHARE`` of each core from every thread below ``--priority`` (99: from
everything but the kernel's own), busy ``SHARE`` of each ``--period``, one process pinned to each core.

    python -m tools.cpu_load 0.35 [--priority 99] [--period 0.01] [--seconds S]
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time


def burn(cpu: int, share: float, priority: int, period: float, until: float) -> None:
    """Run on ``cpu`` busy ``share`` of each ``period`` until monotonic time ``until``."""
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    busy = share * period
    while time.monotonic() < until:
        start = time.perf_counter()
        while time.perf_counter() - start < busy:
            pass
        time.sleep(period - busy)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.cpu_load", description=__doc__.split("\n\n")[0])
    parser.add_argument("share", type=float, help="of each core, in (0, 0.9]")
    parser.add_argument("--priority", type=int, default=99, help="SCHED_FIFO priority, 1..99 (default 99)")
    parser.add_argument("--period", type=float, default=0.01, help="s, one burst and its pause (default 0.01)")
    parser.add_argument("--seconds", type=float, default=float("inf"), help="then stop (default: until Ctrl-C)")
    args = parser.parse_args(argv)
    if not 0.0 < args.share <= 0.9 or not 1 <= args.priority <= 99 or not 0.001 <= args.period <= 1.0:
        parser.error("share must be in (0, 0.9], priority in 1..99, period in [0.001, 1] s")
    until = time.monotonic() + args.seconds
    children = []
    for cpu in sorted(os.sched_getaffinity(0)):
        pid = os.fork()
        if pid == 0:
            try:
                burn(cpu, args.share, args.priority, args.period, until)
            except PermissionError:
                os._exit(3)
            except KeyboardInterrupt:
                pass
            os._exit(0)
        children.append(pid)
    try:
        codes = [os.waitpid(pid, 0)[1] for pid in children]
    except KeyboardInterrupt:
        for pid in children:
            os.kill(pid, signal.SIGTERM)
        return 0
    if any(os.waitstatus_to_exitcode(code) == 3 for code in codes):
        print("cpu_load: SCHED_FIFO not permitted (it takes root or CAP_SYS_NICE)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
