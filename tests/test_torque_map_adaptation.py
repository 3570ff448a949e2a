"""A wrong N m -> normalised torque map is a diagonal scaling D of the torque that (13) absorbs.

The MSMC flies the paper's vehicle in-process through two actuator maps: the companion's (SIH's parameters with
L_roll, L_pitch, Q_max wrong by 1/D) turns its tau_d into PX4's normalised torque, the true one turns that into the
plant's torque, so tau_true = D tau_d (docs/derivation.md, "Torque and thrust at the allocator"). The plant then
is D^-1 J omega_dot = ... + tau_d, and xi_hat (the diagonal of J) must head for D^-1 J on every excited axis.
Bounds (linearised, steady state): the model error Delta_i = |J_i - J'_i| |omega_d_dot_i| + |g_i| |omega_j omega_k|
(g_i the gyroscopic mismatch of a non-scalar D) holds |s4_i| <= phi + Delta_i / (k4 + eta2/phi), the attitude
error 4|s3| <= 4|s4|/k3, and the position loop turns a tilt error theta into at most m g theta / (1 + k1 k2).
"""

import dataclasses

import numpy as np
import pytest

from companion.control.actuator_map import SIH_QUADX, actuator_map_from_parameters
from companion.control.msmc import MsmcConfig, MsmcController
from companion.control.trajectory import FunctionSegment, Trajectory
from companion.flight.mission import Mission
from sitl_mock.physics.disturbance import Disturbance
from sitl_mock.physics.plant import Plant
from sitl_mock.physics.vehicle import load_vehicle
from sitl_mock.runs.inprocess import fly

VEHICLE = load_vehicle("paper")
J = np.array(VEHICLE.inertia)
D = np.array([0.7, 1.3, 0.8])                      # tau_true = D tau_d
TRUE = actuator_map_from_parameters(SIH_QUADX)
WRONG = actuator_map_from_parameters({**SIH_QUADX, "SIH_L_ROLL": 0.2 / D[0], "SIH_L_PITCH": 0.2 / D[1],
                                      "SIH_Q_MAX": 0.1 / D[2]})
# 50 times the paper's 1/Gamma = 0.001, so that 20 s of excitation show the convergence (its rate is linear in it).
CFG = MsmcConfig(inertia_initial=tuple(J), gamma_inertia=(0.05, 0.05, 0.05))
START = np.array([0.0, 0.0, -3.0])
AMPLITUDE, W_XY, YAW_AMPLITUDE, W_YAW = 1.0, (1.3, 1.7), 0.8, 2.1


def _position(s):
    p = np.zeros((5, 3))
    for axis, w in enumerate(W_XY):
        for k in range(5):
            p[k, axis] = AMPLITUDE * w ** k * np.sin(w * s + k * np.pi / 2)
    p[0] += START
    return p


def _yaw(s):
    return np.array([YAW_AMPLITUDE * np.sin(W_YAW * s), YAW_AMPLITUDE * W_YAW * np.cos(W_YAW * s),
                     -YAW_AMPLITUDE * W_YAW ** 2 * np.sin(W_YAW * s)])


# Lateral sinusoids (roll, pitch) and a yaw sinusoid, in the air from rest: every axis excited.
MISSION = Mission("torque_map_excitation", START, 0.0, Trajectory([FunctionSegment(_position, 20.0, _yaw, ramp=1.0)]))


class _ThroughMaps:
    """The controller with its torque sent through the companion's map and back through the vehicle's."""

    def __init__(self, controller, companion_map, vehicle_map):
        self.controller, self.companion_map, self.vehicle_map = controller, companion_map, vehicle_map

    def estimates(self, out=None):
        return self.controller.estimates(out)

    def step(self, *args):
        out = self.controller.step(*args)
        u = self.companion_map.torque_to_normalised(out.torque)
        return dataclasses.replace(out, torque=self.vehicle_map.normalised_to_torque(u))


@pytest.fixture(scope="module")
def flights():
    return {name: fly(MISSION, _ThroughMaps(MsmcController(CFG), m, TRUE), Plant(VEHICLE, Disturbance("none")))
            for name, m in (("true", TRUE), ("wrong", WRONG))}


def _bounds(rec, scale):
    j_eff = J / scale
    rates, acc = np.abs(rec.signals["omega_d"]).max(axis=0), np.abs(rec.signals["omega_d_dot"]).max(axis=0)
    gyro = np.array([(J[2] - J[1]) / scale[0] - (j_eff[2] - j_eff[1]),
                     (J[0] - J[2]) / scale[1] - (j_eff[0] - j_eff[2]),
                     (J[1] - J[0]) / scale[2] - (j_eff[1] - j_eff[0])])
    cross = np.array([rates[1] * rates[2], rates[2] * rates[0], rates[0] * rates[1]])
    delta = np.abs(J - j_eff) * acc + np.abs(gyro) * cross
    s4 = CFG.phi + delta / (CFG.k4 + CFG.eta2 / CFG.phi)
    tilt = 4.0 * np.linalg.norm(s4) / CFG.k3
    return tilt, VEHICLE.mass * VEHICLE.body.gravity * tilt / (1.0 + CFG.k1 * CFG.k2)


@pytest.mark.parametrize("name, scale", [("true", np.ones(3)), ("wrong", D)])
def test_tracking_stays_within_the_derived_bounds(flights, name, scale):
    rec = flights[name]
    tilt, position = _bounds(rec, scale)
    attitude = 4.0 * np.arctan(np.linalg.norm(rec.signals["sigma_tilde"], axis=1))
    assert not rec.saturated.any()
    assert attitude.max() < tilt
    assert rec.position_error.max() < position


def test_xi_hat_heads_for_the_scaled_inertia_on_every_axis(flights):
    target = J / D
    xi = flights["wrong"].signals["xi_hat"]
    assert np.all(np.abs(xi[-1] - target) < np.abs(xi[0] - target))
    assert np.all(np.sign(xi[-1] - J) == np.sign(target - J))


def test_with_the_true_map_xi_hat_stays_at_the_inertia(flights):
    xi = flights["true"].signals["xi_hat"]
    assert np.all(np.abs(xi[-1] - J) < 0.5 * np.abs(J / D - J))
