"""The real-PX4 harness: a machine-wide budget of PX4 load (``tools.px4_sitl.LoadSlots``), a spec flown
once more only when PX4 SITL's own simulated sensors stopped in flight (``tools.px4_flight.simulator_fault``)
or the machine kept the companion from the CPU in flight (``tools.sched_guard``) or PX4's own clock stopped
(``px4_stall``), never for what the companion did, and the Zenoh router process of the link-cut flights."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl_mock.runs.fly_mock import free_port
from tools import px4_flight, px4_sitl, sched_guard
from tools.px4_flight import (
    FlightSpec,
    Px4Flight,
    _starvations,
    environment_fault,
    px4_stall,
    setpoints_dropped,
    simulator_fault,
)

BOOT = "INFO  [commander] Ready for takeoff!\nINFO  [mavlink] partner IP: 127.0.0.1\n"
ARMED = "INFO  [commander] Armed by external command\nINFO  [commander] Takeoff detected\n"
BARO = "WARN  [health_and_arming_checks] Preflight Fail: No valid data from Baro 0\n"


def flight(px4_log: str) -> Px4Flight:
    return Px4Flight(FlightSpec("circle"), 1, "", "", None, None, px4_log, 20, 10.0)


def test_a_sensor_dropout_in_flight_is_the_simulators():
    assert simulator_fault(flight(BOOT + ARMED + BARO + "WARN  [failsafe] Failsafe activated\n")) == BARO.strip()


def test_anything_else_is_the_flights_own_outcome():
    assert simulator_fault(flight(BARO + BOOT + ARMED)) is None           # before arming: SITL still booting
    assert simulator_fault(flight(BOOT + BARO)) is None                   # never armed
    assert simulator_fault(flight(BOOT + ARMED + "WARN  [failsafe] Failsafe activated\n"
                                  "INFO  [navigator] RTL: land at destination\n")) is None


def test_a_companion_starved_in_flight_is_the_machines(tmp_path, monkeypatch):
    monkeypatch.setattr(sched_guard, "EVENTS", tmp_path / "events.jsonl")
    waits = [sched_guard.Starvation(t, pid, pid, "python", 0.4, 0.5, 0.01)
             for t, pid in ((99.0, 7), (101.0, 7), (102.0, 8), (106.0, 7))]
    (tmp_path / "events.jsonl").write_text("".join(json.dumps(dataclasses.asdict(w)) + "\n" for w in waits))
    f = flight(BOOT + ARMED)
    f.lines = [(100.0, "phase: streaming\n")]
    f.exit_time = 105.0
    assert _starvations(f, [7]) == [str(waits[1])]          # before streaming, after the exit, other processes: no
    assert _starvations(f, [7, 8]) == [str(waits[1]), str(waits[2])]
    f.action_time = 101.5                                   # the spec's action ends the window
    assert _starvations(f, [8]) == []
    f.starved = _starvations(f, [7])
    assert environment_fault(f) == f"the companion was starved: {waits[1]}"
    assert environment_fault(flight(BOOT + ARMED)) is None
    assert environment_fault(flight(BOOT + ARMED + BARO)).endswith(BARO.strip())


def system_time_log(path, stamps: list[tuple[float, float]]):
    """A companion .tlog holding SYSTEM_TIME (host time [unix s], PX4's time [s]), each received as sent."""
    encoder = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    with open(path, "wb") as out:
        for unix, boot in stamps:
            frame = encoder.system_time_encode(int(unix * 1e6), int(boot * 1e3)).pack(encoder)
            out.write(int(unix * 1e6).to_bytes(8, "big") + frame)
    return path


def test_px4_whose_clock_stops_in_flight_is_the_simulators(tmp_path):
    steady = [(1000.0 + 0.5 * i, 20.0 + 1.0 * i) for i in range(10)]          # -s 2: 1 s of PX4 per 0.5 s
    stalled = steady[:5] + [(u + 0.8, b) for u, b in steady[5:]]                 # PX4 lost 0.8 s after the 5th
    f = flight(BOOT + ARMED)
    f.spec = FlightSpec("circle", speed=2.0)
    f.lines, f.exit_time = [(999.0, "phase: streaming\n")], 1010.0
    f.log_path = system_time_log(tmp_path / "steady.tlog", steady)
    assert px4_stall(f) is None and environment_fault(f) is None
    f.log_path = system_time_log(tmp_path / "stalled.tlog", stalled)
    assert px4_stall(f) == "PX4's clock lost 0.80 s against the host's within 1.30 s (SYSTEM_TIME)"
    assert environment_fault(f).startswith("PX4 stalled: PX4's clock lost 0.80 s")
    f.action_time = 1002.0                                    # after the spec's action: its consequences
    assert px4_stall(f) is None
    f.action_time, f.spec = None, FlightSpec("circle", speed=1.0)    # at -s 1 the steady log is PX4 at twice
    f.log_path = tmp_path / "steady.tlog"
    assert px4_stall(f) is None                               # ahead of the host, not behind it


def control_log(path, stamps: list[float]):
    """A companion .tlog holding a control record (DEBUG_FLOAT_ARRAY) at each wall time [unix s]."""
    encoder = mavlink2.MAVLink(None, srcSystem=191, srcComponent=191)
    with open(path, "wb") as out:
        for t in stamps:
            frame = encoder.debug_float_array_encode(int(t * 1e6), b"ctl", 1, [0.0] * 58).pack(encoder)
            out.write(int(t * 1e6).to_bytes(8, "big") + frame)
    return path


def test_px4_dropping_setpoints_sent_on_time_is_px4s(tmp_path):
    lost = "PX4: failsafe flags: offboard_control_signal_lost, gcs_connection_lost\n"
    f = flight(BOOT + ARMED)
    f.lines = [(100.0, "phase: streaming\n"), (110.0, lost)]
    f.log_path = control_log(tmp_path / "steady.tlog", [100.0 + 0.004 * i for i in range(2600)])   # 250 Hz
    assert setpoints_dropped(f).startswith("PX4 lost the offboard signal while the companion stepped")
    f.log_path = control_log(tmp_path / "gap.tlog", [100.0 + 0.004 * i for i in range(2600) if not
                                                     108.9 < 100.0 + 0.004 * i < 109.1])
    assert setpoints_dropped(f) is None                       # a gap of 0.2 s in the companion's own steps
    f.log_path = control_log(tmp_path / "stopped.tlog", [100.0 + 0.004 * i for i in range(2300)])  # to 109.2 s
    assert setpoints_dropped(f) is None
    f.log_path = tmp_path / "steady.tlog"
    f.lines = f.lines[:1]
    assert setpoints_dropped(f) is None                       # PX4 never said so
    f.lines, f.spec = [(100.0, "phase: streaming\n"), (110.0, lost)], FlightSpec("circle", action="cut_link")
    assert setpoints_dropped(f) is None                       # the spec cut the signal


def test_a_spec_is_flown_again_after_each_environment_fault_up_to_twice(tmp_path, monkeypatch):
    outcomes = iter([["starved"], ["stall"], [], ["starved"], ["starved"], ["starved"]])
    flown = []

    def fly(spec, log_dir, setup=None):
        log_dir.mkdir(parents=True, exist_ok=True)
        f = flight(BOOT + ARMED)
        f.starved = next(outcomes)
        flown.append(log_dir)
        return f

    monkeypatch.setattr(px4_flight, "fly_px4", fly)
    monkeypatch.setattr(px4_flight, "_save", lambda flight, log_dir: None)
    monkeypatch.setattr(px4_flight, "px4_stall", lambda f: None)
    clean = px4_flight.fly_clean(FlightSpec("circle"), tmp_path / "a")
    assert len(flown) == 3 and clean.starved == []
    assert clean.reflown == "flight 1: the companion was starved: starved; flight 2: the companion was starved: stall"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "a_fault", "a_fault2"]
    faulty = px4_flight.fly_clean(FlightSpec("circle"), tmp_path / "b")       # a fault each time: 3 flights
    assert len(flown) == 6 and faulty.starved == ["starved"] and faulty.reflown.count("flight ") == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "a_fault", "a_fault2", "b", "b_fault", "b_fault2"]


def test_px4_instances_wait_for_their_share_of_the_load_budget(tmp_path, monkeypatch):
    monkeypatch.setattr(px4_sitl, "LOCK_DIR", tmp_path)
    monkeypatch.setenv(px4_sitl.LOAD_BUDGET_ENV, "3")
    at_two = px4_sitl.LoadSlots(2.0)                 # a PX4 at -s 2
    released = []

    def release_later():
        time.sleep(0.5)
        released.append(time.monotonic())
        at_two.release()

    threading.Thread(target=release_later).start()
    one = px4_sitl.LoadSlots(1.0)                     # fits beside it at once
    assert not released
    other = px4_sitl.LoadSlots(1.5)                   # 2 units: waits for the first to stop
    assert released and time.monotonic() >= released[0]
    assert (one.units, other.units) == (1, 2)
    one.release()
    other.release()
    whole = px4_sitl.LoadSlots(9.0)
    assert whole.units == 3                           # never more than the budget
    whole.release()
    with pytest.raises(RuntimeError, match="no 3 of 3 PX4 load units came free"):
        held = px4_sitl.LoadSlots(1.0)
        try:
            px4_sitl.LoadSlots(3.0, timeout=0.3)
        finally:
            held.release()


def test_the_router_process_routes_at_its_priority_and_a_kill_cuts_its_links():
    from companion.zenoh.session import Bus
    locator = f"tcp/127.0.0.1:{free_port()}"
    router = px4_sitl.start_zenoh_router(locator)
    try:
        if px4_sitl.realtime_permitted():
            assert os.sched_getscheduler(router.pid) == os.SCHED_FIFO
        got = threading.Event()
        with Bus("client", locator) as listener, Bus("client", locator) as talker:
            listener.subscribe("harness/probe", lambda payload: got.set())
            send = talker.publisher("harness/probe")
            deadline = time.monotonic() + 10.0
            while not got.is_set() and time.monotonic() < deadline:
                send(b"x")
                got.wait(0.1)
        assert got.is_set(), "a sample did not pass the router"
    finally:
        router.kill()
        router.wait(10.0)
    assert router.returncode is not None


def test_the_router_refuses_a_bad_locator_in_one_line():
    done = subprocess.run([sys.executable, "-m", "tools.zenoh_router", "tcp/127.0.0.1:x"], capture_output=True,
                          text=True, cwd=px4_sitl.REPO, timeout=60)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
