"""The harness's scheduling guard (tools/sched_guard.py) on processes of the test's own: a thread spinning at
SCHED_FIFO is moved to SCHED_OTHER after SPIN_S, and one kept from its CPU by a higher-priority spinner is
recorded as starved. Both need real-time scheduling (root, as the real-PX4 tests run)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time

import pytest

from tools import sched_guard
from tools.px4_sitl import realtime_permitted

pytestmark = [pytest.mark.skipif(not realtime_permitted(50), reason="SCHED_FIFO is not permitted here"),
              pytest.mark.xdist_group("realtime_load")]      # one at a time with tests/test_cpu_load.py

SPINNER = """
import os, sys, threading, time
os.sched_setaffinity(0, {int(sys.argv[1])})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[2])))
def spin(until):
    while time.monotonic() < until:
        pass
threading.Thread(target=spin, args=(time.monotonic() + float(sys.argv[3]),)).start()
"""

WAITER = """
import os, sys, time
os.sched_setaffinity(0, {int(sys.argv[1])})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[2])))
print("ready", flush=True)
end = time.monotonic() + float(sys.argv[3])
while time.monotonic() < end:
    time.sleep(0.001)
"""


def start(code: str, *args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], stdout=subprocess.PIPE, text=True)


def sample_for(guard: sched_guard.SchedGuard, px4: list[int], flight: list[int], seconds: float) -> list:
    found, last = [], time.monotonic()
    end = last + seconds
    while time.monotonic() < end:
        time.sleep(sched_guard.PERIOD_S)
        now = time.monotonic()
        found += guard.check(px4, flight, now - last)
        last = now
    return found


def policy(pid: int) -> dict[str, int]:
    return {name: pol for name, _, pol, _ in sched_guard.thread_times(pid).values()}


def test_a_thread_spinning_at_sched_fifo_is_moved_to_sched_other_after_spin_s():
    cpu = max(os.sched_getaffinity(0))
    proc = start(SPINNER, cpu, 20, 3 * sched_guard.SPIN_S)
    try:
        guard = sched_guard.SchedGuard()
        found = sample_for(guard, [proc.pid], [], 2 * sched_guard.SPIN_S)
        demotions = [e for e in found if isinstance(e, sched_guard.Demotion)]
        assert len(demotions) == 1, found
        event = demotions[0]
        assert event.pid == proc.pid and event.priority == 20 and event.share >= sched_guard.SPIN_SHARE
        threads = sched_guard.thread_times(proc.pid)
        assert threads[event.tid][2] == os.SCHED_OTHER
        assert any(pol == os.SCHED_FIFO for tid, (_, _, pol, _) in threads.items() if tid != event.tid)
    finally:
        proc.kill()
        proc.wait()


def test_a_short_burst_and_a_sleeping_thread_are_left_alone():
    cpu = max(os.sched_getaffinity(0))
    burst = start(SPINNER, cpu, 20, 0.5 * sched_guard.SPIN_S)            # shorter than SPIN_S
    waiter = start(WAITER, cpu, 10, 2.0)
    try:
        assert waiter.stdout.readline() == "ready\n"
        guard = sched_guard.SchedGuard()
        found = sample_for(guard, [burst.pid, waiter.pid], [], 1.5 * sched_guard.SPIN_S)
        assert not [e for e in found if isinstance(e, sched_guard.Demotion)], found
    finally:
        for proc in (burst, waiter):
            proc.kill()
            proc.wait()


def test_a_process_kept_from_its_cpu_by_a_higher_priority_spinner_is_starved():
    cpu = max(os.sched_getaffinity(0))
    waiter = start(WAITER, cpu, 96, 6.0)                              # above PX4's threads and most else
    try:
        assert waiter.stdout.readline() == "ready\n"
        guard = sched_guard.SchedGuard()
        quiet = sample_for(guard, [], [waiter.pid], 1.0)
        assert quiet == []
        spinner = start(SPINNER, cpu, 97, 1.0)                        # takes the waiter's only CPU for 1 s
        found = sample_for(guard, [], [waiter.pid], 2.0)
        spinner.wait(5.0)
        starved = [e for e in found if isinstance(e, sched_guard.Starvation)]
        assert starved and all(e.pid == waiter.pid for e in starved), found
        assert sum(e.waited for e in starved) >= 0.6                  # of the spinner's 1 s, some sampled late
        assert all(e.ran < 0.5 * e.window for e in starved)
    finally:
        waiter.kill()
        waiter.wait()


def test_the_records_read_back_by_kind_process_and_time(tmp_path, monkeypatch):
    monkeypatch.setattr(sched_guard, "EVENTS", tmp_path / "events.jsonl")
    records = [sched_guard.Demotion(100.0, 7, 8, "zenoh", 50, 0.9), sched_guard.Starvation(101.0, 9, 9, "python",
                                                                                           0.4, 0.5, 0.01),
               sched_guard.Demotion(102.0, 11, 12, "zenoh", 50, 0.9)]
    (tmp_path / "events.jsonl").write_text("".join(json.dumps(dataclasses.asdict(r)) + "\n" for r in records)
                                           + "{torn\n")
    assert sched_guard.events() == [records[0], records[2]]
    assert sched_guard.events(pid=11) == [records[2]]
    assert sched_guard.events(since=101.0) == [records[2]]
    assert sched_guard.events(kind=sched_guard.Starvation, until=101.0) == [records[1]]
    assert "moved to SCHED_OTHER" in str(records[0]) and "waited 0.40 s" in str(records[1])


def test_the_guard_process_leaves_once_its_parent_has_gone_and_no_px4_runs(tmp_path):
    if sched_guard.processes()[0]:
        pytest.skip("a PX4 runs on this machine: the guard would stay for it")
    env = dict(os.environ, TMPDIR=str(tmp_path))
    parent = subprocess.Popen([sys.executable, "-c", "pass"])
    parent.wait()
    done = subprocess.run([sys.executable, "-m", "tools.sched_guard", "--parent", str(parent.pid)],
                          cwd=sched_guard.REPO, env=env, timeout=30, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
