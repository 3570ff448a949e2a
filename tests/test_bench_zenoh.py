"""tools.bench_zenoh: the in-process figures' shape, the clock fit and the step analysis on made-up samples."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("zenoh")

from companion.zenoh import px4_msgs as msgs  # noqa: E402
from tools import bench_zenoh  # noqa: E402

HOT_PATH_KEYS = ("send_torque_thrust_no_subscriber_us", "receive_vehicle_angular_velocity_us",
                 "receive_vehicle_attitude_us", "receive_vehicle_odometry_us", "encode_torque_thrust_us",
                 "send_torque_thrust_us")


def test_in_process_figures_have_their_shape(tmp_path, capsys):
    out = tmp_path / "figures.json"
    assert bench_zenoh.main(["--number", "3", "--repeat", "2", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    hot = figures["in_process"]
    for key in HOT_PATH_KEYS:
        median, low, high = hot[key]
        assert 0.0 < low <= median <= high
    assert hot["send_errors"] == 0
    assert hot["translated_messages"] >= 2 * 3 + 1     # an ODOMETRY per angular velocity sample, and the first
    assert "px4" not in figures and "mock" not in figures
    assert "receive_vehicle_angular_velocity_us" in capsys.readouterr().out


def test_bad_option_is_one_line(capsys):
    with pytest.raises(SystemExit) as exit_:
        bench_zenoh.main(["--steps", "1"])
    assert exit_.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_clock_fit_recovers_skew_and_offset():
    """PX4's clock 5000 ppm slow, 3 s behind, transport >= 0.2 ms: the fit's skew and the ages follow."""
    rng = np.random.default_rng(1)
    px4 = np.arange(0.0, 20.0, 0.004)
    transport = 0.2e-3 + rng.exponential(0.3e-3, px4.size)
    arrival = px4 / (1.0 - 5e-3) + 3.0 + transport
    fit = bench_zenoh.ClockFit(arrival, arrival - px4)
    assert fit.skew_ppm == pytest.approx(5e3 / (1.0 - 5e-3), rel=0.02)
    age = arrival - px4 - fit(arrival)
    assert age.min() == pytest.approx(0.0, abs=1e-12)
    assert np.median(age) == pytest.approx(np.median(transport) - transport.min(), abs=0.1e-3)


class _Bus:
    def subscribe(self, key, handler):
        pass


class _Link:
    bus = _Bus()


def _motors(arrival: float, sign: float, marker: int):
    payload = msgs.ACTUATOR_MOTORS.encode(timestamp=marker + 4000, timestamp_sample=marker, control=tuple(
        [0.2 + 0.05 * sign * w for w in bench_zenoh.ROLL_PATTERN] + [math.nan] * 8))
    return ("actuator_motors", payload, arrival)


def test_actuator_latency_finds_the_first_sample_of_the_new_sign():
    probe = bench_zenoh.Probe(_Link(), (msgs.ACTUATOR_MOTORS, msgs.VEHICLE_TORQUE_SETPOINT))
    steps = [{"sign": 1.0, "marker": 1000, "t_put": 0.0}, {"sign": -1.0, "marker": 2000, "t_put": 1.0},
             {"sign": 1.0, "marker": 3000, "t_put": 2.0}]
    probe.items = [_motors(0.001, 1.0, 1000), _motors(1.0005, 1.0, 1500), _motors(1.002, -1.0, 2000),
                   _motors(2.003, 1.0, 3000),
                   ("vehicle_torque_setpoint", msgs.VEHICLE_TORQUE_SETPOINT.encode(
                       timestamp=2000 + 4000, timestamp_sample=2000, xyz=(-0.05, 0.0, 0.0)), 1.0015)]
    result = bench_zenoh.actuator_latency(probe, steps)
    probe.close()
    assert result["steps"] == 2 and result["missed"] == 0
    lat = result["put_to_actuator_arrival_ms"]
    assert lat["n"] == 2 and lat["p50"] == pytest.approx(2.5) and lat["max"] == pytest.approx(3.0)
    assert result["first_reflecting_sample_is_from_the_step_setpoint"] == 2
    assert result["px4_receipt_to_actuator_motors_ms"]["max"] == pytest.approx(0.0)
    assert result["put_to_torque_echo_arrival_ms"]["p50"] == pytest.approx(1.5)
