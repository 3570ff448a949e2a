"""The real-PX4 harness flies a spec once more only when PX4 SITL's own simulated sensors stopped in flight
(``tools.px4_flight.simulator_fault``), never for what the companion did."""

from __future__ import annotations

from tools.px4_flight import FlightSpec, Px4Flight, simulator_fault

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
