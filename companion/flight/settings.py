"""The companion's configuration: ``config/companion.toml`` plus the controller gains.

One file (the default or ``--config FILE``) holds the companion tables below; an
optional ``[msmc]`` table in it overrides single keys of ``config/controller.toml``'s
``[msmc]``, and an optional ``[msmc_torque]`` table overrides keys of that result when the
companion closes the torque level itself (``--control torque``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from companion import config
from companion.config import ConfigError, param
from companion.control.msmc import MsmcConfig
from companion.control.thrust_model import ThrustModel

DEFAULT_PATH = config.CONFIG_DIR / "companion.toml"
CONTROLLER_PATH = config.CONFIG_DIR / "controller.toml"


@dataclass(frozen=True)
class Limits:
    """Setpoint limits and the attitude abort threshold."""

    rate_max_deg_s: tuple[float, ...] = param((220.0, 220.0, 200.0), 1.0, 2000.0, length=3, required=True,
                                              doc="|omega_c| per FRD axis, deg/s (MC_*RATE_MAX)")
    thrust_min: float = param(0.0, 0.0, 0.5, required=True, doc="lowest normalised thrust in flight")
    thrust_max: float = param(0.95, 0.1, 1.0, required=True, doc="highest normalised thrust")
    tilt_abort_deg: float = param(60.0, 5.0, 90.0, required=True, doc="measured tilt that aborts the flight, deg")

    def validate(self, where: str) -> None:
        if self.thrust_min >= self.thrust_max:
            raise ConfigError(f"{where}.thrust_min: must be below thrust_max={self.thrust_max:g}, "
                              f"got {self.thrust_min:g}")


@dataclass(frozen=True)
class Geofence:
    """A box in NED metres relative to the take-off point; crossing it lands the vehicle."""

    enabled: bool = param(True, required=True, doc="true or false")
    min: tuple[float, ...] = param((-30.0, -30.0, -30.0), -1e4, 1e4, length=3, required=True,
                                   doc="NED m from the take-off point")
    max: tuple[float, ...] = param((30.0, 30.0, 2.0), -1e4, 1e4, length=3, required=True,
                                   doc="NED m from the take-off point")
    action: str = param("land", choices=("land", "px4_land"), required=True,
                        doc="land = controlled landing here; px4_land = PX4 AUTO.LAND")

    def contains(self, rel) -> bool:
        """True if ``rel`` [m, NED from the take-off point] lies inside the box (its faces included)."""
        return all(lo <= r <= hi for r, lo, hi in zip(rel.tolist(), self.min, self.max))

    def validate(self, where: str) -> None:
        for i, axis in enumerate("xyz"):
            if not self.min[i] < 0.0 < self.max[i]:
                raise ConfigError(f"{where}.min/max: the box must contain the take-off point on {axis} "
                                  f"(min < 0 < max), got [{self.min[i]:g}, {self.max[i]:g}]")


@dataclass(frozen=True)
class Telemetry:
    """Which telemetry to request, when it is stale and what is plausible."""

    source: str = param("auto", choices=("auto", "odometry", "attitude_position"),
                        doc="auto = ODOMETRY, or ATTITUDE_QUATERNION + LOCAL_POSITION_NED if none arrives")
    stale_timeout: float = param(0.3, 0.02, 5.0, doc="no fresh state for this long stops control, s")
    max_position: float = param(10000.0, 1.0, 1e6, doc="largest plausible |position|, m")
    max_speed: float = param(50.0, 1.0, 1000.0, doc="largest plausible |velocity|, m/s")
    max_rate: float = param(40.0, 1.0, 1000.0, doc="largest plausible |body rate|, rad/s")
    velocity_from_position_s: float = param(0.5, 0.0, 10.0,
                                            doc="blend PX4's velocity into the derivative of its position below "
                                                "1/this [1/s] (ODOMETRY reset-aware); 0 = PX4's velocity as it is")
    other_streams_hz: float = param(2.0, 0.0, 1000.0,
                                    doc="cap for the fast streams we do not fly on (ATTITUDE, HIGHRES_IMU, "
                                        "GLOBAL_POSITION_INT, ...); 0 leaves PX4's rates alone")


@dataclass(frozen=True)
class Link:
    """Connection and command handling."""

    heartbeat_timeout: float = param(10.0, 0.5, 600.0, doc="wait for the autopilot's heartbeat, s")
    heartbeat_lost: float = param(3.0, 0.5, 60.0, doc="autopilot heartbeat silence treated as link loss, s")
    command_timeout: float = param(0.5, 0.05, 10.0, doc="wait for a COMMAND_ACK before resending, s")
    command_retries: int = param(3, 0, 20)
    timesync_period: float = param(1.0, 0.1, 60.0, doc="TIMESYNC request period, s")
    latency_compensation: str = param("auto", choices=("auto", "fixed", "off"),
                                      doc="predict the state to where the command acts: auto = from TIMESYNC")
    latency_s: float = param(0.0, 0.0, 0.5, doc="sample-to-effect delay with 'fixed', s")


@dataclass(frozen=True)
class RateLoop:
    """PX4's closed body-rate loop as the companion sees it: a first-order lag after a delay."""

    time_constant: float = param(0.05, 0.0, 1.0, doc="s, first-order lag of the rates behind the setpoint; 0 = none")
    delay: float = param(0.015, 0.0, 0.2, doc="s from a setpoint's arrival at the autopilot to its effect")


@dataclass(frozen=True)
class Flight:
    """The flight sequence."""

    state_timeout: float = param(10.0, 0.5, 600.0, doc="wait for a valid state, s")
    stream_before: float = param(1.0, 0.0, 10.0, doc="setpoints streamed before OFFBOARD, s of autopilot time")
    mode_timeout: float = param(1.5, 0.2, 30.0, doc="wait for the heartbeat to show a requested mode, s")
    arm_timeout: float = param(15.0, 0.5, 120.0, doc="keep trying to arm this long, s")
    land_speed: float = param(0.7, 0.1, 5.0, doc="peak descent speed of every landing down to the crawl "
                                                 "height (PX4 MPC_LAND_SPEED), m/s")
    land_crawl_height: float = param(1.0, 0.1, 20.0, doc="height above the estimated ground where the descent "
                                                        "slows to the crawl (PX4 MPC_LAND_ALT3); above the "
                                                        "estimate's height error, m")
    land_crawl_speed: float = param(0.2, 0.05, 1.0, doc="speed of the final crawl to the ground (PX4 "
                                                       "MPC_LAND_CRWL), m/s")
    land_crawl_depth: float = param(1.5, 0.0, 20.0, doc="how far below the estimated ground the crawl goes "
                                                       "before touch-down counts as missing, m")
    low_altitude: float = param(1.0, 0.0, 100.0, doc="below this height a stale link commands Land, not Hold, m")
    touchdown_lag: float = param(0.2, 0.01, 2.0, doc="how far the crawling reference must get below the "
                                                    "vehicle's estimate to count as ground contact, m")
    touchdown_thrust: float = param(0.8, 0.1, 1.0, doc="share of the descent's thrust below which the lagging "
                                                      "vehicle counts as carried by the ground")
    touchdown_time: float = param(0.33, 0.0, 5.0, doc="how long lag and low thrust must hold (PX4: "
                                                     "LNDMC_TRIG_TIME / 3), s of autopilot time")
    fall_speed: float = param(0.6, 0.05, 10.0, doc="estimated downward speed during the thrust cut that means "
                                                  "the vehicle was not on the ground, m/s")
    thrust_cut: float = param(0.5, 0.0, 5.0, doc="thrust ramp-down after touch-down, s of autopilot time")
    disarm_timeout: float = param(5.0, 0.5, 60.0, doc="wait for the heartbeat to show disarmed, s")
    abort_timeout: float = param(60.0, 1.0, 600.0, doc="wait for a PX4 landing after an abort, s")
    takeover_hold: float = param(3.0, 0.0, 60.0, doc="a vehicle taken over in the air holds this long, then lands, s")
    takeover_wait: float = param(3.0, 0.5, 30.0,
                                 doc="an armed vehicle still in OFFBOARD after this long is someone else's, s wall")

    def validate(self, where: str) -> None:
        if self.fall_speed <= self.land_crawl_speed:
            raise ConfigError(f"{where}.fall_speed: must be above land_crawl_speed={self.land_crawl_speed:g} "
                              f"(a falling vehicle must differ from a crawling one), got {self.fall_speed:g}")


@dataclass(frozen=True)
class Zenoh:
    """PX4's Zenoh bridge (``--connect zenoh:LOCATOR``) and the torque level's actuator map."""

    domain: int = param(0, 0, 232, doc="PX4's ZENOH_DOMAIN_ID: the keys' leading number")
    body_rates: bool = param(True, doc="read vehicle_angular_velocity (PX4 publishes it when its Zenoh config "
                                       "has it) to clock the state at the gyro's rate")
    parameters: str = param("udpin:0.0.0.0:14540", doc="MAVLink connection the torque level reads PX4's actuator "
                                                       "parameters (CA_*, SIH_*, COM_OF_LOSS_T) over at start")
    parameter_timeout: float = param(5.0, 0.5, 60.0, doc="wait for PX4's heartbeat on the parameter link, s")
    rotor_thrust_max: float = param(5.0, 0.01, 1000.0, doc="one rotor's thrust at full command, N, where PX4 has "
                                                           "no SIH_T_MAX (a real vehicle)")
    rotor_moment_max: float = param(0.1, 0.0, 100.0, doc="one rotor's drag moment at full command, N m, where PX4 "
                                                         "has no SIH_Q_MAX")


@dataclass(frozen=True)
class CompanionConfig:
    """Everything in config/companion.toml except [msmc] and [msmc_torque]."""

    thrust_model: ThrustModel = field(default_factory=ThrustModel)
    limits: Limits = field(default_factory=Limits)
    geofence: Geofence = field(default_factory=Geofence)
    telemetry: Telemetry = field(default_factory=Telemetry)
    link: Link = field(default_factory=Link)
    rate_loop: RateLoop = field(default_factory=RateLoop)
    flight: Flight = field(default_factory=Flight)
    zenoh: Zenoh = field(default_factory=Zenoh)


CONTROL_LEVELS = ("rates", "torque")
GAIN_TABLES = ("msmc", "msmc_torque")


def load_settings(path: str | Path | None = None, controller_path: str | Path = CONTROLLER_PATH,
                  control: str = "rates") -> tuple[CompanionConfig, MsmcConfig]:
    """(companion config, MSMC gains) from ``path`` (default config/companion.toml) for the
    ``control`` level: "rates" (PX4's rate loop closes the torque level) or "torque" (the MSMC's
    attitude law (12) drives PX4's allocator, with ``[msmc_torque]`` on top of ``[msmc]``).

    The vehicle-specific tables ([thrust_model], [limits], [geofence]) and their keys must be in
    the file. ``controller_path``'s [msmc] is checked on its own first, so that its errors name
    it; what an [msmc] overlay in ``path`` then breaks is the overlay's. The MSMC's thrust limit
    (``[msmc] thrust_max``) is the thrust model's unless the overlay sets it.
    """
    table = config.read_toml(path if path is not None else DEFAULT_PATH)
    path = Path(path) if path is not None else DEFAULT_PATH
    if control not in CONTROL_LEVELS:
        raise ConfigError(f"control level must be one of {', '.join(CONTROL_LEVELS)}, got {control!r}")
    overlays = {name: table.pop(name, {}) for name in GAIN_TABLES}
    for name, overlay in overlays.items():
        if not isinstance(overlay, dict):
            raise ConfigError(f"{path}: {name}: expected a table, got {overlay!r}")
    baselines = sorted(set(table) & {"cascade", "geometric", "cascade_px4_defaults"})
    if baselines:
        raise ConfigError(f"{path}: [{baselines[0]}]: a companion file overlays only [msmc] and [msmc_torque]; "
                          f"the baselines' gains are {controller_path}'s")
    companion = config.from_table(CompanionConfig, table, f"{path}:")
    base = config.load(MsmcConfig, controller_path, "msmc")
    known = {f.name for f in dataclasses.fields(MsmcConfig)}
    for name, overlay in overlays.items():
        unknown = sorted(set(overlay) - known)
        if unknown:
            raise ConfigError(f"{path}: {name}: unknown key '{unknown[0]}'")
    changes = {"thrust_max": companion.thrust_model.thrust_max, **overlays["msmc"]}
    gains = config.replace(base, f"{path}: msmc", **changes)
    torque_gains = config.replace(gains, f"{path}: msmc_torque", **overlays["msmc_torque"])
    return companion, torque_gains if control == "torque" else gains
