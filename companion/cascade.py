"""A PX4-style cascade: position P, velocity PID, thrust vector, reduced-attitude P, rate PID.

The laws follow PX4's ``PositionControl`` (mc_pos_control), ``AttitudeControl``
(mc_att_control) and ``RateControl`` (lib/rate_control) with PX4's default gains
(facts sheet section 8). The hover thrust is the model's ``mass g / thrust_max``
(PX4's MPC_THR_HOVER, estimator off), so a wrong model mass shows up here as in the
other controllers. The rate loop's torque is PX4's normalised torque (-1..1) times
``torque_scale`` [N m], the vehicle's torque authority (``torque_scale_of``).
Frames: NED earth, FRD body; the rate command ``omega_c`` [rad/s] is what goes over
MAVLink, ``torque`` [N m] closes the loop in-process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from companion.jit import njit

from companion import config
from companion.config import param
from companion.mrp import cross, dcm_to_mrp, dcm_to_quat, mrp_relative, mrp_to_quat, quat_multiply, quat_to_dcm
from companion.msmc import ControlOutput, desired_attitude
from companion.state import Reference, VehicleState

SQRT1_2 = math.sqrt(0.5)


@dataclass(frozen=True)
class CascadeConfig:
    """PX4 parameters of the cascade (``[cascade]`` in ``config/controller.toml``)."""

    xy_p: float = param(0.95, 0.0, 10.0, doc="MPC_XY_P, 1/s")
    z_p: float = param(1.0, 0.0, 10.0, doc="MPC_Z_P, 1/s")
    xy_vel_p: float = param(1.8, 0.0, 20.0, doc="MPC_XY_VEL_P_ACC, 1/s")
    xy_vel_i: float = param(0.4, 0.0, 60.0, doc="MPC_XY_VEL_I_ACC, 1/s^2")
    xy_vel_d: float = param(0.2, 0.0, 5.0, doc="MPC_XY_VEL_D_ACC, on the measured acceleration")
    z_vel_p: float = param(4.0, 0.0, 30.0, doc="MPC_Z_VEL_P_ACC, 1/s")
    z_vel_i: float = param(2.0, 0.0, 30.0, doc="MPC_Z_VEL_I_ACC, 1/s^2")
    z_vel_d: float = param(0.0, 0.0, 5.0, doc="MPC_Z_VEL_D_ACC")
    accel_cutoff_hz: float = param(5.0, 0.1, 200.0, doc="low-pass of the differentiated velocity, Hz")
    xy_vel_max: float = param(12.0, 0.1, 50.0, doc="MPC_XY_VEL_MAX, m/s")
    z_vel_max_up: float = param(3.0, 0.1, 20.0, doc="MPC_Z_VEL_MAX_UP, m/s")
    z_vel_max_down: float = param(3.0, 0.1, 20.0, doc="MPC_Z_VEL_MAX_DN, m/s")
    tilt_max_deg: float = param(45.0, 1.0, 89.0, doc="MPC_TILTMAX_AIR, deg")
    thrust_min: float = param(0.12, 0.0, 1.0, doc="MPC_THR_MIN, normalised")
    thrust_max_normalised: float = param(1.0, 0.0, 1.0, doc="MPC_THR_MAX, normalised")
    thrust_xy_margin: float = param(0.3, 0.0, 1.0, doc="MPC_THR_XY_MARG, normalised")
    attitude_p: tuple[float, ...] = param((4.0, 4.0, 2.8), 0.0, 50.0, length=3,
                                          doc="MC_ROLL_P, MC_PITCH_P, MC_YAW_P, 1/s")
    yaw_weight: float = param(0.4, 0.01, 1.0, doc="MC_YAW_WEIGHT")
    rate_max_deg: tuple[float, ...] = param((220.0, 220.0, 200.0), 1.0, 2000.0, length=3,
                                            doc="MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX, deg/s")
    rate_p: tuple[float, ...] = param((0.15, 0.15, 0.2), 0.0, 10.0, length=3, doc="MC_*RATE_P")
    rate_i: tuple[float, ...] = param((0.2, 0.2, 0.1), 0.0, 10.0, length=3, doc="MC_*RATE_I")
    rate_d: tuple[float, ...] = param((0.003, 0.003, 0.0), 0.0, 1.0, length=3, doc="MC_*RATE_D")
    rate_ff: tuple[float, ...] = param((0.0, 0.0, 0.0), 0.0, 10.0, length=3, doc="MC_*RATE_FF")
    rate_int_lim: tuple[float, ...] = param((0.3, 0.3, 0.3), 0.0, 1.0, length=3,
                                            doc="MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM")
    dgyro_cutoff_hz: float = param(20.0, 0.1, 500.0, doc="IMU_DGYRO_CUTOFF, Hz")
    yaw_torque_cutoff_hz: float = param(2.0, 0.0, 500.0, doc="MC_YAW_TQ_CUTOFF, Hz; 0 = off")
    torque_scale: tuple[float, ...] = param((2.828, 2.828, 0.4), 1e-4, 1000.0, length=3,
                                            doc="N m per unit normalised torque (roll, pitch, yaw)")
    mass: float = param(1.0, 0.01, 100.0, doc="model mass, kg (sets the hover thrust)")
    thrust_max: float = param(20.0, 0.1, 10000.0, doc="thrust at full collective, N")


def load_cascade_config(path: str | Path | None = None) -> CascadeConfig:
    """The ``[cascade]`` table of a controller file (default ``config/controller.toml``)."""
    return config.load(CascadeConfig, path or config.CONFIG_DIR / "controller.toml", "cascade")


def torque_scale_of(rotor_thrust_max: float, arm_roll: float, arm_pitch: float,
                    rotor_torque_max: float) -> tuple[float, float, float]:
    """N m of PX4's unit normalised torque on a quad X.

    PX4's allocation maps roll or pitch torque 1 to a +-sqrt(1/2) command split over
    the four rotors and yaw torque 1 to +-1 (sitl_mock.control.mix): 4 sqrt(1/2) arm
    T_max for roll and pitch, 4 Q_max for yaw.
    """
    return (4.0 * SQRT1_2 * arm_roll * rotor_thrust_max, 4.0 * SQRT1_2 * arm_pitch * rotor_thrust_max,
            4.0 * rotor_torque_max)


# Position-control gain layout.
(PG_POS_P, PG_VEL_P, PG_VEL_I, PG_VEL_D) = (0, 3, 6, 9)
(PG_XY_VEL_MAX, PG_UP_MAX, PG_DOWN_MAX, PG_TILT, PG_THR_MIN, PG_THR_MAX, PG_XY_MARGIN, PG_HOVER,
 PG_GRAVITY) = range(12, 21)
POSITION_GAIN_SIZE = 21


@njit(cache=True)
def _limit_tilt(body_z, max_angle):
    """PX4 ControlMath::limitTilt: unit vector ``body_z`` at most ``max_angle`` [rad] from NED down."""
    dot = min(max(body_z[2], -1.0), 1.0)
    angle = min(np.arccos(dot), max_angle)
    rejection = body_z.copy()
    rejection[2] -= dot
    n = np.sqrt(rejection[0] ** 2 + rejection[1] ** 2 + rejection[2] ** 2)
    if n < 1e-7:
        rejection[:] = 0.0
        rejection[0] = 1.0
        n = 1.0
    out = rejection * (np.sin(angle) / n)
    out[2] += np.cos(angle)
    return out


@njit(cache=True)
def position_control(pos, vel, accel, ref_pos, ref_vel, ref_acc, vel_int, gains, dt):
    """PX4 PositionControl: normalised thrust vector [NED] and velocity setpoint [m/s].

    ``accel`` is the measured acceleration [m/s^2] (for the D term); ``vel_int``
    (the velocity integral, m/s^2) is updated in place.
    """
    g = gains[PG_GRAVITY]
    hover = gains[PG_HOVER]
    vel_sp = ref_vel.copy()
    for i in range(3):
        vel_sp[i] += gains[PG_POS_P + i] * (ref_pos[i] - pos[i])
    vxy = np.sqrt(vel_sp[0] ** 2 + vel_sp[1] ** 2)
    if vxy > gains[PG_XY_VEL_MAX]:
        vel_sp[0] *= gains[PG_XY_VEL_MAX] / vxy
        vel_sp[1] *= gains[PG_XY_VEL_MAX] / vxy
    vel_sp[2] = min(max(vel_sp[2], -gains[PG_UP_MAX]), gains[PG_DOWN_MAX])

    vel_err = vel_sp - vel
    acc_sp = np.empty(3)
    for i in range(3):
        acc_sp[i] = ref_acc[i] + gains[PG_VEL_P + i] * vel_err[i] + vel_int[i] - gains[PG_VEL_D + i] * accel[i]

    body_z = np.array([-acc_sp[0], -acc_sp[1], g])
    body_z /= np.sqrt(body_z[0] ** 2 + body_z[1] ** 2 + body_z[2] ** 2)
    body_z = _limit_tilt(body_z, gains[PG_TILT])
    collective = (acc_sp[2] * (hover / g) - hover) / body_z[2]
    collective = min(collective, -gains[PG_THR_MIN])
    thr = body_z * collective

    thr_max = gains[PG_THR_MAX]
    if (thr[2] >= -gains[PG_THR_MIN] and vel_err[2] >= 0.0) or (thr[2] <= -thr_max and vel_err[2] <= 0.0):
        vel_err[2] = 0.0
    thr_xy = np.sqrt(thr[0] ** 2 + thr[1] ** 2)
    xy_reserved = min(thr_xy, gains[PG_XY_MARGIN])
    thr[2] = max(thr[2], -np.sqrt(max(thr_max ** 2 - xy_reserved ** 2, 0.0)))
    thr_xy_max = np.sqrt(max(thr_max ** 2 - thr[2] ** 2, 0.0))
    if thr_xy > thr_xy_max:
        thr[0] *= thr_xy_max / thr_xy
        thr[1] *= thr_xy_max / thr_xy

    # Tracking anti-windup on the horizontal integral (Rundqwist), as in PX4.
    produced = np.array([thr[0], thr[1]]) * (g / hover)
    arw_gain = 2.0 / gains[PG_VEL_P]
    wanted2 = acc_sp[0] ** 2 + acc_sp[1] ** 2
    for i in range(2):
        limited = produced[i] if wanted2 > produced[0] ** 2 + produced[1] ** 2 else acc_sp[i]
        vel_err[i] -= arw_gain * (acc_sp[i] - limited)
    for i in range(3):
        vel_int[i] += gains[PG_VEL_I + i] * vel_err[i] * dt
    vel_int[2] = min(max(vel_int[2], -g), g)
    return thr, vel_sp


@njit(cache=True)
def _quat_between(src, dst):
    """Shortest-arc unit quaternion (w, x, y, z) turning unit vector ``src`` onto ``dst``."""
    axis = cross(src, dst)
    dot = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    q = np.empty(4)
    if axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2 < 1e-10 and dot < 0.0:
        a = np.abs(src)
        other = np.zeros(3)
        other[np.argmin(a)] = 1.0
        axis = cross(src, other)
        q[0] = 0.0
    else:
        q[0] = dot + 1.0
    q[1:] = axis
    return q / np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)


@njit(cache=True)
def _conjugate(q):
    out = -q
    out[0] = q[0]
    return out


@njit(cache=True)
def attitude_control(q, q_sp, gains, yaw_weight, yaw_rate_ff, rate_max):
    """PX4 AttitudeControl: body rates [rad/s] towards ``q_sp`` with roll/pitch before yaw.

    ``gains`` are MC_ROLL_P, MC_PITCH_P, MC_YAW_P; the yaw gain is divided by the yaw
    weight as PX4 does, and ``yaw_rate_ff`` [rad/s] about NED down is added.
    """
    r = quat_to_dcm(q)
    e_z = r[:, 2].copy()
    e_z_d = quat_to_dcm(q_sp)[:, 2].copy()
    qd_red = _quat_between(e_z, e_z_d)
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        qd_red = q_sp.copy()
    else:
        qd_red = quat_multiply(qd_red, q)
    q_mix = quat_multiply(_conjugate(qd_red), q_sp)
    if q_mix[0] < 0.0:
        q_mix = -q_mix
    w = min(max(q_mix[0], -1.0), 1.0)
    z = min(max(q_mix[3], -1.0), 1.0)
    yaw_part = np.array([np.cos(yaw_weight * np.arccos(w)), 0.0, 0.0, np.sin(yaw_weight * np.arcsin(z))])
    qd = quat_multiply(qd_red, yaw_part)
    qe = quat_multiply(_conjugate(q), qd)
    if qe[0] < 0.0:
        qe = -qe
    rates = np.empty(3)
    for i in range(3):
        k = gains[i] / yaw_weight if i == 2 else gains[i]
        rates[i] = 2.0 * qe[1 + i] * k
    if np.isfinite(yaw_rate_ff):
        for i in range(3):
            rates[i] += r[2, i] * yaw_rate_ff
    for i in range(3):
        rates[i] = min(max(rates[i], -rate_max[i]), rate_max[i])
    return rates


# Rate-control gain layout (each block roll, pitch, yaw) and state layout.
RG_P, RG_I, RG_D, RG_FF, RG_LIM = 0, 3, 6, 9, 12
RG_DGYRO_HZ, RG_YAW_TQ_HZ = 15, 16
RATE_GAIN_SIZE = 17
RS_INT, RS_OMEGA_PREV, RS_DOMEGA, RS_YAW_TQ, RS_INIT = 0, 3, 6, 9, 10
RATE_STATE_SIZE = 11
I_REFERENCE_RATE = math.radians(400.0)


@njit(cache=True)
def rate_control(omega, rate_sp, gains, state, dt, frozen):
    """PX4 RateControl: normalised torque (-1..1) from body rate ``omega`` and ``rate_sp`` [rad/s].

    P on the error, I scaled down for large errors and clamped (frozen while
    ``frozen``), D on the low-passed measured angular acceleration, FF on the
    setpoint, yaw torque low-passed. ``state`` is updated in place.
    """
    if state[RS_INIT] == 0.0 or dt <= 0.0:
        if state[RS_INIT] == 0.0:
            state[RS_OMEGA_PREV:RS_OMEGA_PREV + 3] = omega
            state[RS_INIT] = 1.0
        dt_eff = 0.0
    else:
        dt_eff = dt
    torque = np.empty(3)
    alpha = dt_eff / (dt_eff + 1.0 / (2.0 * np.pi * gains[RG_DGYRO_HZ])) if dt_eff > 0.0 else 0.0
    for i in range(3):
        err = rate_sp[i] - omega[i]
        if dt_eff > 0.0:
            domega = (omega[i] - state[RS_OMEGA_PREV + i]) / dt_eff
            state[RS_DOMEGA + i] += alpha * (domega - state[RS_DOMEGA + i])
        state[RS_OMEGA_PREV + i] = omega[i]
        torque[i] = (gains[RG_P + i] * err + state[RS_INT + i] - gains[RG_D + i] * state[RS_DOMEGA + i]
                     + gains[RG_FF + i] * rate_sp[i])
        if not frozen and dt_eff > 0.0:
            factor = max(0.0, 1.0 - (err / I_REFERENCE_RATE) ** 2)
            lim = gains[RG_LIM + i]
            state[RS_INT + i] = min(max(state[RS_INT + i] + factor * gains[RG_I + i] * err * dt_eff, -lim), lim)
    cutoff = gains[RG_YAW_TQ_HZ]
    if cutoff > 0.0:
        if dt_eff > 0.0:
            a = dt_eff / (dt_eff + 1.0 / (2.0 * np.pi * cutoff))
            state[RS_YAW_TQ] += a * (torque[2] - state[RS_YAW_TQ])
        else:
            state[RS_YAW_TQ] = torque[2]
        torque[2] = state[RS_YAW_TQ]
    for i in range(3):
        torque[i] = min(max(torque[i], -1.0), 1.0)
    return torque


class RateLoop:
    """PX4's body-rate PID with a clock: ``torque(t, omega, rate_sp, frozen) -> N m`` (body FRD)."""

    def __init__(self, cfg: CascadeConfig):
        self.gains = np.concatenate([cfg.rate_p, cfg.rate_i, cfg.rate_d, cfg.rate_ff, cfg.rate_int_lim,
                                     [cfg.dgyro_cutoff_hz, cfg.yaw_torque_cutoff_hz]]).astype(np.float64)
        self.scale = np.array(cfg.torque_scale, dtype=np.float64)
        self.reset()

    def reset(self) -> None:
        self.state = np.zeros(RATE_STATE_SIZE)
        self._t_prev: float | None = None

    def torque(self, t: float, omega: np.ndarray, rate_sp: np.ndarray, frozen: bool = False) -> np.ndarray:
        dt = 0.0 if self._t_prev is None else min(max(t - self._t_prev, 0.0), 0.1)
        self._t_prev = t
        return rate_control(omega, rate_sp, self.gains, self.state, dt, frozen) * self.scale


class CascadeController:
    """PX4-style cascade with the same interface as ``MsmcController``."""

    name = "cascade"

    def __init__(self, cfg: CascadeConfig | None = None, gravity: float = 9.81):
        self.config = c = cfg or CascadeConfig()
        hover = c.mass * gravity / c.thrust_max
        self._position_gains = np.array([c.xy_p, c.xy_p, c.z_p, c.xy_vel_p, c.xy_vel_p, c.z_vel_p,
                                         c.xy_vel_i, c.xy_vel_i, c.z_vel_i, c.xy_vel_d, c.xy_vel_d, c.z_vel_d,
                                         c.xy_vel_max, c.z_vel_max_up, c.z_vel_max_down,
                                         math.radians(c.tilt_max_deg), c.thrust_min, c.thrust_max_normalised,
                                         c.thrust_xy_margin, hover, gravity])
        self._attitude_gains = np.array(c.attitude_p, dtype=np.float64)
        self._rate_max = np.radians(np.array(c.rate_max_deg, dtype=np.float64))
        self.rate_loop = RateLoop(c)
        self.reset()

    def reset(self) -> None:
        self.vel_int = np.zeros(3)
        self.accel = np.zeros(3)
        self._vel_prev: np.ndarray | None = None
        self._t_prev: float | None = None
        self.rate_loop.reset()

    def _measured_acceleration(self, t: float, vel: np.ndarray) -> float:
        dt = 0.0 if self._t_prev is None else min(max(t - self._t_prev, 0.0), 0.1)
        if dt > 0.0:
            alpha = dt / (dt + 1.0 / (2.0 * math.pi * self.config.accel_cutoff_hz))
            self.accel += alpha * ((vel - self._vel_prev) / dt - self.accel)
        self._vel_prev = vel.copy()
        self._t_prev = t
        return dt

    def step(self, t: float, state: VehicleState, ref: Reference, actuator_saturated: bool = False) -> ControlOutput:
        """Thrust [N], torque [N m] and rate command [rad/s] for time t [s]."""
        c = self.config
        dt = self._measured_acceleration(t, state.velocity)
        thr, vel_sp = position_control(state.position, state.velocity, self.accel, ref.position, ref.velocity,
                                       ref.acceleration, self.vel_int, self._position_gains, dt)
        rd, _, _ = desired_attitude(-thr, np.zeros(3), np.zeros(3), float(ref.yaw), 0.0, 0.0)
        q_sp = dcm_to_quat(rd)
        omega_c = attitude_control(mrp_to_quat(state.sigma), q_sp, self._attitude_gains, c.yaw_weight,
                                   float(ref.yaw_rate), self._rate_max)
        torque = self.rate_loop.torque(t, state.omega, omega_c, actuator_saturated)
        collective = float(np.linalg.norm(thr))
        sigma_d = dcm_to_mrp(rd)
        signals = {
            "sigma_d": sigma_d,
            "sigma_tilde": mrp_relative(state.sigma, sigma_d),
            "omega_c": omega_c,
            "tau_d": torque,
            "thrust_vector": -thr * c.thrust_max,
            "velocity_setpoint": vel_sp,
            "velocity_integral": self.vel_int.copy(),
            "m_hat": c.mass,
            "xi_hat": np.full(3, np.nan),
        }
        saturated = collective >= c.thrust_max_normalised - 1e-9
        return ControlOutput(collective * c.thrust_max, torque, omega_c, signals, saturated)
