"""The lab's stand-in for a slower machine (``python -m tools.cpu_load``): it takes its share of each core at
SCHED_FIFO for as long as asked, and refuses what it cannot do with one line."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time

import pytest

from tools.px4_sitl import REPO, realtime_permitted

pytestmark = pytest.mark.xdist_group("realtime_load")    # not beside tests/test_sched_guard.py's spinners


def run(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cpu_load", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("args", [("0",), ("0.95",), ("0.3", "--priority", "0"), ("0.3", "--period", "5")])
def test_out_of_range_arguments_are_refused_with_one_line(args):
    done = run(*args)
    assert done.returncode == 2 and "share must be in (0, 0.9]" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.skipif(not realtime_permitted(1), reason="SCHED_FIFO is not permitted here")
def test_it_burns_its_share_of_every_core_for_the_seconds_asked():
    share, seconds = 0.3, 1.0
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.monotonic()
    done = run(str(share), "--priority", "1", "--seconds", str(seconds))
    wall = time.monotonic() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert done.returncode == 0, done.stderr
    cores = len(os.sched_getaffinity(0))
    burnt = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)   # its children's time too
    assert burnt >= 0.8 * share * seconds * cores        # each core's bursts, less the pauses' oversleep
    assert burnt <= (share + 0.15) * wall * cores + 0.5  # no more than its share (+ the interpreter's start)
