"""End to end against real PX4 2026-05 through its Zenoh bridge: the MSMC's whole law at the torque level.

Every flight boots its own PX4 2026-05 with the bridge on (``tools/px4_sitl.ZenohSetup``: ZENOH_ENABLE, its own
locator, vehicle_angular_velocity added) and records SIH's truth. The torque flights send the MSMC's tau_d
through PX4's allocator (offboard_control_mode thrust_and_torque) and fly in real time: PX4 applies the last
torque until the next one comes, so a companion held up by a loaded machine tilts the vehicle, and at -s 2
each held-up wall millisecond counts twice (flown at -s 2 beside other flights, 2 of 8 tilted past 60 deg in
the landing at one moment of load). The comparison with the rate path, by two flights of each, is in
docs/results.md ("The torque level on real PX4").

The four missions fly at the torque level, take-off/hover/land with the mocap-grade estimate (its GPS-grade
flight is in the bench); a rates flight over Zenoh, a cut link and a killed companion beside them.

Bounds, from physics and the goals, never from a run:
- every mission completes, touch-down <= 0.5 m/s by truth, disarmed on the ground;
- PX4's own vehicle_control_mode (logged as ``ctl_mode``) during the mission: offboard, allocation on and its
  rate controller off at the torque level; the rate controller on at the rate level;
- no spectral line in the roll/pitch rates (as on the rate path);
- with the mocap-grade estimate (docs/mocap.md), truth vs reference in the hover within the goal's 5 cm,
  allowed the scatter of a single flight (1 + 3/sqrt(N), N = T / 1.3 s independent values of EKF2's wander:
  tests/px4_results.rate_tolerance);
- xi_hat after the circle (tangent yaw: roll, pitch and yaw rates excited) finite, inside its projection box
  and within a factor of 2 of SIH's inertia diag(0.025, 0.025, 0.030) kg m^2 through the exact map;
- faults: the link cut (the setup's own router closed) makes the companion stop on stale telemetry (exit 1)
  and PX4 take its offboard-loss failsafe (Return on 2026-05 without RC, no earlier than COM_OF_LOSS_T); a
  killed companion the same, and its log reads. Until the failsafe PX4 holds the last torque: the vehicle
  never reaches the ground, and RECOVERY_S into the failsafe it descends no faster than MPC_Z_VEL_MAX_DN.
  Both fly with COM_OF_LOSS_T = 0.5 s, the longest the companion advises for the torque level: a held hover
  torque tilts the vehicle by tau t^2 / (2 J), 0.05 N m (the hover's torque scatter) over PX4's default 1 s is
  1 rad on J = 0.025 kg m^2 (a vehicle flipped from 4.7 m hit the ground 2 s after a cut), over 0.5 s
  0.25 rad. (At 0.3 s a loaded machine's gaps in PX4's Zenoh reception refused OFFBOARD before take-off.)
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
from px4_results import (
    TOUCHDOWN_MAX,
    Result,
    assert_completed_disarmed_on_the_ground,
    assert_flew_the_mission,
    rate_tolerance,
)
from pymavlink import mavutil

from companion.mavlink.px4 import Mode, split_custom_mode
from companion.zenoh.link import CONTROL_MODE_FLAGS
from tools import px4_sitl
from tools.flight_metrics import LINE_MAX as PEAK_MAX
from tools.flight_metrics import flight_figures, ground_level
from tools.px4_flight import FlightSpec, fly_many

BUILD = px4_sitl.ZENOH_BUILD
pytestmark = [pytest.mark.skipif(px4_sitl.px4_sitl_script() is None, reason=px4_sitl.missing_reason()),
              pytest.mark.skipif(px4_sitl.build_missing(BUILD) is not None,
                                 reason=px4_sitl.build_missing(BUILD) or "")]

MISSIONS = ("figure8", "circle", "paper_stabilize")       # paper_takeoff_hover_land: with the mocap estimate
SPEED = 2.0                  # PX4's speed factor of the rates flight
CONCURRENCY = 2              # at most, beside the other real-PX4 modules (all within tools.px4_sitl.LoadSlots)
ACTION_DELAY = 3.0           # s into the mission phase
COM_OF_LOSS_T = px4_sitl.TORQUE_OFFBOARD_LOSS_S    # s, PX4's offboard-loss timeout in the fault flights
MOCAP_HOVER_MAX = 0.05       # m, truth vs reference in the hover with the mocap-grade estimate (the goal)
MPC_Z_VEL_MAX_DN = 1.5       # m/s, the fastest descent of a PX4 position-controlled mode
RECOVERY_S = 3.0             # s for PX4's position control to catch a vehicle left tilted by a held torque
SIH_INERTIA = np.array([0.025, 0.025, 0.030])     # kg m^2, sihsim_quadx
FAULT_TAIL = COM_OF_LOSS_T + RECOVERY_S + 3.0     # s PX4 runs on after a fault: its 1 Hz heartbeat, a margin

FLIGHTS = {
    **{f"{m}/torque": FlightSpec(m, setup="zenoh", name=f"{m}_torque") for m in MISSIONS},
    "hover/torque_mocap": FlightSpec("paper_takeoff_hover_land", setup="zenoh_mocap", name="hover_torque_mocap"),
    "circle/zenoh_rates": FlightSpec("circle", setup="zenoh", companion_args=("--control", "rates"),
                                     name="circle_zenoh_rates"),
    "link_cut": FlightSpec("paper_takeoff_hover_land", setup="zenoh_router", action="cut_link",
                           action_delay=ACTION_DELAY, tail=FAULT_TAIL, gcs=True, name="link_cut"),
    "killed": FlightSpec("paper_takeoff_hover_land", setup="zenoh_short_loss", action="sigkill",
                         action_delay=ACTION_DELAY, tail=FAULT_TAIL, name="killed"),
}
TORQUE = [f"{m}/torque" for m in MISSIONS] + ["hover/torque_mocap"]
COMPLETED = TORQUE + ["circle/zenoh_rates"]
FAST = ("circle/zenoh_rates",)   # at SPEED; the torque level flies in real time (module docstring)


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    root = tmp_path_factory.mktemp("px4_zenoh_flights")
    specs = [dataclasses.replace(spec, build=BUILD, speed=SPEED if label in FAST else 1.0)
             for label, spec in FLIGHTS.items()]
    done = fly_many(specs, concurrency=CONCURRENCY, log_root=root)
    return {label: Result(f) for label, f in zip(FLIGHTS, done)}


def control_modes(result: Result, window: tuple[float, float]) -> list[dict]:
    """PX4's vehicle_control_mode flags as logged (``ctl_mode``), each change inside the wall-clock window."""
    log = mavutil.mavlink_connection(str(result.flight.log_path), dialect="common", robust_parsing=True)
    out = []
    while (msg := log.recv_match(type="NAMED_VALUE_INT")) is not None:
        if msg.name == "ctl_mode" and window[0] <= msg._timestamp <= window[1]:
            out.append({name: bool(msg.value >> i & 1) for i, name in enumerate(CONTROL_MODE_FLAGS)})
    return out


def last_control_mode_before(result: Result, t: float) -> dict | None:
    modes = control_modes(result, (0.0, t))
    return modes[-1] if modes else None


@pytest.mark.parametrize("label", COMPLETED)
def test_mission_completes_softly_and_disarmed_on_the_ground(flights, label):
    r = flights[label]
    assert_completed_disarmed_on_the_ground(r)
    speed = r.figures.get("touchdown_speed", math.nan)
    assert speed <= TOUCHDOWN_MAX, f"touch-down at {speed:.2f} m/s by truth\n" + r.describe()


@pytest.mark.parametrize("label, rates_on", [(label, False) for label in TORQUE] + [("circle/zenoh_rates", True)])
def test_px4_runs_the_level_it_was_given(flights, label, rates_on):
    """PX4's own vehicle_control_mode through the mission: offboard with allocation; its rate controller off at
    the torque level, on at the rate level."""
    r = flights[label]
    assert_flew_the_mission(r)
    window = r.log.phase_window("mission")
    in_mission = last_control_mode_before(r, window[0])
    assert in_mission is not None, "no vehicle_control_mode in the log"
    changes = [in_mission] + control_modes(r, window)
    for mode in changes:
        assert mode["flag_control_offboard_enabled"] and mode["flag_control_allocation_enabled"], mode
        assert mode["flag_control_rates_enabled"] is rates_on, mode
        assert not mode["flag_control_attitude_enabled"], mode


@pytest.mark.parametrize("source", ["est", "truth"])
@pytest.mark.parametrize("label", TORQUE)
def test_no_spectral_line_at_the_torque_level(flights, label, source):
    r = flights[label]
    assert_flew_the_mission(r)
    spectrum = r.rate_figures().get(f"spectrum_{source}")
    assert spectrum is not None and spectrum.prominence <= PEAK_MAX, \
        f"roll/pitch rate peak at {spectrum.frequency:.2f} Hz, {spectrum.prominence:.0f} x its background"


def test_mocap_hover_by_truth(flights):
    """The hover with the mocap-grade estimate: truth vs reference within the goal's 5 cm, allowed the scatter
    of a single flight (1 + 3/sqrt(N) over the 8 s hover; the rate path's single flights hold 4.7-7.7 cm
    there, docs/mocap.md)."""
    r = flights["hover/torque_mocap"]
    assert_flew_the_mission(r)
    hover = flight_figures(r.log, r.flight.truth, "paper_takeoff_hover_land", phases=("mission",))
    bound = rate_tolerance(hover["window_s"]) * MOCAP_HOVER_MAX
    assert hover["truth_vs_ref"] <= bound, f"{hover['truth_vs_ref'] * 100:.1f} cm (bound {bound * 100:.1f})"


def test_inertia_estimate_after_the_circle(flights):
    r = flights["circle/torque"]
    assert_flew_the_mission(r)
    xi_hat = r.log.control("xi_hat")
    final = xi_hat[np.all(np.isfinite(xi_hat), axis=1)][-1]
    ratio = final / SIH_INERTIA
    assert np.all((ratio > 0.5) & (ratio < 2.0)), f"xi_hat {final} against SIH {SIH_INERTIA}"


def failsafe_after(result: Result, t_from: float):
    """Wall time PX4's GCS heartbeat first shows its offboard-loss mode (Return on 2026-05) after ``t_from``."""
    mode = px4_sitl.traits(BUILD).offboard_loss_mode
    return next((t for t, b, c in result.flight.gcs_heartbeats
                 if t > t_from and mode.matches(*split_custom_mode(c))), None), mode


def test_link_cut_stops_the_companion_and_px4_fails_safe(flights):
    r = flights["link_cut"]
    f = r.flight
    assert f.returncode == 1, r.describe()
    assert "no fresh telemetry" in f.stdout and "Traceback" not in f.stderr, r.describe()
    t_failsafe, mode = failsafe_after(r, f.action_time)
    assert t_failsafe is not None, f"PX4 never showed {mode.label} after the link cut\n" + r.describe()
    assert t_failsafe - float(r.log.ctl_wall[-1]) >= COM_OF_LOSS_T / f.spec.speed
    assert_px4_recovers(r, t_failsafe)


def test_killed_companion_px4_fails_safe_and_log_reads(flights, tmp_path):
    r = flights["killed"]
    f = r.flight
    assert f.returncode == -9, r.describe()
    assert r.log is not None and r.log.ctl_wall.size > 0
    out = subprocess.run([sys.executable, "-m", "companion.analysis.log2csv", str(f.log_path), "--out",
                          str(tmp_path / "csv")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "Failsafe activated" in f.px4_log
    if px4_sitl.traits(BUILD).offboard_loss_mode is Mode.RTL:
        assert "RTL: start return" in f.px4_log, r.describe()
    t_failsafe, mode = failsafe_after(r, f.action_time)
    assert t_failsafe is not None, f"PX4 never showed {mode.label} after the kill\n" + r.describe()
    assert_px4_recovers(r, t_failsafe)


def assert_px4_recovers(r: Result, t_failsafe: float) -> None:
    """Until the failsafe PX4's allocator holds the last torque and thrust (COM_OF_LOSS_T): the vehicle may
    tilt and sink, but it never reaches the ground, and under PX4's failsafe it descends no faster than
    PX4's position control does."""
    truth = r.flight.truth
    ground = ground_level(r.log, truth)
    caught = t_failsafe + RECOVERY_S / r.flight.spec.speed
    held = (truth.time > r.flight.action_time) & (truth.time <= caught)
    assert np.min(ground - truth.position[held, 2]) > 0.5, "the vehicle hit the ground before PX4 took over"
    settled = truth.time > caught
    assert settled.any(), f"SIH's truth ends before {RECOVERY_S} s into the failsafe"
    assert np.max(truth.velocity[settled, 2]) <= MPC_Z_VEL_MAX_DN, "the vehicle fell under PX4's failsafe"
