"""The PX4 parameters the mock honours: names, types, defaults of PX4 SITL's SIH quad, ranges.

The defaults are those real PX4 SITL (sihsim_quadx) reports (tests/data/px4_*.json "params");
MPC_THR_HOVER starts at the vehicle's hover command (PX4's hover-thrust estimator converges there).

Values are Python floats or ints; MAVLink encoding (INT32 byte-copied into the float
field) lives in ``sitl_mock.autopilot.mavlink_io``.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, replace

from sitl_mock.physics.vehicle import Vehicle

INT32, REAL32 = 6, 9


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (<= 16 chars), MAVLink type (6 INT32, 9 REAL32), default, range."""

    name: str
    kind: int
    default: float
    lo: float
    hi: float


_SPECS = (
    ("COM_OF_LOSS_T", REAL32, 1.0, 0.0, 60.0),
    ("COM_OBL_RC_ACT", INT32, 0, 0, 7),
    ("COM_DISARM_LAND", REAL32, 2.0, -1.0, 20.0),
    ("COM_DISARM_PRFLT", REAL32, 10.0, -1.0, 30.0),
    ("COM_SPOOLUP_TIME", REAL32, 1.0, 0.0, 30.0),
    ("MAV_SYS_ID", INT32, 1, 1, 250),
    ("MAV_COMP_ID", INT32, 1, 1, 250),
    ("MAV_TYPE", INT32, 2, 0, 40),
    ("MPC_THR_HOVER", REAL32, 0.5, 0.1, 0.8),
    ("MPC_THR_MIN", REAL32, 0.12, 0.05, 0.5),
    ("MPC_THR_MAX", REAL32, 1.0, 0.0, 1.0),
    ("MPC_MANTHR_MIN", REAL32, 0.08, 0.0, 1.0),
    ("MPC_LAND_SPEED", REAL32, 0.7, 0.6, 10.0),
    ("MPC_LAND_ALT2", REAL32, 5.0, 0.0, 122.0),
    ("MPC_TKO_SPEED", REAL32, 1.5, 1.0, 5.0),
    ("MPC_XY_CRUISE", REAL32, 5.0, 3.0, 20.0),
    ("MPC_XY_VEL_MAX", REAL32, 12.0, 0.0, 20.0),
    ("MPC_Z_VEL_MAX_UP", REAL32, 3.0, 0.5, 8.0),
    ("MPC_Z_VEL_MAX_DN", REAL32, 1.5, 0.5, 4.0),
    ("MPC_Z_V_AUTO_DN", REAL32, 1.5, 0.5, 4.0),
    ("MPC_TILTMAX_AIR", REAL32, 45.0, 20.0, 89.0),
    ("MPC_XY_P", REAL32, 0.95, 0.0, 2.0),
    ("MPC_Z_P", REAL32, 1.0, 0.1, 1.5),
    ("MPC_XY_VEL_P_ACC", REAL32, 1.8, 1.2, 5.0),
    ("MPC_XY_VEL_I_ACC", REAL32, 0.4, 0.0, 60.0),
    ("MPC_XY_VEL_D_ACC", REAL32, 0.2, 0.1, 2.0),
    ("MPC_Z_VEL_P_ACC", REAL32, 4.0, 2.0, 15.0),
    ("MPC_Z_VEL_I_ACC", REAL32, 2.0, 0.2, 3.0),
    ("MPC_Z_VEL_D_ACC", REAL32, 0.0, 0.0, 2.0),
    ("MPC_LAND_ALT1", REAL32, 10.0, 0.0, 122.0),
    ("MPC_LAND_ALT3", REAL32, 1.0, 0.0, 122.0),
    ("MPC_LAND_CRWL", REAL32, 0.3, 0.1, 10.0),
    ("LNDMC_TRIG_TIME", REAL32, 1.0, 0.1, 10.0),
    ("IMU_GYRO_CUTOFF", REAL32, 40.0, 0.0, 1000.0),
    ("IMU_DGYRO_CUTOFF", REAL32, 30.0, 0.0, 1000.0),
    ("MIS_TAKEOFF_ALT", REAL32, 2.5, 0.0, 1000.0),
    ("RTL_RETURN_ALT", REAL32, 30.0, 0.0, 1000.0),
    ("MC_ROLL_P", REAL32, 6.5, 0.0, 12.0),
    ("MC_YAW_WEIGHT", REAL32, 0.4, 0.0, 1.0),
    ("MC_PITCH_P", REAL32, 6.5, 0.0, 12.0),
    ("MC_YAW_P", REAL32, 2.8, 0.0, 5.0),
    ("MC_ROLLRATE_MAX", REAL32, 220.0, 0.0, 1800.0),
    ("MC_PITCHRATE_MAX", REAL32, 220.0, 0.0, 1800.0),
    ("MC_YAWRATE_MAX", REAL32, 200.0, 0.0, 1800.0),
    ("MC_ROLLRATE_P", REAL32, 0.15, 0.01, 0.5),
    ("MC_ROLLRATE_I", REAL32, 0.2, 0.0, 10.0),
    ("MC_ROLLRATE_D", REAL32, 0.003, 0.0, 0.01),
    ("MC_ROLLRATE_FF", REAL32, 0.0, 0.0, 10.0),
    ("MC_ROLLRATE_K", REAL32, 1.0, 0.01, 5.0),
    ("MC_RR_INT_LIM", REAL32, 0.3, 0.0, 1.0),
    ("MC_PITCHRATE_P", REAL32, 0.15, 0.01, 0.6),
    ("MC_PITCHRATE_I", REAL32, 0.2, 0.0, 10.0),
    ("MC_PITCHRATE_D", REAL32, 0.003, 0.0, 0.01),
    ("MC_PITCHRATE_FF", REAL32, 0.0, 0.0, 10.0),
    ("MC_PITCHRATE_K", REAL32, 1.0, 0.01, 5.0),
    ("MC_PR_INT_LIM", REAL32, 0.3, 0.0, 1.0),
    ("MC_YAWRATE_P", REAL32, 0.2, 0.0, 0.6),
    ("MC_YAWRATE_I", REAL32, 0.1, 0.0, 10.0),
    ("MC_YAWRATE_D", REAL32, 0.0, 0.0, 0.01),
    ("MC_YAWRATE_FF", REAL32, 0.0, 0.0, 10.0),
    ("MC_YAWRATE_K", REAL32, 1.0, 0.0, 5.0),
    ("MC_YR_INT_LIM", REAL32, 0.3, 0.0, 1.0),
    ("MC_YAW_TQ_CUTOFF", REAL32, 2.0, 0.0, 10.0),
    ("SIH_MASS", REAL32, 1.0, 0.05, 100.0),
    ("SIH_IXX", REAL32, 0.025, 1e-5, 100.0),
    ("SIH_IYY", REAL32, 0.025, 1e-5, 100.0),
    ("SIH_IZZ", REAL32, 0.030, 1e-5, 100.0),
    ("SIH_T_MAX", REAL32, 5.0, 0.1, 1000.0),
    ("SIH_Q_MAX", REAL32, 0.1, 0.0, 100.0),
    ("SIH_L_ROLL", REAL32, 0.2, 0.01, 10.0),
    ("SIH_L_PITCH", REAL32, 0.2, 0.01, 10.0),
    ("SIH_KDV", REAL32, 1.0, 0.0, 100.0),
    ("SIH_KDW", REAL32, 0.025, 0.0, 10.0),
    ("SIH_T_TAU", REAL32, 0.05, 0.0, 1.0),
    ("SIH_LOC_LAT0", REAL32, 47.397742, -90.0, 90.0),
    ("SIH_LOC_LON0", REAL32, 8.545594, -180.0, 180.0),
    ("SIH_LOC_H0", REAL32, 489.4, -420.0, 8848.0),
)
# PX4's control allocation geometry of sihsim_quadx (its airframe file; PX4's defaults PZ 0, CT 6.5, KM 0.05,
# axis (0, 0, -1)).
_ROTORS = ((1.0, 1.0, 0.05), (-1.0, -1.0, 0.05), (1.0, -1.0, -0.05), (-1.0, 1.0, -0.05))
_SPECS += (("CA_AIRFRAME", INT32, 0, 0, 15), ("CA_ROTOR_COUNT", INT32, len(_ROTORS), 0, 12),
           ("MC_AIRMODE", INT32, 0, 0, 2), ("THR_MDL_FAC", REAL32, 0.0, 0.0, 1.0),
           ("SIH_VEHICLE_TYPE", INT32, 0, 0, 3)) + tuple(
    spec for i, (px, py, km) in enumerate(_ROTORS) for spec in (
        (f"CA_ROTOR{i}_PX", REAL32, px, -100.0, 100.0), (f"CA_ROTOR{i}_PY", REAL32, py, -100.0, 100.0),
        (f"CA_ROTOR{i}_PZ", REAL32, 0.0, -100.0, 100.0), (f"CA_ROTOR{i}_KM", REAL32, km, -1.0, 1.0),
        (f"CA_ROTOR{i}_CT", REAL32, 6.5, 0.0, 100.0), (f"CA_ROTOR{i}_AX", REAL32, 0.0, -100.0, 100.0),
        (f"CA_ROTOR{i}_AY", REAL32, 0.0, -100.0, 100.0), (f"CA_ROTOR{i}_AZ", REAL32, -1.0, -100.0, 100.0)))
SPECS = tuple(ParamSpec(*s) for s in _SPECS)
SIH_PARAMS = ("SIH_MASS", "SIH_IXX", "SIH_IYY", "SIH_IZZ", "SIH_T_MAX", "SIH_Q_MAX", "SIH_L_ROLL",
              "SIH_L_PITCH", "SIH_KDV", "SIH_KDW", "SIH_T_TAU")


def vehicle_values(vehicle: Vehicle) -> dict[str, float]:
    """SIH_* parameter values of a vehicle (and the hover thrust it implies)."""
    b, r, a = vehicle.body, vehicle.rotors, vehicle.aero
    return {"SIH_MASS": b.mass, "SIH_IXX": b.inertia[0], "SIH_IYY": b.inertia[1],
            "SIH_IZZ": b.inertia[2], "SIH_T_MAX": r.thrust_max, "SIH_Q_MAX": r.torque_max,
            "SIH_L_ROLL": r.arm_roll, "SIH_L_PITCH": r.arm_pitch, "SIH_KDV": a.linear_drag,
            "SIH_KDW": a.angular_damping, "SIH_T_TAU": r.time_constant,
            "MPC_THR_HOVER": round(vehicle.hover_command(), 4)}


def vehicle_from_values(vehicle: Vehicle, values: dict[str, float]) -> Vehicle:
    """``vehicle`` with the SIH_* values of ``values``."""
    v = values
    return replace(
        vehicle,
        body=replace(vehicle.body, mass=v["SIH_MASS"], inertia=(v["SIH_IXX"], v["SIH_IYY"], v["SIH_IZZ"])),
        rotors=replace(vehicle.rotors, thrust_max=v["SIH_T_MAX"], torque_max=v["SIH_Q_MAX"],
                       arm_roll=v["SIH_L_ROLL"], arm_pitch=v["SIH_L_PITCH"], time_constant=v["SIH_T_TAU"]),
        aero=replace(vehicle.aero, linear_drag=v["SIH_KDV"], angular_damping=v["SIH_KDW"]))


class Parameters:
    """Parameter table in PX4 order (alphabetical); ``set`` validates type and range."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self.specs = {s.name: s for s in sorted(SPECS, key=lambda s: s.name)}
        self.names = list(self.specs)
        self.values: dict[str, float] = {n: self._coerce(s, s.default) for n, s in self.specs.items()}
        self.version = 0
        for name, value in (overrides or {}).items():
            self.values[name] = self._coerce(self.specs[name], value)

    @staticmethod
    def _coerce(spec: ParamSpec, value: float) -> float:
        return int(round(value)) if spec.kind == INT32 else float(value)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def __contains__(self, name: str) -> bool:
        return name in self.specs

    def index(self, name: str) -> int:
        return self.names.index(name)

    def set(self, name: str, value: float, kind: int) -> bool:
        """Set ``name``; False (unchanged) on unknown name, type mismatch, NaN or out of range."""
        spec = self.specs.get(name)
        if spec is None or kind != spec.kind or value != value:
            return False
        value = self._coerce(spec, value)
        if not spec.lo <= value <= spec.hi:
            return False
        if self.values[name] != value:
            self.values[name] = value
            self.version += 1
        return True

    def hash(self) -> int:
        """CRC32 over names and values (cf. PX4's _HASH_CHECK)."""
        crc = 0
        for name in self.names:
            crc = zlib.crc32(f"{name}={self.values[name]!r}".encode(), crc)
        return crc & 0xFFFFFFFF
