"""Body torque [N m] and collective thrust [N] <-> PX4's normalised torque and thrust setpoints.

PX4's control allocator turns ``vehicle_torque_setpoint.xyz`` (roll, pitch, yaw, FRD) and
``vehicle_thrust_setpoint.xyz`` (z = -collective) into motor commands ``u = A c`` (0..1), where ``A`` is the
pseudo-inverse of the rotor effectiveness ``B`` (``CA_ROTORn_*``) with its columns rescaled: roll and pitch by
one common factor, yaw and thrust by their own. SIH then makes the physical wrench ``W u`` from the motors
(``SIH_T_MAX``, ``SIH_Q_MAX``, ``SIH_L_ROLL``, ``SIH_L_PITCH``; linear in u, THR_MDL_FAC = 0). The map
normalised -> physical is ``W A`` on the unsaturated set; for the SIH quad it is diagonal (docs/derivation.md,
"Torque and thrust at the allocator"). ``motor_commands`` reproduces the allocator's desaturation with
MC_AIRMODE = 0 and its clipping, ``wrench_from_motors`` SIH's rotor model, so that a plant can be driven by
PX4-normalised setpoints.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

ROTORS_SIH_QUAD = 4
ROTOR_FIELDS = ("PX", "PY", "PZ", "AX", "AY", "AZ", "CT", "KM")
# CA_ROTORn_* defaults of PX4 (parameters.json of both builds); PZ and the axis are rarely set by airframes.
ROTOR_DEFAULTS = {"PX": 0.0, "PY": 0.0, "PZ": 0.0, "AX": 0.0, "AY": 0.0, "AZ": -1.0, "CT": 6.5, "KM": 0.05}
SIH_FIELDS = ("SIH_VEHICLE_TYPE", "SIH_T_MAX", "SIH_Q_MAX", "SIH_L_ROLL", "SIH_L_PITCH")
ALLOCATOR_FIELDS = ("CA_AIRFRAME", "CA_ROTOR_COUNT", "MC_AIRMODE", "THR_MDL_FAC")
PARAMETERS = ALLOCATOR_FIELDS + tuple(f"CA_ROTOR{i}_{f}" for i in range(ROTORS_SIH_QUAD) for f in ROTOR_FIELDS) \
    + SIH_FIELDS
OPTIONAL = {f"CA_ROTOR{i}_{f}": ROTOR_DEFAULTS[f] for i in range(ROTORS_SIH_QUAD) for f in ("PZ", "AX", "AY", "AZ")}
OPTIONAL.update({"MC_AIRMODE": 0.0, "THR_MDL_FAC": 0.0})

SMALL_ENTRY = 1e-3          # allocation entries below this are zeroed (as PX4 does)
WEAK_ACTUATOR = 0.2         # a rotor this weak on an axis is not used to desaturate it
YAW_HEADROOM = 0.15         # share of the range the yaw may overshoot the upper bound before its desaturation
ROLL, PITCH, YAW, THRUST_X, THRUST_Y, THRUST_Z = range(6)


@dataclass(frozen=True)
class Rotor:
    """One rotor of PX4's geometry: position [m, FRD, from the CG], thrust axis (FRD), CT, KM (signed by spin)."""

    position: tuple[float, float, float]
    axis: tuple[float, float, float] = (0.0, 0.0, -1.0)
    thrust_coef: float = ROTOR_DEFAULTS["CT"]
    moment_ratio: float = ROTOR_DEFAULTS["KM"]


def rotor_effectiveness(geometry: Sequence[Rotor]) -> np.ndarray:
    """PX4's effectiveness ``B`` (6 x n): rows roll, pitch, yaw torque, thrust x, y, z per unit command.

    Column i is ``[CT (p x a) - CT KM a; CT a]`` with the unit axis ``a``; a rotor with no axis or no CT adds zeros.
    """
    b = np.zeros((6, len(geometry)))
    for i, rotor in enumerate(geometry):
        a = np.asarray(rotor.axis, dtype=float)
        norm = np.linalg.norm(a)
        ct = float(rotor.thrust_coef)
        if norm < 1e-7 or abs(ct) < 1e-7:
            continue
        a = a / norm
        b[:3, i] = ct * np.cross(np.asarray(rotor.position, dtype=float), a) - ct * rotor.moment_ratio * a
        b[3:, i] = ct * a
    return b


def normalised_allocation(effectiveness: np.ndarray) -> np.ndarray:
    """PX4's allocation matrix ``A`` (n x 6): the pseudo-inverse of ``B`` with PX4's column scales.

    Roll and pitch share ``sqrt(max(|A_roll|^2, |A_pitch|^2) / (n/2))``, yaw is scaled by its largest entry,
    thrust by the mean length of the rotors' thrust rows; entries below 1e-3 are zeroed.
    """
    a = np.linalg.pinv(effectiveness)
    n = a.shape[0]
    scale = np.ones(6)
    rp = np.sqrt(max(a[:, ROLL] @ a[:, ROLL], a[:, PITCH] @ a[:, PITCH]) / (n / 2.0))
    scale[ROLL] = scale[PITCH] = rp
    scale[YAW] = a[:, YAW].max()
    rows = np.linalg.norm(a[:, 3:], axis=1)
    if np.any(rows > 1e-7):
        scale[3:] = rows.sum() / np.count_nonzero(rows > 1e-7)
    for j in range(6):
        if scale[j] > 1e-7:
            a[:, j] /= scale[j]
    a[np.abs(a) < SMALL_ENTRY] = 0.0
    return a


def sih_quad_wrench_matrix(thrust_max: float, torque_max: float, arm_roll: float, arm_pitch: float) -> np.ndarray:
    """SIH's quadrotor (SIH_VEHICLE_TYPE 0): wrench [N m; N] (6 x 4, FRD) per unit motor command.

    Every rotor gives ``thrust_max u`` along -z; roll and pitch arms are the rotors' lateral and longitudinal
    offsets; rotors 0 and 1 turn so that their drag torque is +yaw, 2 and 3 -yaw (PX4's quad-X numbering).
    """
    w = np.zeros((6, 4))
    w[ROLL] = arm_roll * thrust_max * np.array([-1.0, 1.0, 1.0, -1.0])
    w[PITCH] = arm_pitch * thrust_max * np.array([1.0, -1.0, 1.0, -1.0])
    w[YAW] = torque_max * np.array([1.0, 1.0, -1.0, -1.0])
    w[THRUST_Z] = -thrust_max
    return w


def _desaturate(u: np.ndarray, direction: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                increase_only: bool = False) -> None:
    """Move ``u`` along ``direction`` to bring it back into [lo, hi] as far as the violations allow (in place)."""
    for half in (1.0, 0.5):
        k_lo = k_hi = 0.0
        for ui, di, li, hi_i in zip(u, direction, lo, hi):
            if abs(di) < WEAK_ACTUATOR:
                continue
            bound = li if ui < li else hi_i if ui > hi_i else None
            if bound is not None:
                k = (bound - ui) / di
                k_lo, k_hi = min(k_lo, k), max(k_hi, k)
        gain = k_lo + k_hi
        if half == 1.0 and increase_only and gain < 0.0:
            return
        u += half * gain * direction


@dataclass(frozen=True)
class ActuatorMap:
    """PX4's allocation ``allocation`` (n x 6) and the simulator's wrench per motor ``wrench`` (6 x n).

    ``gain = wrench @ allocation`` (6 x 6) is the physical wrench [N m, N] per unit normalised setpoint.
    """

    allocation: np.ndarray
    wrench: np.ndarray

    def __post_init__(self):
        gain = self.torque_gain
        singular = abs(np.linalg.det(gain)) < 1e-12          # refused by actuator_map_from_parameters
        object.__setattr__(self, "_torque_inverse", np.full((3, 3), np.nan) if singular else np.linalg.inv(gain))

    @property
    def gain(self) -> np.ndarray:
        return self.wrench @ self.allocation

    def describe(self) -> str:
        """One line: N m per unit normalised torque on each axis, and the collective thrust at 1."""
        k = np.diag(self.torque_gain)
        return (f"{k[0]:.3f}/{k[1]:.3f}/{k[2]:.3f} N m per unit normalised roll/pitch/yaw torque, "
                f"{self.thrust_max:.1f} N collective at 1")

    @property
    def torque_gain(self) -> np.ndarray:
        """N m per unit normalised torque (3 x 3; diagonal for a symmetric quad)."""
        return self.gain[:3, :3]

    @property
    def thrust_max(self) -> float:
        """Collective thrust [N] at normalised collective 1 (all motors at 1)."""
        return float(-self.wrench[THRUST_Z].sum())

    def torque_to_normalised(self, tau_nm) -> np.ndarray:
        """Normalised torque (vehicle_torque_setpoint.xyz, unclipped) for body torque [N m, FRD]."""
        return self._torque_inverse @ np.asarray(tau_nm, dtype=float)

    def normalised_to_torque(self, u) -> np.ndarray:
        """Body torque [N m, FRD] of normalised torque ``u`` on the unsaturated set."""
        return self.torque_gain @ np.asarray(u, dtype=float)

    def thrust_to_normalised(self, thrust_newton: float) -> float:
        """Normalised collective c in [0, 1] (vehicle_thrust_setpoint.xyz[2] = -c) for thrust [N]."""
        return float(min(max(thrust_newton / self.thrust_max, 0.0), 1.0))

    def normalised_to_thrust(self, u: float) -> float:
        """Collective thrust [N] of normalised collective ``u`` (clipped to [0, 1])."""
        return float(min(max(u, 0.0), 1.0)) * self.thrust_max

    def hover_fraction(self, mass: float, gravity: float = 9.81) -> float:
        """Normalised collective that carries ``mass`` [kg]."""
        return mass * gravity / self.thrust_max

    def max_torque(self, collective: float | None = None) -> np.ndarray:
        """Largest |torque| [N m] per axis with motors in [0, 1]; with ``collective`` given, without changing it."""
        if collective is None:
            return np.clip(self.wrench[:3], 0.0, None).sum(axis=1)
        room = min(collective, 1.0 - collective)
        return room * np.abs(self.wrench[:3]).sum(axis=1)

    def motor_commands(self, u_torque, u_thrust: float) -> np.ndarray:
        """Motor commands 0..1 of normalised torque and collective, as PX4's allocator with MC_AIRMODE = 0.

        Roll, pitch and collective first; the collective is only ever lowered, then roll and pitch give way; yaw
        is added last and reduced to fit (with 15 % headroom above full), the collective lowered again; clipped.
        """
        a = self.allocation
        tau = np.asarray(u_torque, dtype=float)
        lo, hi = np.zeros(a.shape[0]), np.ones(a.shape[0])
        u = a[:, ROLL] * tau[0] + a[:, PITCH] * tau[1] - a[:, THRUST_Z] * u_thrust
        _desaturate(u, a[:, THRUST_Z], lo, hi, increase_only=True)
        _desaturate(u, a[:, ROLL], lo, hi)
        _desaturate(u, a[:, PITCH], lo, hi)
        u += a[:, YAW] * tau[2]
        _desaturate(u, a[:, YAW], lo, hi + YAW_HEADROOM * (hi - lo))
        _desaturate(u, a[:, THRUST_Z], lo, hi, increase_only=True)
        return np.clip(u, lo, hi)

    def wrench_from_motors(self, commands) -> tuple[float, np.ndarray]:
        """Collective thrust [N, along body -z] and body torque [N m, FRD] of motor commands (steady state)."""
        w = self.wrench @ np.clip(np.asarray(commands, dtype=float), 0.0, 1.0)
        return float(-w[THRUST_Z]), w[:3].copy()


def _number(params: Mapping[str, float], name: str) -> float:
    if name not in params:
        if name in OPTIONAL:
            return OPTIONAL[name]
        raise ValueError(f"actuator map: parameter {name} missing")
    try:
        value = float(params[name])
    except (TypeError, ValueError):
        raise ValueError(f"actuator map: parameter {name} is not a number: {params[name]!r}") from None
    if not np.isfinite(value):
        raise ValueError(f"actuator map: parameter {name} is not finite: {value!r}")
    return value


def _require(ok: bool, name: str, value: float, allowed: str) -> None:
    if not ok:
        raise ValueError(f"actuator map: parameter {name} = {value:g}, allowed {allowed}")


def actuator_map_from_parameters(params: Mapping[str, float]) -> ActuatorMap:
    """The map of PX4's parameters (names in ``PARAMETERS``) for SIH's quadrotor; ValueError naming a bad one."""
    airframe = _number(params, "CA_AIRFRAME")
    _require(airframe == 0, "CA_AIRFRAME", airframe, "0 (multirotor)")
    count = _number(params, "CA_ROTOR_COUNT")
    _require(count == ROTORS_SIH_QUAD, "CA_ROTOR_COUNT", count, f"{ROTORS_SIH_QUAD} (SIH quadrotor)")
    airmode = _number(params, "MC_AIRMODE")
    _require(airmode == 0, "MC_AIRMODE", airmode, "0 (the modelled desaturation)")
    factor = _number(params, "THR_MDL_FAC")
    _require(factor == 0, "THR_MDL_FAC", factor, "0 (SIH's thrust is linear in the command)")
    vehicle = _number(params, "SIH_VEHICLE_TYPE")
    _require(vehicle == 0, "SIH_VEHICLE_TYPE", vehicle, "0 (quadrotor)")
    rotors = []
    for i in range(ROTORS_SIH_QUAD):
        v = {f: _number(params, f"CA_ROTOR{i}_{f}") for f in ROTOR_FIELDS}
        _require(v["CT"] > 0, f"CA_ROTOR{i}_CT", v["CT"], "> 0")
        _require(0 < abs(v["KM"]) <= 1, f"CA_ROTOR{i}_KM", v["KM"], "0 < |KM| <= 1")
        _require(np.hypot(v["AX"], v["AY"]) < 1e-6 and v["AZ"] < 0, f"CA_ROTOR{i}_AZ", v["AZ"],
                 "< 0 with AX = AY = 0 (an upward rotor, as SIH models)")
        rotors.append(Rotor((v["PX"], v["PY"], v["PZ"]), (v["AX"], v["AY"], v["AZ"]), v["CT"], v["KM"]))
    sih = {}
    for name in SIH_FIELDS[1:]:
        sih[name] = _number(params, name)
        _require(sih[name] > 0, name, sih[name], "> 0")
    allocation = normalised_allocation(rotor_effectiveness(rotors))
    wrench = sih_quad_wrench_matrix(sih["SIH_T_MAX"], sih["SIH_Q_MAX"], sih["SIH_L_ROLL"], sih["SIH_L_PITCH"])
    result = ActuatorMap(allocation, wrench)
    if abs(np.linalg.det(result.torque_gain)) < 1e-12:
        raise ValueError("actuator map: CA_ROTORn_* and SIH's rotors do not give three independent torques")
    return result


SIH_QUADX = {"CA_AIRFRAME": 0, "CA_ROTOR_COUNT": 4,
             "CA_ROTOR0_PX": 1.0, "CA_ROTOR0_PY": 1.0, "CA_ROTOR0_CT": 6.5, "CA_ROTOR0_KM": 0.05,
             "CA_ROTOR1_PX": -1.0, "CA_ROTOR1_PY": -1.0, "CA_ROTOR1_CT": 6.5, "CA_ROTOR1_KM": 0.05,
             "CA_ROTOR2_PX": 1.0, "CA_ROTOR2_PY": -1.0, "CA_ROTOR2_CT": 6.5, "CA_ROTOR2_KM": -0.05,
             "CA_ROTOR3_PX": -1.0, "CA_ROTOR3_PY": 1.0, "CA_ROTOR3_CT": 6.5, "CA_ROTOR3_KM": -0.05,
             "SIH_VEHICLE_TYPE": 0, "SIH_T_MAX": 5.0, "SIH_Q_MAX": 0.1, "SIH_L_ROLL": 0.2, "SIH_L_PITCH": 0.2}
"""PX4's values for airframe 10040_sihsim_quadx (the airframe file over the parameter defaults)."""
