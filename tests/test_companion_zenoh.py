"""End to end over PX4 2026-05's Zenoh bridge: the companion (the router) and sitl_mock (its client) as
subprocesses in lockstep, through ``fly_mock.fly(connect="zenoh")``.

The torque level (MSMC torque + thrust to PX4's allocator, 250 Hz) flies each mission the MAVLink e2e tests
fly, on the paper's vehicle with the paper's gains and disturbance and a 20 % model error, as
tests/test_companion_e2e.py does. Bounds:
- after the climb, in the mission and in the descent (without the crawl): RMS_BOUND, the suite's 5 cm goal;
- in the take-off: TAKEOFF_MAX, the quasi-static offset the 20 % mass error alone leaves under the position
  manifolds (no adaptation, no robust term): the force s1 + k2 s2 = (1 + k1 k2) e balances 0.2 m g;
- touch-down: the downward speed in the crawl at most PX4's own crawl speed (MPC_LAND_CRWL, 0.3 m/s), the
  vehicle back at its start height within 0.1 m (as over MAVLink);
- m_hat within LANDING_BOUND (3 %) from the descent's start to the landing's end (test_landing_estimates.py).
The rates level flies one mission with the same bound. Failsafes and bad input end with the exit codes
docs/companion.md gives, one line and no traceback.
"""

from __future__ import annotations

import re
import signal
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh")

from mavlink_helpers import kill_and_watch, tlog_records  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from test_companion_e2e import PAPER, PARAMETER_ERROR, RMS_BOUND, _during_mission  # noqa: E402
from test_landing_estimates import LANDING_BOUND, landing_change  # noqa: E402

from companion.config import CONFIG_DIR, read_toml  # noqa: E402
from companion.flight.settings import CompanionConfig  # noqa: E402
from sitl_mock.runs.fly_mock import COMPANION, PACKAGES, companion_config, fly, free_port  # noqa: E402

MISSIONS = ("paper_takeoff_hover_land", "circle", "figure8")     # those tests/test_companion_e2e.py flies
CLIMB = {"paper_takeoff_hover_land": 6.0, "circle": 5.0, "figure8": 5.0}   # s: the take-off segment
_GAINS = read_toml(CONFIG_DIR / "controller.toml")["msmc"]
MASS_ERROR = 0.2                                    # PARAMETER_ERROR: m_hat(0) 0.8 kg of 1 kg
TAKEOFF_MAX = MASS_ERROR * 9.81 / (1.0 + _GAINS["k1"] * _GAINS["k2"])   # m, 0.36 m
CRAWL_SPEED_MAX = 0.3                               # m/s, PX4's MPC_LAND_CRWL
FLYING = ("takeoff", "mission", "landing")
FAILSAFE = ["--lockstep", "--lockstep-grace", "0.01"]    # the mock runs on alone once the companion is gone


def _pos_mode(proc, ports, main: int, sub: int = 0):
    """The operator on the mock's GCS link (MAVLink) sets PX4 mode (main, sub)."""
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ports['mock_gcs']}", source_system=255,
                                     source_component=190, dialect="common")
    gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=10) is not None
    gcs.mav.command_long_send(1, 1, 176, 0, 1, main, sub, 0, 0, 0, 0)
    gcs.close()


def _kill_companion(proc, ports):
    kill_and_watch(proc, ports["mock_log"], "MODE Return", 20.0)


def _flights(tmp: Path) -> dict:
    paper_gains = str(companion_config(tmp / "paper.toml", PARAMETER_ERROR, flight_gains=False))
    shipped = str(companion_config(tmp / "shipped.toml"))
    paper = ["--lockstep", "--disturbance", "paper", *PAPER]
    jobs = {f"torque-{m}": (m, paper, ["--config", paper_gains], None) for m in MISSIONS}
    jobs["rates-circle"] = ("circle", paper, ["--config", paper_gains, "--control", "rates"], None)
    jobs["mock-killed"] = ("paper_takeoff_hover_land", ["--lockstep"], ["--config", shipped],
                           _during_mission(lambda proc, ports: ports["mock"].kill()))
    jobs["companion-killed"] = ("paper_takeoff_hover_land", FAILSAFE, ["--config", shipped],
                                _during_mission(_kill_companion))
    jobs["sigint"] = ("circle", paper, ["--config", paper_gains],
                      _during_mission(lambda proc, ports: proc.send_signal(signal.SIGINT)))
    jobs["position"] = ("paper_takeoff_hover_land", ["--lockstep"], ["--config", shipped],
                        _during_mission(lambda proc, ports: _pos_mode(proc, ports, 3)))
    jobs["hold"] = ("paper_takeoff_hover_land", ["--lockstep"], ["--config", shipped],
                    _during_mission(lambda proc, ports: _pos_mode(proc, ports, 4, 3)))

    def one(name):
        mission, mock, comp, during = jobs[name]
        return fly(mission, mock, comp, log_dir=tmp / name, connect="zenoh", during=during, timeout=120)
    with ThreadPoolExecutor(3) as pool:
        return dict(zip(jobs, pool.map(one, jobs)))


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    return _flights(tmp_path_factory.mktemp("zenoh_flights"))


def _completed(flight):
    assert flight.returncode == 0, flight.stdout[-3000:] + flight.stderr[-3000:]
    assert "Traceback" not in flight.stderr
    return flight.load_control()


@pytest.mark.parametrize("mission", MISSIONS)
def test_torque_level_flies_the_mission(flights, mission):
    flight = flights[f"torque-{mission}"]
    c = _completed(flight)
    assert "actuators:" in flight.stdout and "SIH_*" in flight.stdout     # PX4's parameters over MAVLink
    rms, mx = flight.error_after(CLIMB[mission])
    assert rms < RMS_BOUND, (rms, mx)
    for phase in ("mission", "landing"):
        rms, mx = flight.error_after(0.0, phases=(phase,))
        assert rms < RMS_BOUND, (phase, rms, mx)
    _, mx = flight.error_after(0.0, phases=("takeoff",))
    assert mx < TAKEOFF_MAX, mx
    # Soft touch-down: the crawl no faster than PX4's, and the vehicle back at its start height.
    fl = CompanionConfig().flight
    start = np.flatnonzero(np.isfinite(c["t_mission"]))[0]
    crawl = (c["phase_name"] == "landing") & (c["pos_d_z"] > c["pos_d_z"][start] - fl.land_crawl_height)
    assert crawl.any()
    assert np.max(c["vel_z"][crawl]) < CRAWL_SPEED_MAX, np.max(c["vel_z"][crawl])
    assert abs(c["pos_z"][-1] - c["pos_z"][start]) < 0.1
    # The control record of the torque level: the torque the MSMC commanded, the thrust sent.
    flying = np.isin(c["phase_name"], FLYING)
    for axis in "xyz":
        assert np.all(np.isfinite(c[f"tau_d_{axis}"][flying])), axis
    thrust = c["thrust"][np.isfinite(c["thrust"])]
    assert thrust.size and np.all((thrust >= 0.0) & (thrust <= 1.0))
    assert np.all(np.isfinite(c["thrust"][flying]))
    m0, m1, change = landing_change(c["phase"], c["m_hat"])
    assert abs(change) < LANDING_BOUND, (m0, m1)


def test_rates_level_over_zenoh(flights):
    flight = flights["rates-circle"]
    _completed(flight)
    rms, mx = flight.error_after(CLIMB["circle"])
    assert rms < RMS_BOUND, (rms, mx)


def test_mock_killed_companion_stops_on_stale_telemetry(flights):
    flight = flights["mock-killed"]
    assert flight.returncode == 1, flight.stdout[-3000:] + flight.stderr[-3000:]
    assert "no fresh telemetry" in flight.stdout and "Traceback" not in flight.stderr + flight.stdout
    assert len(flight.stderr.strip().splitlines()) <= 1
    c = flight.load_control()                                # the log reads
    assert np.any(c["phase_name"] == "mission")


def test_companion_killed_mock_returns(flights):
    """PX4 2026-05 without RC: offboard lost -> Return (COM_OBL_RC_ACT does not apply without RC)."""
    flight = flights["companion-killed"]
    assert flight.returncode == -signal.SIGKILL
    out = flight.mock_output
    assert "Failsafe activated" in out and "MODE Return" in out, out[-3000:]
    assert "DISARMED" not in out.split("Failsafe activated")[1]
    assert any(m.get_type() == "DEBUG_FLOAT_ARRAY" for _, _, m in tlog_records(flight.log_path))


def test_sigint_lands_under_control_and_exits_1(flights):
    flight = flights["sigint"]
    assert flight.returncode == 1, flight.stdout[-3000:] + flight.stderr[-3000:]
    assert "landing under control" in flight.stdout and "phase: disarmed" in flight.stdout
    c = flight.load_control()
    assert abs(c["pos_z"][-1] - c["pos_z"][0]) < 0.1


@pytest.mark.parametrize("name, mode", [("position", "POSCTL"), ("hold", "AUTO_LOITER|HOLD|LOITER")])
def test_operator_mode_change_yields(flights, name, mode):
    flight = flights[name]
    assert flight.returncode == 1, flight.stdout[-3000:] + flight.stderr[-3000:]
    assert re.search(rf"vehicle left OFFBOARD \(now ({mode})\)", flight.stdout), flight.stdout[-2000:]
    records = tlog_records(flight.log_path)
    modes = [(i, m.custom_mode >> 16 & 0xFF) for i, (_, ours, m) in enumerate(records)
             if not ours and m.get_type() == "HEARTBEAT"]
    offboard = next(i for i, main in modes if main == 6)                        # PX4 main mode OFFBOARD
    left = next(i for i, main in modes if i > offboard and main != 6)          # the operator's mode
    assert any(ours and m.get_type() == "DEBUG_FLOAT_ARRAY" for _, ours, m in records[:left])
    # From the operator's mode on: no control record (one per setpoint sent) and no mode command of ours.
    assert not any(ours and (m.get_type() == "DEBUG_FLOAT_ARRAY" or m.get_type() == "COMMAND_LONG"
                             and m.command == 176) for _, ours, m in records[left:])


# -- bad input -------------------------------------------------------------------------------------------
def _companion(*args, timeout=60):
    return subprocess.run([*COMPANION, "--mission", "circle", "--yes", *args], cwd=PACKAGES, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("args, words", [
    (["--connect", "udpin:127.0.0.1:0", "--control", "torque"], "--control torque needs PX4's Zenoh bridge"),
    (["--connect", "zenoh:tcp/127.0.0.1:99999"], "not a Zenoh locator"),
    (["--connect", "zenoh:nonsense"], "not a Zenoh locator"),
])
def test_bad_input_exit_2_one_line(tmp_path, args, words):
    p = _companion(*args, "--log-dir", str(tmp_path))
    assert p.returncode == 2, p.stdout + p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and words in p.stderr, p.stderr


def test_no_router_peer_times_out_on_the_heartbeat(tmp_path, companion_toml):
    config = companion_toml(replace=(("heartbeat_timeout = 10.0", "heartbeat_timeout = 1.0"),))
    p = _companion("--connect", f"zenoh:tcp/127.0.0.1:{free_port()}", "--config", str(config),
                   "--log-dir", str(tmp_path))
    assert p.returncode == 1, p.stdout + p.stderr
    assert "no PX4 heartbeat" in p.stdout and "Traceback" not in p.stdout + p.stderr
