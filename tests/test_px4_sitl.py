"""End to end against real PX4 SITL (SIH): the companion flies fresh PX4 instances over MAVLink.

Every flight boots its own PX4 through ``tools/px4_sitl.start_px4`` (own instance, always stopped)
and records SIH's ground truth beside the companion's log. PX4 runs in real time, so the module's
flights fly concurrently (``tools/px4_flight.fly_many``) in one module-scoped fixture, and each test
asserts on one result. Without a PX4 build every test skips with ``px4_sitl.missing_reason()``.

Bounds, from physics and the goals (docs/results.md, "The goals" and "Real PX4"), never from a run:
- touch-down at <= 0.5 m/s by truth (the goal), on the ground and disarmed at the end;
- the MSMC: estimate-vs-reference RMS <= 0.5 x PX4's own position control on the circle and the
  figure 8 (the goal; measured 0.21-0.23). In the 8 s hover of take-off/hover/land the error
  of both flyers is EKF2's wander (correlated over ~1.3 s), so one flight of each decides little:
  measured ratios 0.31, 0.54, 0.61 and 1.03 (docs/results.md): there the goal's 0.5 holds within the
  scatter of two single flights, 0.5 (1 + 3/sqrt(N)) with N = T / 1.3 s independent values (as for the
  rates below: 1.11 for the 8 s hover); on the step of paper_stabilize (the transfer, which the thrust
  and tilt limits bound the same for both flyers) the MSMC must not be worse than PX4's own (ratio <= 1);
- roll/pitch rate RMS (by estimate and by truth) <= PX4's own position control's (the goal),
  within the scatter of two single flights: the rate activity that differs between flyers follows
  EKF2's velocity error, correlated over ~1.3 s (docs/derivation.md) and different in every flight,
  so an RMS over a window of T s rests on N = T / 1.3 s independent values and the ratio of two
  flights is allowed 3 sigma, 1 + 3/sqrt(N) (rate_tolerance). A limit cycle is 5-10 x;
- no spectral line: the roll + pitch rate PSD nowhere above 0.5 Hz more than 10 x the power law
  fitted through its neighbouring bins (flight_metrics.rate_spectrum; a closed loop's red response
  gives 1-4, tests/test_flight_metrics.py);
- truth and estimate share one clock: on the moving missions, the clock shift (in PX4's seconds) that best
  matches them is within CLOCK_MATCH_S (both are stamped on receipt on one machine; a misalignment would be
  hundreds of ms), and after the arming alignment they stay within GPS_GRADE_M (the README's
  20-40 cm of a GPS-grade EKF, with room for its drift over a minute of flight);
- faults: the exit codes and PX4 reactions docs/companion.md gives (override: exit 1 with the override
  as the reason, no setpoint after PX4 shows Position; companion killed: PX4's offboard-loss failsafe,
  the build's own (2025-03: Position, 2026-05: Return; tools/px4_sitl.TRAITS), no earlier than
  COM_OF_LOSS_T after the last setpoint, a log that pymavlink and log2csv read; Ctrl-C: a
  controlled landing, exit 1, disarmed on the ground).

Every test runs on each PX4 build (the ``px4_build`` fixture of tests/conftest.py: ``-b 2025-03`` and
``-b 2026-05``); a build whose archive is missing skips with one line. The flights fly at PX4's speed factor
SPEED (``px4-sitl -s``, the companion with ``--speed``), all but one per build: the companion killed
mid-flight flies in real time. Timing figures are in PX4's seconds (tools/flight_metrics, "Speed factor");
the wall-clock ones of the fault tests are divided by the flight's speed.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent


from px4_results import (  # noqa: E402
    TOUCHDOWN_MAX,
    Result,
    assert_completed_disarmed_on_the_ground,
    assert_flew_the_mission,
    assert_on_the_ground,
    rate_tolerance,
)

from companion.mavlink.px4 import Mode, split_custom_mode  # noqa: E402
from tools import px4_sitl  # noqa: E402
from tools.flight_metrics import LINE_MAX as PEAK_MAX  # noqa: E402
from tools.flight_metrics import (  # noqa: E402
    arm_offset,
    estimate_lag,
    ground_level,
    interpolate,
    read_tlog,
)
from tools.px4_flight import POSCTL_MAIN_MODE, FlightSpec, fly_many  # noqa: E402

pytestmark = pytest.mark.skipif(px4_sitl.px4_sitl_script() is None, reason=px4_sitl.missing_reason())

MISSIONS = ("paper_stabilize", "paper_takeoff_hover_land", "circle", "figure8")
TRACKING_RATIO = 0.5         # MSMC estimate-vs-reference RMS / PX4's own position control's
STEP_RATIO = 1.0             # the same on paper_stabilize's step (module docstring)
MOVING = ("circle", "figure8")
GPS_GRADE_M = 1.0            # m, truth vs estimate RMS in flight
CLOCK_MATCH_S = 0.15         # s, about four truth samples
COM_OF_LOSS_T = 1.0          # s, PX4's offboard-loss timeout (px4-offboard-facts section 2)
ACTION_DELAY = 3.0           # s into the mission phase
SPEED = 2.0                  # PX4's speed factor of the flights (px4-sitl -s); "killed" flies at 1
CONCURRENCY = 3              # at SPEED, PX4 ~17 % and a companion ~5 % of a core each: 0.7 cores per build

# Longest first, so that the waves of concurrent flights end together.
FLIGHTS = {
    "figure8/msmc": FlightSpec("figure8", "msmc"),
    "figure8/px4_position": FlightSpec("figure8", "px4_position"),
    "figure8/geometric": FlightSpec("figure8", "geometric"),
    "circle/msmc": FlightSpec("circle", "msmc"),
    "circle/px4_position": FlightSpec("circle", "px4_position"),
    "circle/cascade": FlightSpec("circle", "cascade"),
    "paper_stabilize/msmc": FlightSpec("paper_stabilize", "msmc"),
    "paper_stabilize/px4_position": FlightSpec("paper_stabilize", "px4_position"),
    "paper_takeoff_hover_land/msmc": FlightSpec("paper_takeoff_hover_land", "msmc"),
    "paper_takeoff_hover_land/px4_position": FlightSpec("paper_takeoff_hover_land", "px4_position"),
    # Faults, flown with the cascade: they test the sequence and PX4's reactions, not a controller.
    "sigint": FlightSpec("circle", "cascade", action="sigint", action_delay=ACTION_DELAY),
    "override": FlightSpec("paper_takeoff_hover_land", "cascade", action="gcs_posctl", action_delay=ACTION_DELAY,
                           tail=3.0),
    "killed": FlightSpec("paper_takeoff_hover_land", "cascade", action="sigkill", action_delay=ACTION_DELAY,
                         tail=COM_OF_LOSS_T + 4.0),
}
MISSION_FLIGHTS = [k for k, s in FLIGHTS.items() if s.action is None]
REAL_TIME = ("killed",)      # the flights at -s 1, one per build
MPC_Z_VEL_MAX_DN = 1.5       # m/s, the fastest descent of any PX4 position-controlled mode


@pytest.fixture(scope="module")
def flights(px4_build, tmp_path_factory):
    """Every flight of the module on one build, flown concurrently on fresh PX4 instances (each always stopped)."""
    root = tmp_path_factory.mktemp(f"px4_flights_{px4_build}")
    specs = [dataclasses.replace(spec, build=px4_build, speed=1.0 if label in REAL_TIME else SPEED)
             for label, spec in FLIGHTS.items()]
    done = fly_many(specs, concurrency=CONCURRENCY, log_root=root)
    return {label: Result(f) for label, f in zip(FLIGHTS, done)}


@pytest.fixture
def px4(px4_build):
    """A fresh PX4 SITL of its own; stopped after the test, also when it fails."""
    instance = px4_sitl.start_px4(build=px4_build)
    try:
        yield instance
    finally:
        instance.stop()


def test_dry_run_against_fresh_px4(px4, tmp_path):
    """The companion finds PX4 on its onboard link, checks it and sends nothing that changes it."""
    done = subprocess.run([sys.executable, "-m", "companion.flight.cli", "--connect", px4.connect, "--dry-run",
                           "--log-dir", str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"connected to system {px4.sysid} component 1, PX4" in done.stdout
    log = read_tlog(next(tmp_path.glob("*.tlog")))
    assert log.sysid == px4.sysid and log.odo_wall.size > 0
    assert log.setpoint_wall.size == 0 and not np.any(log.hb_base_mode & 128)


# -- missions ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("label", MISSION_FLIGHTS)
def test_mission_completes_and_ends_disarmed_on_the_ground(flights, label):
    assert_completed_disarmed_on_the_ground(flights[label])


@pytest.mark.parametrize("label", MISSION_FLIGHTS + ["sigint"])
def test_touchdown_is_soft_by_truth(flights, label):
    r = flights[label]
    speed = r.figures.get("touchdown_speed", math.nan)
    assert speed <= TOUCHDOWN_MAX, f"touch-down at {speed:.2f} m/s by truth\n" + r.describe()


@pytest.mark.parametrize("label", MISSION_FLIGHTS)
def test_truth_and_estimate_are_aligned(flights, label):
    """Truth and estimate on one wall clock and one origin: they agree as a GPS-grade EKF does, and on the
    moving missions no clock shift matches them better than one within CLOCK_MATCH_S."""
    r = flights[label]
    assert r.figures.get("truth_vs_est", math.inf) <= GPS_GRADE_M, r.describe()
    if r.flight.spec.mission in ("circle", "figure8"):
        lag = estimate_lag(r.log, r.flight.truth, r.figures["window"])
        assert abs(lag) <= CLOCK_MATCH_S, f"truth matches the estimate best {lag:+.2f} s off"


@pytest.mark.parametrize("mission", MISSIONS)
def test_msmc_tracks_at_half_px4_position_control(flights, mission):
    """The goal: the MSMC's estimate-vs-reference RMS in the mission phase is at most half of PX4's
    own offboard position control on the same PX4 (on paper_stabilize's step: not above it, see above)."""
    msmc, px4 = flights[f"{mission}/msmc"], flights[f"{mission}/px4_position"]
    assert_flew_the_mission(msmc, px4)
    ours, theirs = msmc.figures.get("est_vs_ref", math.inf), px4.figures["est_vs_ref"]
    if mission in MOVING:
        ratio = TRACKING_RATIO
    elif mission == "paper_stabilize":
        ratio = STEP_RATIO
    else:       # the hover: EKF2's wander, the goal's ratio within the scatter of two single flights
        ratio = TRACKING_RATIO * rate_tolerance(min(msmc.figures.get("window_s", 1e-3), px4.figures["window_s"]))
    assert ours <= ratio * theirs, f"msmc {ours:.3f} m vs PX4 position control {theirs:.3f} m (bound {ratio:.2f}x)"


@pytest.mark.parametrize("source", ["est", "truth"])
@pytest.mark.parametrize("mission", MISSIONS)
def test_msmc_rates_at_most_px4_position_control(flights, mission, source):
    """The goal: no more roll/pitch rate RMS than PX4's own position control (no limit cycle)."""
    assert_flew_the_mission(flights[f"{mission}/msmc"], flights[f"{mission}/px4_position"])
    msmc, px4 = flights[f"{mission}/msmc"].rate_figures(), flights[f"{mission}/px4_position"].rate_figures()
    ours = msmc.get(f"rate_rms_{source}", (math.inf, math.inf))
    theirs = px4[f"rate_rms_{source}"]
    window = min(msmc.get("window_s", 1e-3), px4["window_s"])        # PX4's seconds
    for axis, a, b in zip(("roll", "pitch"), ours, theirs):
        assert a <= rate_tolerance(window) * b, f"{axis} rate RMS by {source}: msmc {a:.3f} vs PX4 {b:.3f} rad/s"


@pytest.mark.parametrize("source", ["est", "truth"])
@pytest.mark.parametrize("label", [f"{m}/msmc" for m in MISSIONS] + [f"{m}/px4_position" for m in MISSIONS])
def test_no_spectral_peak_stands_out(flights, label, source):
    spectrum = flights[label].rate_figures().get(f"spectrum_{source}")
    assert spectrum is not None and spectrum.prominence <= PEAK_MAX, \
        f"roll/pitch rate peak at {spectrum.frequency:.2f} Hz, {spectrum.prominence:.0f} x its background"


# -- faults -----------------------------------------------------------------------------------------
def test_operator_override_to_position_yields_without_fighting(flights):
    r = flights["override"]
    f = r.flight
    assert f.returncode == 1, r.describe()
    assert "vehicle left OFFBOARD (now POSCTL)" in f.stdout, r.describe()
    assert "finished (aborted: override: mode changed to POSCTL)" in f.stdout, r.describe()
    assert f.action_time is not None
    t_pos = r.log.first_heartbeat_in_main_mode(POSCTL_MAIN_MODE, after=f.action_time)
    assert t_pos is not None
    assert not np.any(r.log.setpoint_wall > t_pos), "setpoints after PX4 showed Position"
    # PX4 holds the vehicle in Position until it is stopped: in the air, by truth.
    truth = f.truth
    ground = ground_level(r.log, truth)
    after = truth.time > t_pos
    assert after.any() and np.min(ground - truth.position[after, 2]) > 2.0
    assert f.gcs_heartbeats and all((c >> 16) & 0xFF == POSCTL_MAIN_MODE and b & 128
                                    for t, b, c in f.gcs_heartbeats if t > f.exit_time)


def test_companion_killed_px4_failsafe_takes_over_and_log_reads(flights, px4_build, tmp_path):
    r = flights["killed"]
    f = r.flight
    assert f.returncode == -9, r.describe()
    # The log up to the kill reads with pymavlink and log2csv, with control records of the mission phase.
    assert r.log is not None and r.log.ctl_wall.size > 0
    mission = r.log.phase == 6
    t_mission = r.log.control("t_mission")[mission, 0]
    assert t_mission.size and t_mission.max() - t_mission.min() >= ACTION_DELAY - 1.0
    out = subprocess.run([sys.executable, "-m", "companion.analysis.log2csv", str(f.log_path), "--out",
                          str(tmp_path / "csv")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert len((tmp_path / "csv" / "control.csv").read_text().splitlines()) > 1
    # PX4's offboard-loss failsafe, the build's own (no RC: 2025-03 Position, 2026-05 Return), no earlier
    # than COM_OF_LOSS_T after the last setpoint.
    last_setpoint = float(r.log.setpoint_wall[-1])
    mode = px4_sitl.traits(px4_build).offboard_loss_mode
    t_failsafe = next((t for t, b, c in f.gcs_heartbeats if t > f.action_time and mode.matches(*split_custom_mode(c))),
                      None)
    assert t_failsafe is not None, f"PX4 never showed {mode.label} after the kill\n" + r.describe()
    assert t_failsafe - last_setpoint >= COM_OF_LOSS_T / f.spec.speed       # PX4's rc script scales it
    assert "Failsafe activated" in f.px4_log
    if mode is Mode.RTL:
        assert "RTL: start return" in f.px4_log, r.describe()
    # PX4 flies on: Position with no manual control cannot run its task and descends under control; Return lands
    # at home (here, below the vehicle) under control.
    truth = f.truth
    after = truth.time > f.action_time
    assert np.max(truth.velocity[after, 2]) <= MPC_Z_VEL_MAX_DN, "the vehicle fell after the kill"
    assert f.gcs_heartbeats[-1][1] & 128                        # still armed


def test_ctrl_c_lands_under_control_and_exits_1(flights):
    r = flights["sigint"]
    f = r.flight
    assert f.returncode == 1, r.describe()
    assert "landing under control" in f.stdout and "phase: disarmed" in f.stdout, r.describe()
    assert not r.log.hb_base_mode[-1] & 128
    truth = f.truth
    ground = ground_level(r.log, truth)
    t_disarm = r.log.hb_wall[np.nonzero(r.log.hb_base_mode & 128)[0][-1]]
    after = truth.time >= t_disarm
    assert after.any()
    assert_on_the_ground(ground - truth.position[after, 2], truth.velocity[after])
    # It landed where it was interrupted (horizontally within the GPS-grade error), not at home.
    offset = arm_offset(r.log, truth)
    at_sigint = interpolate(truth.time, truth.position, np.array([f.action_time]))[0] + offset
    landed = truth.position[after][-1] + offset
    assert np.linalg.norm((landed - at_sigint)[:2]) < 1.0
