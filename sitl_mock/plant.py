"""The paper's rigid-body multicopter, eq. (1), driven through four rotors.

State vector (float64, length ``STATE_SIZE``), NED earth frame and FRD body frame:
``t`` [s], position [m], velocity [m/s], MRP ``sigma`` (body to NED, |sigma| <= 1),
body rate ``omega`` [rad/s], rotor thrusts ``u`` (normalised 0..1 of the per-rotor maximum).
Input: rotor commands (normalised 0..1). Thrust acts along the negative body z axis.
``step(state, command, dt)`` advances one fixed RK4 step and switches to the shadow
MRP between steps.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from companion.mrp import cross, mrp_kinematics, mrp_to_dcm, yaw_of_dcm
from sitl_mock.disturbance import Disturbance, disturbance_at
from sitl_mock.vehicle import Vehicle

T, POS, VEL, SIGMA, OMEGA, ROTORS = 0, slice(1, 4), slice(4, 7), slice(7, 10), slice(10, 13), slice(13, 17)
STATE_SIZE = 17

# Packed parameter layout.
(P_MASS, P_JX, P_JY, P_JZ, P_G, P_TMAX, P_QMAX, P_LROLL, P_LPITCH, P_TAU,
 P_KDV, P_KDW, P_GROUND) = range(13)


def pack_params(vehicle: Vehicle) -> np.ndarray:
    b, r, a = vehicle.body, vehicle.rotors, vehicle.aero
    return np.array([b.mass, *b.inertia, b.gravity, r.thrust_max, r.torque_max, r.arm_roll,
                     r.arm_pitch, r.time_constant, a.linear_drag, a.angular_damping,
                     vehicle.ground_height], dtype=np.float64)


@njit(cache=True)
def rotor_wrench(u, p):
    """Collective thrust [N] and body torque [N m] of normalised rotor thrusts u (PX4 quad X)."""
    tmax = p[P_TMAX]
    thrust = tmax * (u[0] + u[1] + u[2] + u[3])
    torque = np.empty(3)
    torque[0] = p[P_LROLL] * tmax * (-u[0] + u[1] + u[2] - u[3])
    torque[1] = p[P_LPITCH] * tmax * (u[0] - u[1] + u[2] - u[3])
    torque[2] = p[P_QMAX] * (u[0] + u[1] - u[2] - u[3])
    return thrust, torque


@njit(cache=True)
def allocate(thrust, torque, p):
    """Rotor commands (0..1) for thrust [N] and body torque [N m]; True if any rotor saturates."""
    tmax = p[P_TMAX]
    a = thrust / 4.0
    b = torque[0] / (4.0 * p[P_LROLL])
    c = torque[1] / (4.0 * p[P_LPITCH])
    d = torque[2] * tmax / (4.0 * max(p[P_QMAX], 1e-9))
    u = np.empty(4)
    u[0] = (a - b + c + d) / tmax
    u[1] = (a + b - c + d) / tmax
    u[2] = (a + b + c - d) / tmax
    u[3] = (a - b - c - d) / tmax
    saturated = False
    for i in range(4):
        if u[i] < 0.0:
            u[i] = 0.0
            saturated = True
        elif u[i] > 1.0:
            u[i] = 1.0
            saturated = True
    return u, saturated


@njit(cache=True)
def derivative(x, command, p, dist):
    """dx/dt of the plant at x with rotor commands ``command``; d1, d2 from ``dist``."""
    dx = np.zeros(x.shape[0])
    dx[0] = 1.0
    u = x[13:17]
    thrust, torque = rotor_wrench(u, p)
    d_force, d_torque = disturbance_at(dist, x[0])
    sigma = x[7:10]
    omega = x[10:13]
    r = mrp_to_dcm(sigma)
    m = p[P_MASS]
    for i in range(3):
        dx[1 + i] = x[4 + i]
        dx[4 + i] = (-r[i, 2] * thrust + d_force[i] - p[P_KDV] * x[4 + i]) / m
    dx[6] += p[P_G]
    dx[7:10] = mrp_kinematics(sigma) @ omega
    j = np.empty(3)
    j[0], j[1], j[2] = p[P_JX], p[P_JY], p[P_JZ]
    gyro = cross(omega, j * omega)
    for i in range(3):
        dx[10 + i] = (-gyro[i] + torque[i] + d_torque[i] - p[P_KDW] * omega[i]) / j[i]
    tau = p[P_TAU]
    if tau > 0.0:
        for i in range(4):
            dx[13 + i] = (min(max(command[i], 0.0), 1.0) - u[i]) / tau
    return dx


@njit(cache=True)
def _ground_contact(x, p):
    gz = p[P_GROUND]
    if x[3] < gz:
        return
    x[3] = gz
    if x[6] > 0.0:
        x[6] = 0.0
    thrust, _ = rotor_wrench(x[13:17], p)
    r = mrp_to_dcm(x[7:10])
    if thrust * r[2, 2] < p[P_MASS] * p[P_G]:
        x[4:7] = 0.0
        x[10:13] = 0.0
        x[7] = 0.0
        x[8] = 0.0
        x[9] = np.tan(0.25 * yaw_of_dcm(r))


@njit(cache=True)
def rk4_step(x, command, dt, p, dist):
    """One RK4 step of length dt [s] with rotor commands held; returns the new state."""
    if p[P_TAU] <= 0.0:
        x = x.copy()
        for i in range(4):
            x[13 + i] = min(max(command[i], 0.0), 1.0)
    k1 = derivative(x, command, p, dist)
    k2 = derivative(x + 0.5 * dt * k1, command, p, dist)
    k3 = derivative(x + 0.5 * dt * k2, command, p, dist)
    k4 = derivative(x + dt * k3, command, p, dist)
    out = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    s2 = out[7] * out[7] + out[8] * out[8] + out[9] * out[9]
    if s2 > 1.0:
        out[7:10] = -out[7:10] / s2
    _ground_contact(out, p)
    return out


@njit(cache=True)
def rk4_advance(x, command, dt, n, p, dist):
    """``n`` RK4 steps of dt [s] with the commands held (zero-order hold)."""
    for _ in range(n):
        x = rk4_step(x, command, dt, p, dist)
    return x


class Plant:
    """The vehicle of a vehicle file under a disturbance; ``step(state, command, dt)``."""

    def __init__(self, vehicle: Vehicle, disturbance: Disturbance | None = None):
        self.vehicle = vehicle
        self.disturbance = disturbance or Disturbance("none")
        self.params = pack_params(vehicle)

    def set_vehicle(self, vehicle: Vehicle) -> None:
        """Change the true parameters from now on (e.g. a payload drop)."""
        self.vehicle = vehicle
        self.params = pack_params(vehicle)

    def initial_state(self, position=(0.0, 0.0, 0.0), yaw: float = 0.0, t: float = 0.0) -> np.ndarray:
        """At rest, level, heading ``yaw`` [rad]; on the ground if ``position`` is below it."""
        x = np.zeros(STATE_SIZE)
        x[T] = t
        x[POS] = position
        x[3] = min(x[3], self.params[P_GROUND])
        x[9] = np.tan(0.25 * yaw)
        return x

    def step(self, state: np.ndarray, command: np.ndarray, dt: float) -> np.ndarray:
        return rk4_step(state, command, dt, self.params, self.disturbance.packed)

    def advance(self, state: np.ndarray, command: np.ndarray, dt: float, n: int) -> np.ndarray:
        return rk4_advance(state, command, dt, n, self.params, self.disturbance.packed)

    def allocate(self, thrust: float, torque: np.ndarray) -> tuple[np.ndarray, bool]:
        return allocate(float(thrust), np.asarray(torque, dtype=np.float64), self.params)

    def wrench(self, state: np.ndarray) -> tuple[float, np.ndarray]:
        """Thrust [N] and body torque [N m] the rotors of ``state`` produce."""
        return rotor_wrench(state[ROTORS], self.params)

    def acceleration(self, state: np.ndarray, command: np.ndarray) -> np.ndarray:
        """Linear acceleration [m/s^2] in NED at ``state``."""
        return derivative(state, command, self.params, self.disturbance.packed)[VEL]

    def on_ground(self, state: np.ndarray) -> bool:
        return bool(state[3] >= self.params[P_GROUND] - 1e-6 and not np.any(state[VEL]))
