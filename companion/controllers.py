"""Build any of the companion's controllers by name, with the model knowledge it flies with.

``make_controller(name, config_path=None, mass=, inertia=, vehicle=, **fields)``:
``mass`` [kg] and ``inertia`` [kg m^2] are the controller's model of the vehicle
(e.g. 0.8 x truth), ``vehicle`` (a ``sitl_mock.vehicle.Vehicle`` or anything with
``thrust_max``, ``body.gravity`` and ``rotors``) supplies the thrust limit, gravity and
the cascade's torque authority; other keywords replace fields of the config table.
``config_path`` is an overlay: its tables replace single keys of config/controller.toml's.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

from companion import config
from companion.cascade import CascadeConfig, CascadeController, torque_scale_of
from companion.config import ConfigError
from companion.geometric import GeometricConfig, GeometricController
from companion.msmc import ControlOutput, MsmcConfig, MsmcController
from companion.state import Reference, VehicleState

CONTROLLERS = ("msmc", "cascade", "geometric")


@runtime_checkable
class Controller(Protocol):
    """A pure controller: state and reference in, ``ControlOutput`` out; no I/O, no clock.

    ``t`` [s] is any monotonic clock; ``actuator_saturated`` says the previous output was clipped.
    """

    name: str

    def step(self, t: float, state: VehicleState, ref: Reference,
             actuator_saturated: bool = False) -> ControlOutput: ...

    def reset(self) -> None: ...


def model_mass(controller: Controller) -> float:
    """The mass [kg] a controller flies with: its estimate m_hat, or a baseline's model mass."""
    m_hat = getattr(controller, "m_hat", None)
    return float(m_hat) if m_hat is not None else float(controller.config.mass)


def companion_controller(name: str, gains: MsmcConfig) -> Controller:
    """The companion's controller ``name``: the MSMC with ``gains``, a baseline whose model mass,
    inertia and thrust limit are the MSMC's initial values, or ``px4_position`` (no law of ours:
    PX4's own position control flies the reference, companion/px4_position.py)."""
    if name == "msmc":
        return MsmcController(gains)
    if name == "px4_position":
        from companion.px4_position import Px4PositionControl
        return Px4PositionControl(gains.mass_initial)
    return make_controller(name, mass=gains.mass_initial, inertia=gains.inertia_initial,
                           thrust_max=gains.thrust_max)


def _vehicle_fields(name: str, vehicle) -> dict:
    if vehicle is None:
        return {}
    fields = {"thrust_max": float(vehicle.thrust_max)}
    if name == "cascade":
        r = vehicle.rotors
        fields["torque_scale"] = torque_scale_of(r.thrust_max, r.arm_roll, r.arm_pitch, r.torque_max)
    return fields


def make_controller(name: str, config_path=None, *, mass: float | None = None, inertia=None, vehicle=None,
                    table: str | None = None, **fields) -> Controller:
    """A fresh controller ``name`` (one of CONTROLLERS) from table ``table`` (default: ``name``).

    The table comes from config/controller.toml with the same table of ``config_path`` (if given) on top.
    """
    if name not in CONTROLLERS:
        raise ConfigError(f"controller must be one of {', '.join(CONTROLLERS)}, got {name!r}")
    section = table or name

    def load(cls):
        return config.load_overlaid(cls, config.CONFIG_DIR / "controller.toml", config_path, section)

    gravity = float(vehicle.body.gravity) if vehicle is not None else 9.81
    model = _vehicle_fields(name, vehicle)
    if name == "msmc":
        if mass is not None:
            model["mass_initial"] = float(mass)
        if inertia is not None:
            model["inertia_initial"] = tuple(float(v) for v in inertia)
        cfg = dataclasses.replace(load(MsmcConfig), **model, **fields)
        return MsmcController(cfg, gravity=gravity)
    if mass is not None:
        model["mass"] = float(mass)
    if name == "cascade":
        cfg = dataclasses.replace(load(CascadeConfig), **model, **fields)
        return CascadeController(cfg, gravity=gravity)
    if inertia is not None:
        model["inertia"] = tuple(float(v) for v in inertia)
    cfg = dataclasses.replace(load(GeometricConfig), **model, **fields)
    return GeometricController(cfg, gravity=gravity)
