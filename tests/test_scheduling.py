"""``--realtime``: the companion's process at SCHED_FIFO, or one warning line and normal priority."""

from __future__ import annotations

import os
import threading

import pytest

from companion.flight import scheduling
from companion.flight.scheduling import set_realtime
from sitl_mock.runs.fly_mock import fly
from tools.px4_sitl import realtime_permitted

PRIORITY = 7


def test_refusals_are_reasons_not_exceptions(monkeypatch):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(scheduling.os, "sched_setscheduler", refuse)
    assert "not permitted" in set_realtime(PRIORITY)
    monkeypatch.delattr(scheduling.os, "sched_setscheduler")
    assert set_realtime(PRIORITY) == "this system has no SCHED_FIFO"


@pytest.mark.skipif(not realtime_permitted(PRIORITY), reason="SCHED_FIFO needs root or CAP_SYS_NICE here")
def test_the_calling_thread_and_the_threads_it_starts_run_at_the_priority():
    seen = {}

    def child():
        seen["child"] = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority

    def moved():
        seen["result"] = set_realtime(PRIORITY)
        seen["self"] = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
        started = threading.Thread(target=child)
        started.start()
        started.join()

    thread = threading.Thread(target=moved)
    thread.start()
    thread.join()
    assert seen["result"] is None
    assert seen["self"] == seen["child"] == (os.SCHED_FIFO, PRIORITY)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER          # the caller's thread only, not the test's


def test_a_flight_at_realtime_priority_runs_every_thread_there_or_says_why_not():
    policies = {}

    def during(proc, ports):
        import time
        time.sleep(1.0)
        for tid in os.listdir(f"/proc/{proc.pid}/task"):
            try:
                policies[int(tid)] = os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority
            except OSError:                       # a thread that has just ended
                pass

    flight = fly("paper_takeoff_hover_land", companion_args=["--realtime", str(PRIORITY)], during=during)
    assert flight.returncode == 0, flight.stdout[-2000:] + flight.stderr
    assert policies
    if realtime_permitted(PRIORITY):
        assert f"scheduling: SCHED_FIFO priority {PRIORITY}" in flight.stdout
        assert set(policies.values()) == {(os.SCHED_FIFO, PRIORITY)}, policies
    else:
        assert f"scheduling: --realtime {PRIORITY} refused" in flight.stdout
        assert {policy for policy, _ in policies.values()} == {os.SCHED_OTHER}
