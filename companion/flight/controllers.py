"""Build any of the companion's controllers by name, with the model knowledge it flies with.

``make_controller(name, config_path=None, mass=, inertia=, vehicle=, **fields)``:
``mass`` [kg] and ``inertia`` [kg m^2] are the controller's model of the vehicle
(e.g. 0.8 x truth), ``vehicle`` (a ``sitl_mock.physics.vehicle.Vehicle`` or anything with
``thrust_max``, ``body.gravity`` and ``rotors``) supplies the thrust limit, gravity and
the cascade's torque authority; other keywords replace fields of the config table.
``config_path`` is an overlay: its tables replace single keys of config/controller.toml's.
"""

from __future__ import annotations

import dataclasses

from companion import config
from companion.config import ConfigError
from companion.control.cascade import CascadeConfig, CascadeController, torque_scale_of
from companion.control.geometric import GeometricConfig, GeometricController
from companion.control.msmc import MsmcConfig, MsmcController
from companion.control.protocol import Controller

CONTROLLERS = ("msmc", "cascade", "geometric")


def companion_controller(name: str, gains: MsmcConfig) -> Controller:
    """The companion's controller ``name``: the MSMC with ``gains``, a baseline whose model mass,
    inertia and thrust limit are the MSMC's initial values, or ``px4_position`` (no law of ours:
    PX4's own position control flies the reference, companion/flight/px4_position.py)."""
    if name == "msmc":
        return MsmcController(gains)
    if name == "px4_position":
        from companion.flight.px4_position import Px4PositionControl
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


def check_overlay_tables(config_path) -> None:
    """A gains overlay holds tables of config/controller.toml, or is a companion file (its tables):
    any other table is a misspelling that would otherwise fly the defaults."""
    from companion.flight.settings import GAIN_TABLES, CompanionConfig
    known = set(config.read_toml(config.CONFIG_DIR / "controller.toml")) | set(GAIN_TABLES)
    known |= {f.name for f in dataclasses.fields(CompanionConfig)}
    unknown = sorted(set(config.read_toml(config_path)) - known)
    if unknown:
        raise ConfigError(f"{config_path}: unknown table [{unknown[0]}] (known: {', '.join(sorted(known))})")


def make_controller(name: str, config_path=None, *, mass: float | None = None, inertia=None, vehicle=None,
                    table: str | None = None, **fields) -> Controller:
    """A fresh controller ``name`` (one of CONTROLLERS) from table ``table`` (default: ``name``).

    The table comes from config/controller.toml with the same table of ``config_path`` (if given) on top.
    """
    if name not in CONTROLLERS:
        raise ConfigError(f"controller must be one of {', '.join(CONTROLLERS)}, got {name!r}")
    section = table or name
    if config_path is not None:
        check_overlay_tables(config_path)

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
