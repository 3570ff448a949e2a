"""True vehicle parameters of the simulated multicopter, from ``config/vehicles/*.toml``."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from companion import config
from companion.config import ConfigError, param


@dataclass(frozen=True)
class RigidBody:
    """Mass [kg], diagonal inertia [kg m^2] and gravity [m/s^2]."""

    mass: float = param(1.0, 0.05, 100.0)
    inertia: tuple[float, ...] = param((0.025, 0.025, 0.030), 1e-5, 100.0, length=3)
    gravity: float = param(9.81, 0.0, 30.0)


@dataclass(frozen=True)
class Rotors:
    """Four rotors in PX4's quad-X order (0 front-right, 1 rear-left, 2 front-left, 3 rear-right)."""

    thrust_max: float = param(5.0, 0.1, 1000.0, doc="N per rotor (SIH_T_MAX)")
    torque_max: float = param(0.1, 0.0, 100.0, doc="N m per rotor (SIH_Q_MAX)")
    arm_roll: float = param(0.2, 0.01, 10.0, doc="m (SIH_L_ROLL)")
    arm_pitch: float = param(0.2, 0.01, 10.0, doc="m (SIH_L_PITCH)")
    time_constant: float = param(0.0, 0.0, 1.0, doc="s, first-order motor lag (SIH_T_TAU); 0 = none")


@dataclass(frozen=True)
class Aero:
    """SIH-like damping; zero in the paper preset."""

    linear_drag: float = param(0.0, 0.0, 100.0, doc="N/(m/s) (SIH_KDV)")
    angular_damping: float = param(0.0, 0.0, 10.0, doc="N m/(rad/s) (SIH_KDW)")


@dataclass(frozen=True)
class Sensors:
    """Telemetry noise (standard deviations); zero in the paper preset."""

    gyro_noise: float = param(0.0, 0.0, 1.0, doc="rad/s")
    accel_noise: float = param(0.0, 0.0, 10.0, doc="m/s^2")
    position_noise: float = param(0.0, 0.0, 1.0, doc="m")
    velocity_noise: float = param(0.0, 0.0, 1.0, doc="m/s")
    attitude_noise: float = param(0.0, 0.0, 0.2, doc="rad")


@dataclass(frozen=True)
class Vehicle:
    """A vehicle file: name, rigid body, rotors, aerodynamic effects, sensors, ground."""

    name: str = "sih_quadx"
    body: RigidBody = field(default_factory=RigidBody)
    rotors: Rotors = field(default_factory=Rotors)
    aero: Aero = field(default_factory=Aero)
    sensors: Sensors = field(default_factory=Sensors)
    ground_height: float = param(0.0, -1000.0, 1000.0, doc="NED z of the ground [m]")

    @property
    def mass(self) -> float:
        return self.body.mass

    @property
    def inertia(self) -> np.ndarray:
        return np.array(self.body.inertia)

    @property
    def thrust_max(self) -> float:
        """Total thrust with every rotor at full command [N]."""
        return 4.0 * self.rotors.thrust_max

    def with_mass(self, mass: float) -> "Vehicle":
        return replace(self, body=replace(self.body, mass=float(mass)))

    def with_inertia(self, inertia) -> "Vehicle":
        return replace(self, body=replace(self.body, inertia=tuple(float(v) for v in inertia)))

    def hover_command(self) -> float:
        """Normalised rotor command that balances gravity (cf. MPC_THR_HOVER)."""
        return self.body.mass * self.body.gravity / self.thrust_max

    def validate(self, where: str) -> None:
        if self.hover_command() >= 1.0:
            raise ConfigError(f"{where} rotors.thrust_max: 4 rotors of {self.rotors.thrust_max:g} N "
                              f"cannot lift {self.body.mass:g} kg")


def load_vehicle(name_or_path: str | Path = "default") -> Vehicle:
    """Load a vehicle by preset name (``config/vehicles/NAME.toml``) or path."""
    return config.load(Vehicle, config.resolve(name_or_path, "vehicles"))
