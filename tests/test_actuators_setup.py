"""The torque level's actuator map from PX4's parameters (companion.flight.actuators), against the mock."""

from __future__ import annotations

import dataclasses
import socket
import threading

import numpy as np
import pytest

from companion.control.actuator_map import SIH_QUADX, actuator_map_from_parameters
from companion.flight.actuators import ActuatorSetupError, configured_parameters, read_actuator_map
from companion.flight.settings import CompanionConfig, Zenoh
from sitl_mock.runs.fly_mock import free_port
from sitl_mock.server import MockServer, Options


def quick(timeout: float = 0.5) -> CompanionConfig:
    return dataclasses.replace(CompanionConfig(), zenoh=Zenoh(parameter_timeout=timeout))


def test_nobody_on_the_parameter_link_is_one_line():
    port = free_port(socket.SOCK_DGRAM)
    with pytest.raises(ActuatorSetupError, match=f"nothing from system 1 on udpin:127.0.0.1:{port} within 0.5 s"):
        read_actuator_map(f"udpin:127.0.0.1:{port}", 1, quick())


def test_a_bad_url_is_one_line():
    with pytest.raises(ActuatorSetupError, match="parameters: cannot open"):
        read_actuator_map("/nonexistent/device", 1, quick())


def test_the_mock_gives_the_sih_map_and_its_offboard_timeout():
    port = free_port(socket.SOCK_DGRAM)
    server = MockServer(Options(gcs_port=0, gcs_remote_port=0, onboard_port=0, onboard_remote_port=port,
                                display_port=0, display_remote_port=0, quiet=True, duration=30.0))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        actuator_map, source, params = read_actuator_map(f"udpin:127.0.0.1:{port}", server.sysid, quick(3.0))
    finally:
        server.running = False
        thread.join(5.0)
    expected = actuator_map_from_parameters(SIH_QUADX)
    assert np.allclose(actuator_map.torque_gain, expected.torque_gain)
    assert actuator_map.thrust_max == pytest.approx(20.0)
    assert "SIH_*" in source and params["COM_OF_LOSS_T"] == pytest.approx(1.0)


def test_a_vehicle_without_sih_takes_the_configured_rotors_and_its_own_arms():
    params = {k: v for k, v in SIH_QUADX.items() if not k.startswith("SIH_")}
    for i in range(4):                                   # a real 450 mm quad X: rotors 0.16 m off each axis
        params[f"CA_ROTOR{i}_PX"] = 0.16 * np.sign(SIH_QUADX[f"CA_ROTOR{i}_PX"])
        params[f"CA_ROTOR{i}_PY"] = 0.16 * np.sign(SIH_QUADX[f"CA_ROTOR{i}_PY"])
    cfg = dataclasses.replace(CompanionConfig(), zenoh=Zenoh(rotor_thrust_max=8.0, rotor_moment_max=0.12))
    m = actuator_map_from_parameters({**params, **configured_parameters(cfg, params)})
    # roll: two rotors each side at 0.16 m, full differential 8 N each: PX4's unit torque is 2 sqrt(2) L T_max
    assert np.diag(m.torque_gain) == pytest.approx([2 * np.sqrt(2) * 0.16 * 8.0] * 2 + [4 * 0.12])
    assert m.thrust_max == pytest.approx(32.0)
