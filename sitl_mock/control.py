"""PX4-like multicopter controllers, pure functions on the simulation clock.

Frames: NED earth, FRD body, quaternions w,x,y,z body->NED. Torques and thrust are
normalised as PX4's control allocation sees them (torque -1..1, collective 0..1).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from companion.mrp import cross, dcm_to_quat, quat_multiply

# Rate-control gain vector layout (each block roll, pitch, yaw).
G_P, G_I, G_D, G_FF, G_LIM = 0, 3, 6, 9, 12
G_YAW_CUTOFF = 15
GAIN_SIZE = 16
# Rate-control state layout.
S_INT, S_OMEGA_PREV, S_DOMEGA, S_YAW_TQ, S_SATURATED, S_INIT = 0, 3, 6, 9, 10, 11
STATE_SIZE = 12

SQRT1_2 = 0.7071067811865476
# Quad-X rotor signs of the SIH geometry (sitl_mock.plant.rotor_wrench).
ROLL_SIGN = np.array([-1.0, 1.0, 1.0, -1.0])
PITCH_SIGN = np.array([1.0, -1.0, 1.0, -1.0])
YAW_SIGN = np.array([1.0, 1.0, -1.0, -1.0])
DGYRO_CUTOFF_HZ = 20.0
I_REFERENCE_RATE = np.radians(400.0)


def rate_gains(params) -> np.ndarray:
    """Packed rate-controller gains from MC_*RATE_* parameters (ideal form: K times P, I, D)."""
    g = np.zeros(GAIN_SIZE)
    for axis, (name, lim) in enumerate((("ROLLRATE", "RR"), ("PITCHRATE", "PR"), ("YAWRATE", "YR"))):
        k = params[f"MC_{name}_K"]
        g[G_P + axis] = k * params[f"MC_{name}_P"]
        g[G_I + axis] = k * params[f"MC_{name}_I"]
        g[G_D + axis] = k * params[f"MC_{name}_D"]
        g[G_FF + axis] = params[f"MC_{name}_FF"]
        g[G_LIM + axis] = params[f"MC_{lim}_INT_LIM"]
    g[G_YAW_CUTOFF] = params["MC_YAW_TQ_CUTOFF"]
    return g


@njit(cache=True)
def mix(thrust, torque):
    """Rotor commands 0..1 of collective thrust 0..1 and normalised torque; True if saturated.

    PX4 quad-X normalisation: roll/pitch torque 1 = +-0.707 per rotor, yaw torque 1 = +-1.
    Roll/pitch keep priority over collective thrust, yaw is reduced first.
    """
    rp = np.empty(4)
    yw = np.empty(4)
    for i in range(4):
        rp[i] = SQRT1_2 * (ROLL_SIGN[i] * torque[0] + PITCH_SIGN[i] * torque[1])
        yw[i] = YAW_SIGN[i] * torque[2]
    lo, hi = rp.min(), rp.max()
    saturated = False
    if hi - lo > 1.0:
        scale = 1.0 / (hi - lo)
        rp *= scale
        lo *= scale
        hi *= scale
        saturated = True
    t = thrust
    if t + hi > 1.0:
        t = 1.0 - hi
        saturated = True
    if t + lo < 0.0:
        t = -lo
        saturated = saturated or thrust > 0.0
    yaw_room = 1.0
    for i in range(4):
        base = t + rp[i]
        if yw[i] > 0.0:
            room = (1.0 - base) / yw[i]
        elif yw[i] < 0.0:
            room = base / -yw[i]
        else:
            room = 1.0
        if room < yaw_room:
            yaw_room = max(room, 0.0)
            saturated = True
    u = np.empty(4)
    for i in range(4):
        u[i] = min(max(t + rp[i] + yaw_room * yw[i], 0.0), 1.0)
    if thrust <= 0.0:
        u[:] = 0.0
    return u, saturated


@njit(cache=True)
def rate_control(omega, rate_sp, thrust, gains, state, landed, dt):
    """PX4 rate PID (P, I, D on measured acceleration, FF) and mixer; rotor commands 0..1.

    ``rate_sp`` [rad/s] FRD; a NaN yaw rate means "no yaw control" (setpoint = measured).
    ``state`` (integrator, filters) is updated in place.
    """
    if state[S_INIT] == 0.0:
        state[S_OMEGA_PREV:S_OMEGA_PREV + 3] = omega
        state[S_INIT] = 1.0
    alpha = dt / (dt + 1.0 / (2.0 * np.pi * DGYRO_CUTOFF_HZ))
    torque = np.empty(3)
    for i in range(3):
        sp = rate_sp[i]
        if not np.isfinite(sp):
            sp = omega[i]
        err = sp - omega[i]
        domega = (omega[i] - state[S_OMEGA_PREV + i]) / dt
        state[S_DOMEGA + i] += alpha * (domega - state[S_DOMEGA + i])
        state[S_OMEGA_PREV + i] = omega[i]
        torque[i] = (gains[G_P + i] * err + state[S_INT + i] - gains[G_D + i] * state[S_DOMEGA + i]
                     + gains[G_FF + i] * sp)
        if not landed and state[S_SATURATED] == 0.0:
            factor = max(0.0, 1.0 - (err / I_REFERENCE_RATE) ** 2)
            lim = gains[G_LIM + i]
            state[S_INT + i] = min(max(state[S_INT + i] + factor * gains[G_I + i] * err * dt, -lim), lim)
        elif landed:
            state[S_INT + i] = 0.0
    cutoff = gains[G_YAW_CUTOFF]
    if cutoff > 0.0:
        a = dt / (dt + 1.0 / (2.0 * np.pi * cutoff))
        state[S_YAW_TQ] += a * (torque[2] - state[S_YAW_TQ])
        torque[2] = state[S_YAW_TQ]
    for i in range(3):
        torque[i] = min(max(torque[i], -1.0), 1.0)
    u, saturated = mix(thrust, torque)
    state[S_SATURATED] = 1.0 if saturated else 0.0
    return u


@njit(cache=True)
def attitude_control(q, q_sp, gains, rate_max, yaw_rate_ff):
    """Body rates [rad/s] towards ``q_sp`` from ``q``: P on the quaternion error, clamped.

    A NaN ``yaw_rate_ff`` adds nothing.
    """
    qc = np.empty(4)
    qc[0] = q[0]
    qc[1:] = -q[1:]
    qe = quat_multiply(qc, q_sp)
    if qe[0] < 0.0:
        qe = -qe
    rates = np.empty(3)
    for i in range(3):
        rates[i] = 2.0 * gains[i] * qe[1 + i]
    if np.isfinite(yaw_rate_ff):
        rates[2] += yaw_rate_ff
    for i in range(3):
        rates[i] = min(max(rates[i], -rate_max[i]), rate_max[i])
    return rates


@njit(cache=True)
def attitude_from_thrust(thrust_ned, yaw):
    """Attitude (w,x,y,z) whose -z body axis points along ``thrust_ned`` with heading ``yaw``."""
    n = np.sqrt(thrust_ned[0] ** 2 + thrust_ned[1] ** 2 + thrust_ned[2] ** 2)
    z = np.empty(3)
    if n < 1e-9:
        z[0], z[1], z[2] = 0.0, 0.0, 1.0
    else:
        z[:] = -thrust_ned / n
    yaw_dir = np.empty(3)
    yaw_dir[0], yaw_dir[1], yaw_dir[2] = -np.sin(yaw), np.cos(yaw), 0.0
    x = cross(yaw_dir, z)
    if z[2] < 0.0:
        x = -x
    nx = np.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2)
    if nx < 1e-9:
        x[0], x[1], x[2] = 1.0, 0.0, 0.0
    else:
        x /= nx
    y = cross(z, x)
    r = np.empty((3, 3))
    r[:, 0] = x
    r[:, 1] = y
    r[:, 2] = z
    return dcm_to_quat(r)


class PositionControl:
    """PX4-like cascade: position P -> velocity PID -> thrust vector (normalised, NED)."""

    def __init__(self):
        self.integral = np.zeros(3)
        self.velocity_sp = np.zeros(3)

    def reset(self) -> None:
        self.integral[:] = 0.0

    def update(self, params, pos, vel, pos_sp, vel_ff, acc_ff, xy_speed_max, dz_speed_max, dt,
               hover) -> np.ndarray:
        """Thrust vector (normalised, NED) for position ``pos_sp`` (NaN axes: velocity control)."""
        g = 9.81
        vel_sp = np.where(np.isfinite(vel_ff), vel_ff, 0.0)
        gains = (params["MPC_XY_P"], params["MPC_XY_P"], params["MPC_Z_P"])
        for i in range(3):
            if np.isfinite(pos_sp[i]):
                vel_sp[i] += gains[i] * (pos_sp[i] - pos[i])
        vxy = np.hypot(vel_sp[0], vel_sp[1])
        if vxy > xy_speed_max > 0.0:
            vel_sp[:2] *= xy_speed_max / vxy
        vel_sp[2] = min(max(vel_sp[2], -params["MPC_Z_VEL_MAX_UP"]), dz_speed_max)
        self.velocity_sp = vel_sp
        err = vel_sp - vel
        p = np.array((params["MPC_XY_VEL_P_ACC"], params["MPC_XY_VEL_P_ACC"], params["MPC_Z_VEL_P_ACC"]))
        i_gain = np.array((params["MPC_XY_VEL_I_ACC"], params["MPC_XY_VEL_I_ACC"], params["MPC_Z_VEL_I_ACC"]))
        acc = p * err + self.integral + np.where(np.isfinite(acc_ff), acc_ff, 0.0)
        thr = (acc - np.array((0.0, 0.0, g))) * (hover / g)
        thr_min, thr_max = params["MPC_THR_MIN"], params["MPC_THR_MAX"]
        integrate = np.ones(3, dtype=bool)
        if (thr[2] > -thr_min and err[2] > 0.0) or (thr[2] < -thr_max and err[2] < 0.0):
            integrate[2] = False
        thr[2] = min(max(thr[2], -thr_max), -thr_min)
        tilt = np.tan(np.radians(params["MPC_TILTMAX_AIR"]))
        lateral = np.hypot(thr[0], thr[1])
        lateral_max = min(-thr[2] * tilt, np.sqrt(max(thr_max ** 2 - thr[2] ** 2, 0.0)))
        if lateral > lateral_max:
            thr[:2] *= lateral_max / lateral
            integrate[:2] = False
        self.integral = np.where(integrate, np.clip(self.integral + i_gain * err * dt, -g, g), self.integral)
        return thr
