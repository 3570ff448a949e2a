"""End to end: sitl_mock and the companion as subprocesses over UDP loopback, in lockstep.

Bounds: 5 cm RMS position error (the goal) after the climb / after 5 s, derived for the
paper's ideal vehicle: the tracking tests fly ``--vehicle paper`` (PAPER). Faults must end with the
exit code docs/companion.md gives and the vehicle in the mode the companion (or the operator) chose;
those fly the default vehicle, PX4's SIH quad as measured. Times are simulation times from the logs,
never wall-clock thresholds.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import socket
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
from companion.analysis.log2csv import convert  # noqa: E402
from sitl_mock.runs.fly_mock import fly  # noqa: E402

os.environ.setdefault("MAVLINK20", "1")
from mavlink_helpers import kill_and_watch, tlog_records  # noqa: E402
from pymavlink import mavutil  # noqa: E402

RMS_BOUND = 0.05
PAPER = ["--vehicle", "paper"]
PARAMETER_ERROR = "mass_initial = 0.8\ninertia_initial = [0.02, 0.02, 0.024]\n"


def _wait_for(proc, pattern: str, lines: list, timeout_lines: int = 100000) -> bool:
    for _ in range(timeout_lines):
        line = proc.stdout.readline()
        if not line:
            return False
        lines.append(line)
        if re.search(pattern, line):
            return True
    return False


def _tlog_messages(path):
    return [m for _, _, m in tlog_records(path)]


def _summary_rms(stdout: str) -> dict:
    return {m.group(1): (float(m.group(2)), float(m.group(3))) for m in
            re.finditer(r"^\[.*?\]\s+(takeoff|mission|landing)\s+\d+\s+([\d.]+)\s+([\d.]+)$", stdout, re.M)}


def test_paper_mission_with_parameter_error(tmp_path, companion_toml):
    flight = fly("paper_takeoff_hover_land", ["--lockstep", "--disturbance", "paper", *PAPER],
                 ["--config", str(companion_toml(PARAMETER_ERROR))], log_dir=tmp_path / "logs")
    assert flight.returncode == 0, flight.stdout + flight.stderr
    c = flight.load_control()
    rms, mx = flight.error_after(6.0)            # the climb lasts 6 s
    assert rms < RMS_BOUND, (rms, mx)
    for event in ("connected", "streaming", "offboard", "armed", "takeoff", "mission", "landing", "landed",
                  "disarmed"):
        assert f"phase: {event}" in flight.stdout
    # Ends on the ground and disarmed: last control rows at the take-off height, last heartbeat disarmed.
    msgs = _tlog_messages(flight.log_path)
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    assert not hb[-1].base_mode & 128
    assert abs(c["pos_z"][-1] - c["pos_z"][0]) < 0.1
    # One control row per setpoint sent, and the summary matches the CSV.
    sent = [m for m in msgs if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert len(sent) == len(c["time"])
    assert all(m.type_mask == 128 and m.target_system == 1 and m.target_component == 1 for m in sent)
    n = int(re.search(r"setpoints sent: (\d+)", flight.stdout).group(1))
    assert n == len(sent)
    printed = _summary_rms(flight.stdout)
    for phase in ("takeoff", "mission", "landing"):
        e = c["err_norm"][c["phase_name"] == phase]
        assert printed[phase][0] == pytest.approx(np.sqrt(np.mean(e * e)), abs=1e-4)
    # log2csv's control.csv holds the same columns as the fast reader the tests use.
    convert(flight.log_path, tmp_path / "csv")
    rows = list(csv.DictReader((tmp_path / "csv" / "control.csv").open()))
    assert list(rows[0]) == list(c) and len(rows) == len(c["time"])
    for key in c:
        column = [r[key] for r in rows]
        if key == "phase_name":
            assert column == c[key].tolist()
        else:
            np.testing.assert_array_equal([float(v) if v != "" else np.nan for v in column], c[key], err_msg=key)
        assert printed[phase][1] == pytest.approx(np.max(e), abs=1e-4)
    # The summary's m_hat is the flight's estimate of the 1 kg vehicle (started at 0.8): what the adaptation
    # made of the ground carrying the weight in the last of the landing (about 0.7 kg) is undone at touch-down.
    assert abs(float(re.search(r"m_hat final ([\d.]+) kg", flight.stdout).group(1)) - 1.0) < 0.1
    # Thrust in the log is what was sent.
    assert np.allclose([m.thrust for m in sent], c["thrust"], atol=1e-6)


@pytest.mark.parametrize("mission", ["circle", "figure8"])
def test_trajectories_track_within_5cm(tmp_path, companion_toml, mission):
    flight = fly(mission, ["--lockstep", *PAPER], ["--config", str(companion_toml(PARAMETER_ERROR))],
                 log_dir=tmp_path / "logs")
    assert flight.returncode == 0, flight.stdout + flight.stderr
    flight.load_control()
    rms, mx = flight.error_after(5.0)
    assert rms < RMS_BOUND, (rms, mx)


def test_thrust_scale_25_percent_off(tmp_path, companion_toml):
    """T_max configured 25 N against the true 20 N; also streams the live JSON signals meanwhile."""
    live = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    live.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    live.bind(("127.0.0.1", 0))
    live.setblocking(False)
    config = str(companion_toml(replace=(("thrust_max = 20.0 ", "thrust_max = 25.0 "),)))
    flight = fly("paper_takeoff_hover_land", ["--lockstep", *PAPER],
                 ["--config", config, "--live-udp", f"127.0.0.1:{live.getsockname()[1]}"], log_dir=tmp_path / "logs")
    assert flight.returncode == 0, flight.stdout + flight.stderr
    datagrams = []
    while True:
        try:
            datagrams.append(json.loads(live.recv(65536)))
        except BlockingIOError:
            break
    live.close()
    assert len(datagrams) > 500
    stamps = [d["timestamp"] for d in datagrams]
    assert stamps == sorted(stamps)
    assert {"mission", "landing"} <= {d["phase"] for d in datagrams}
    assert all(set(d["pos"]) == {"x", "y", "z"} for d in datagrams if "pos" in d)
    c = flight.load_control()
    rms, mx = flight.error_after(6.0)
    assert rms < RMS_BOUND, (rms, mx)
    # The mass estimate absorbs the scale: hover needs 0.49 normalised, i.e. m_hat ~ 25/20 kg.
    hover = (c["phase_name"] == "mission")
    assert np.nanmean(c["m_hat"][hover]) > 1.1


def test_packet_loss_and_latency(tmp_path, companion_toml):
    paper = str(companion_toml())
    nominal = fly("paper_takeoff_hover_land", ["--lockstep", "--seed", "3", *PAPER], ["--config", paper],
                  log_dir=tmp_path / "n")
    nominal.load_control()
    # A lost frame or setpoint leaves the mock waiting for its grace; 30 ms is 30 times the companion's
    # step, so a busy machine does not make it advance without the setpoint of a frame that arrived.
    lossy = fly("paper_takeoff_hover_land", ["--lockstep", "--lockstep-grace", "0.03", "--seed", "3", "--loss", "0.1",
                                                  "--latency", "0.01", *PAPER],
                ["--latency-compensation", "0.02", "--config", paper], log_dir=tmp_path / "l", connect="udpout")
    assert lossy.returncode == 0, lossy.stdout + lossy.stderr
    lossy.load_control()
    rms_nominal, _ = nominal.error_after(6.0)
    rms_lossy, _ = lossy.error_after(6.0)
    assert rms_lossy < 2.0 * rms_nominal + 0.005, (rms_nominal, rms_lossy)


@pytest.mark.parametrize("rate, latency", [(50, 0.02), (100, 0.01)])
def test_circle_survives_link_latency(tmp_path, companion_toml, rate, latency):
    """The state predictor carries each sample over the round trip (2 x one-way latency)."""
    flight = fly("circle", ["--lockstep", "--lockstep-period", str(1.0 / rate), "--latency", str(latency), *PAPER],
                 ["--rate", str(rate), "--latency-compensation", str(2 * latency), "--config", str(companion_toml())],
                 log_dir=tmp_path / "logs", connect="udpout")
    assert flight.returncode == 0, flight.stdout + flight.stderr
    flight.load_control()
    rms, mx = flight.error_after(5.0)
    assert rms < RMS_BOUND, (rms, mx)


def _during_mission(action):
    def during(proc, ports):
        lines = []
        assert _wait_for(proc, r"phase: mission", lines), "".join(lines)
        action(proc, ports)
    return during


def test_baseline_controller_flies_over_mavlink(tmp_path):
    """--controller cascade: the PX4-style baseline through the same program, exact model."""
    flight = fly("paper_takeoff_hover_land", ["--lockstep", *PAPER], ["--controller", "cascade"],
                 log_dir=tmp_path / "logs")
    assert flight.returncode == 0, flight.stdout + flight.stderr
    flight.load_control()
    rms, _ = flight.error_after(6.0)
    assert rms < 0.10


def test_companion_killed_mid_flight_mock_falls_back(tmp_path):
    def kill(proc, ports):
        kill_and_watch(proc, ports["mock_log"], "Position")
    flight = fly("paper_takeoff_hover_land", ["--lockstep", "--lockstep-grace", "0.01"], [],
                 log_dir=tmp_path / "logs", during=_during_mission(kill))
    assert flight.returncode == -signal.SIGKILL
    assert "Failsafe activated" in flight.mock_output and "MODE Position" in flight.mock_output, flight.mock_output
    assert "DISARMED" not in flight.mock_output.split("Failsafe activated")[1]
    msgs = _tlog_messages(flight.log_path)               # what the killed process flushed still parses
    assert any(m.get_type() == "DEBUG_FLOAT_ARRAY" for m in msgs)


def test_telemetry_blackout_stops_control_and_commands_hold(tmp_path):
    flight = fly("paper_takeoff_hover_land", ["--lockstep", "--lockstep-grace", "0.01", "--blackout", "12:3"], [],
                 log_dir=tmp_path / "logs")
    assert flight.returncode == 1, flight.stdout + flight.stderr
    assert "no fresh telemetry" in flight.stdout and "commanding PX4 HOLD" in flight.stdout
    msgs = _tlog_messages(flight.log_path)
    mode_cmds = [i for i, m in enumerate(msgs) if m.get_type() == "COMMAND_LONG" and m.command == 176
                 and int(m.param2) == 4 and int(m.param3) == 3]
    assert mode_cmds
    assert not any(m.get_type() == "SET_ATTITUDE_TARGET" for m in msgs[mode_cmds[0]:])
    assert "Hold" in flight.mock_output


def test_mode_change_by_second_client_yields(tmp_path):
    def switch(proc, ports):
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ports['mock_gcs']}", source_system=255,
                                         source_component=190, dialect="common")
        gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        assert hb is not None
        gcs.mav.command_long_send(1, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0)       # POSCTL
        gcs.close()
    flight = fly("paper_takeoff_hover_land", ["--lockstep"], [], log_dir=tmp_path / "logs",
                 during=_during_mission(switch))
    assert flight.returncode == 1, flight.stdout + flight.stderr
    assert "vehicle left OFFBOARD (now POSCTL)" in flight.stdout
    msgs = _tlog_messages(flight.log_path)
    first_pos = next(i for i, m in enumerate(msgs) if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                     and (m.custom_mode >> 16) & 0xFF == 3)
    assert not any(m.get_type() == "SET_ATTITUDE_TARGET" for m in msgs[first_pos:])
    assert not any(m.get_type() == "COMMAND_LONG" and m.command == 176 for m in msgs[first_pos:])


def test_hostile_datagrams_do_not_disturb_the_flight(tmp_path, companion_toml):
    """Random, truncated and corrupted datagrams at the companion's port during the mission."""
    rng = np.random.default_rng(5)
    valid = mavutil.mavlink.MAVLink(None, 1, 1).heartbeat_encode(2, 12, 129, 393216, 4, 3).pack(
        mavutil.mavlink.MAVLink(None, 1, 1))

    def blast(proc, ports):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for k in range(3000):
            kind = k % 3
            if kind == 0:
                data = rng.integers(0, 256, int(rng.integers(1, 600)), dtype=np.uint8).tobytes()
            elif kind == 1:
                data = valid[: int(rng.integers(1, len(valid)))]
            else:
                bad = bytearray(valid)
                bad[int(rng.integers(1, len(bad)))] ^= 0xFF
                data = bytes(bad)
            sock.sendto(data, ("127.0.0.1", ports["onboard"]))
        sock.close()
    flight = fly("paper_takeoff_hover_land", ["--lockstep", *PAPER], ["--config", str(companion_toml())],
                 log_dir=tmp_path / "logs", during=_during_mission(blast))
    assert flight.returncode == 0, flight.stdout + flight.stderr
    assert "Traceback" not in flight.stderr
    flight.load_control()
    rms, _ = flight.error_after(6.0)
    assert rms < RMS_BOUND
    undecodable = int(re.search(r"undecodable packets (\d+)", flight.stdout).group(1))
    assert undecodable > 0


def test_sigint_lands_under_control_and_exits_1(tmp_path):
    """The final height check reads the estimate: the paper vehicle's is the truth."""
    flight = fly("circle", ["--lockstep", *PAPER], [], log_dir=tmp_path / "logs",
                 during=_during_mission(lambda proc, ports: proc.send_signal(signal.SIGINT)))
    assert flight.returncode == 1, flight.stdout + flight.stderr
    assert "landing under control" in flight.stdout and "phase: disarmed" in flight.stdout
    c = flight.load_control()
    assert abs(c["pos_z"][-1] - c["pos_z"][0]) < 0.1


def test_bad_config_exit_2_one_line(tmp_path, companion_toml):
    bad = companion_toml(replace=(("max = [30.0, 30.0, 2.0]", "max = [30.0, 30.0, -1.0]"),))
    flight = fly("paper_takeoff_hover_land", ["--lockstep"], ["--config", str(bad)], log_dir=tmp_path / "logs",
                 timeout=60)
    assert flight.returncode == 2
    assert len(flight.stderr.strip().splitlines()) == 1 and "geofence.min/max" in flight.stderr


def test_px4_position_flyer_hands_the_reference_to_px4(tmp_path):
    """--controller px4_position: in flight only SET_POSITION_TARGET_LOCAL_NED (the reference, 50 Hz), body
    rates only before arming and for the thrust cut; the same sequence ends disarmed."""
    flight = fly("paper_takeoff_hover_land", ["--lockstep", "--lockstep-period", "0.02", *PAPER],
                 ["--controller", "px4_position", "--rate", "50"], log_dir=tmp_path / "logs")
    assert flight.returncode == 0, flight.stdout + flight.stderr
    msgs = _tlog_messages(flight.log_path)
    targets = [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert targets and all(m.type_mask == 0 and m.coordinate_frame == 1 and m.target_system == 1 for m in targets)
    t = np.array([m.time_boot_ms for m in targets]) * 1e-3
    assert np.median(np.diff(t)) == pytest.approx(0.02, abs=0.002)
    c = flight.load_control()
    flying = np.isin(c["phase_name"], ("takeoff", "mission", "landing"))
    assert flying.sum() == len(targets)                     # one control record per target sent
    first, last = (next(i for i, m in enumerate(msgs) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"),
                   max(i for i, m in enumerate(msgs) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"))
    assert not any(m.get_type() == "SET_ATTITUDE_TARGET" for m in msgs[first:last])
    rms, _ = flight.error_after(6.0, phases=("mission",))
    assert rms < 0.1                  # the mock's position control holds the hover on a perfect estimate
