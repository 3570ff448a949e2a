"""The torque level's actuator map, from PX4's parameters read over MAVLink at start.

PX4's Zenoh bridge carries no parameters, so the rotor geometry (CA_*) and, in simulation, SIH's rotor
model (SIH_*) are read over a MAVLink link to the same PX4 (``[zenoh] parameters``, ``--parameters``).
A vehicle without SIH_* (a real one) takes its rotors' thrust and moment at full command from
``[zenoh] rotor_thrust_max`` / ``rotor_moment_max``.
"""

from __future__ import annotations

import time

from companion.control.actuator_map import OPTIONAL, PARAMETERS, SIH_FIELDS, ActuatorMap, actuator_map_from_parameters
from companion.flight.settings import CompanionConfig
from companion.mavlink.link import LinkError, MavLink
from companion.mavlink.params import ParamClient, ParamError
from companion.mavlink.px4 import mavlink2

OFFBOARD_LOSS_TIMEOUT = "COM_OF_LOSS_T"   # s PX4 applies the last setpoint after setpoints stop
PARAMETER_RETRIES = 4           # requests per parameter, 0.25 s apart: a parameter PX4 lacks costs 1.25 s


class ActuatorSetupError(RuntimeError):
    """The actuator map cannot be built (one line: the link, the parameter, the reason)."""


def configured_parameters(cfg: CompanionConfig, params: dict[str, float]) -> dict[str, float]:
    """The rotor model for a vehicle without SIH_*: one rotor's thrust and moment at full command from the
    config, the arms from PX4's rotor positions (CA_ROTORn_PX/PY, metres on a real vehicle)."""
    z = cfg.zenoh
    count = int(params.get("CA_ROTOR_COUNT", 0)) or 1
    arm = {axis: sum(abs(params.get(f"CA_ROTOR{i}_{axis}", 0.0)) for i in range(count)) / count
           for axis in ("PX", "PY")}
    return {"SIH_VEHICLE_TYPE": 0.0, "SIH_T_MAX": z.rotor_thrust_max, "SIH_Q_MAX": z.rotor_moment_max,
            "SIH_L_ROLL": arm["PY"], "SIH_L_PITCH": arm["PX"]}


def read_parameters(url: str, system: int, heartbeat_timeout: float) -> dict[str, float]:
    """PARAMETERS (those PX4 has) from system ``system`` over the MAVLink link ``url``."""
    try:
        link = MavLink(url)
    except LinkError as exc:
        raise ActuatorSetupError(f"parameters: {exc}") from None
    try:
        deadline = time.monotonic() + heartbeat_timeout
        seen = False
        while not seen and time.monotonic() < deadline:
            link.send_heartbeat()
            link.wait(0.1)
            for msg in link.receive():
                if msg.get_srcSystem() == system and msg.get_srcComponent() == mavlink2.MAV_COMP_ID_AUTOPILOT1:
                    link.latch_peer()
                    seen = True
                    break
        if not seen:
            raise ActuatorSetupError(f"nothing from system {system} on {url} within {heartbeat_timeout:g} s, "
                                     f"so PX4's actuator parameters cannot be read (set [zenoh] parameters or "
                                     f"--parameters)")
        link.set_target(system, mavlink2.MAV_COMP_ID_AUTOPILOT1)
        try:
            values = ParamClient(link, timeout=0.25, retries=PARAMETER_RETRIES).read(
                (*PARAMETERS, OFFBOARD_LOSS_TIMEOUT), missing_ok=True)
        except ParamError as exc:
            raise ActuatorSetupError(f"parameters: {exc}") from None
    finally:
        link.close()
    return {name: float(v.value) for name, v in values.items()}


def read_actuator_map(url: str, system: int, cfg: CompanionConfig) -> tuple[ActuatorMap, str, dict[str, float]]:
    """(the map, where its parameters came from, the parameters read)."""
    params = read_parameters(url, system, cfg.zenoh.parameter_timeout)
    missing = [name for name in PARAMETERS if name not in params and name not in OPTIONAL
               and name not in SIH_FIELDS]
    if missing:
        raise ActuatorSetupError(f"the torque level needs PX4's rotor geometry (CA_*): PX4 on {url} lacks "
                                 f"{missing[0]}")
    sih = [name for name in SIH_FIELDS if name in params]
    if sih:
        source = f"PX4's CA_* and SIH_* over {url}"
    else:
        params.update(configured_parameters(cfg, params))
        source = f"PX4's CA_* over {url}; rotors from [zenoh] rotor_thrust_max, rotor_moment_max"
    try:
        return actuator_map_from_parameters(params), source, params
    except ValueError as exc:
        raise ActuatorSetupError(str(exc)) from None
