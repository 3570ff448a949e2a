"""A small PX4-like flight stack: commander, failsafe, land detector and controllers.

Pure: no sockets, no wall clock. ``FlightStack.step(now, dt, x, distance)`` takes the
simulation time [s], the control period [s], PX4's estimate of the state
(``sitl_mock.physics.plant`` layout, from ``sitl_mock.autopilot.estimator``) and the range finder's distance
to the ground [m], and returns the four rotor commands (0..1). Commands return MAVLink MAV_RESULT codes;
status texts and state changes are queued in ``events``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20.common import MAV_RESULT_ACCEPTED as ACCEPTED
from pymavlink.dialects.v20.common import MAV_RESULT_DENIED as DENIED  # noqa: F401  (the codes the commander answers)
from pymavlink.dialects.v20.common import MAV_RESULT_FAILED as FAILED  # noqa: F401
from pymavlink.dialects.v20.common import MAV_RESULT_TEMPORARILY_REJECTED as TEMPORARILY_REJECTED
from pymavlink.dialects.v20.common import MAV_RESULT_UNSUPPORTED as UNSUPPORTED

from companion.control import actuator_map
from companion.control.mrp import mrp_to_quat, quat_to_euler
from companion.mavlink.px4 import Mode
from sitl_mock.autopilot import control
from sitl_mock.autopilot.params import Parameters

FORCE_MAGIC = 21196
ON_GROUND, IN_AIR, TAKEOFF_STATE, LANDING_STATE = 1, 2, 3, 4
SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6
BOOT_CHECKS_TIME = 3.0
LAND_ROT_MAX = math.radians(20.0)   # LNDMC_ROT_MAX
LAND_VZ_MAX = 0.25                  # LNDMC_Z_VEL_MAX, m/s
LAND_XY_VEL_MAX = 1.5               # LNDMC_XY_VEL_MAX, m/s
LAND_CLOSE_TO_GROUND = 1.0          # m of range-finder distance (DIST_FROM_GROUND_THRESHOLD)
LAND_WIDEN = 2.5                    # thresholds widen by this once maybe landed
DESCENT_VZ_THRESHOLD = 0.1          # m/s down of the velocity setpoint that counts as a descent
# Modes the vehicle cannot arm in (or that only make sense armed): after a disarm PX4 returns
# to the last user mode that is not one of them (UserModeIntention::onDisarm).
PREVENT_ARMING = ("LAND", "RTL", "TAKEOFF")
MULTIROTOR_TYPES = (2, 3, 4, 13, 14, 15)


def mode_from_px4(main: int, sub: int) -> Mode | None:
    """The mode of a PX4 (main, sub) custom mode, or None if the mock cannot fly it."""
    if main == 4 and sub in (3, 4):
        return Mode.HOLD
    for mode in Mode:
        if mode.value == (main, sub) or (main != 4 and mode.value[0] == main):
            return mode
    return None


FALLBACKS = {0: Mode.POSCTL, 1: Mode.POSCTL, 2: Mode.POSCTL, 3: Mode.RTL, 4: Mode.LAND, 5: Mode.HOLD}
# Offboard levels (OffboardControlMode's flags) -> the setpoint kind the flight stack flies.
LEVEL_KINDS = {"position": "position", "velocity": "position", "acceleration": "position", "attitude": "attitude",
               "body_rate": "rates", "thrust_and_torque": "torque"}
KIND_LEVELS = {"position": "position", "attitude": "attitude", "rates": "body_rate", "torque": "thrust_and_torque"}


@dataclass
class OffboardSetpoint:
    """Last offboard setpoint: kind 'rates' | 'attitude' | 'position' | 'torque', NED/FRD, SI units; torque
    and thrust_body normalised (PX4's vehicle_torque_setpoint, vehicle_thrust_setpoint)."""

    kind: str = ""
    rates: np.ndarray = None
    q: np.ndarray = None
    thrust: float = 0.0
    yaw_rate: float = math.nan
    position: np.ndarray = None
    velocity: np.ndarray = None
    acceleration: np.ndarray = None
    yaw: float = math.nan
    torque: np.ndarray = None
    thrust_body: np.ndarray = None
    level: str = ""


class FlightStack:
    """Commander + navigator + controllers of one vehicle."""

    def __init__(self, params: Parameters, home=(0.0, 0.0, 0.0), boot_checks_time: float = BOOT_CHECKS_TIME,
                 rc: bool = True):
        self.params = params
        self.rc = rc                    # False: PX4 2026-05 without RC, a failsafe to a manual mode takes Return
        self.boot_checks_time = boot_checks_time
        self.events: list[tuple[int, str]] = []
        self.armed = False
        self.terminated = False
        self.user_mode = Mode.HOLD
        self.nav_state = Mode.HOLD
        self.failsafe = False
        self.landed = True
        self.maybe_landed = True
        self.ground_contact = True
        self.have_taken_off = False
        self.landed_since = 0.0
        self._since = {"ground_contact": -math.inf, "maybe_landed": -math.inf, "landed": -math.inf}
        self.mode_after_disarm = Mode.HOLD
        self.distance = math.nan
        self.arm_time = 0.0
        self.home = np.array(home, dtype=float)
        self.offboard = OffboardSetpoint(rates=np.zeros(3), q=np.array([1.0, 0, 0, 0]),
                                         position=np.full(3, math.nan), velocity=np.full(3, math.nan),
                                         acceleration=np.full(3, math.nan), torque=np.zeros(3),
                                         thrust_body=np.zeros(3))
        self._allocation = None
        self._allocation_version = -1
        self.last_signal = -math.inf
        self.pos_ctl = control.PositionControl()
        self.rate_state = np.zeros(control.STATE_SIZE)
        self._gains_version = -1
        self.rate_gains = np.zeros(control.RATE_GAIN_SIZE)
        self.rate_sp = np.zeros(3)
        self.q_sp = np.array([1.0, 0, 0, 0])
        self.thrust_sp = 0.0
        self.hold_point = np.zeros(3)
        self.hold_yaw = 0.0
        self.rtl_phase = ""
        self.takeoff_z = math.nan
        self.position_controlled = False
        self.now = 0.0
        self._x = None

    # ---------------------------------------------------------------- inputs

    def note(self, severity: int, text: str) -> None:
        self.events.append((severity, text))

    def signal_ok(self, now: float) -> bool:
        """Offboard 'proof of life' received within COM_OF_LOSS_T."""
        return now - self.last_signal <= self.params["COM_OF_LOSS_T"]

    def attitude_target(self, now: float, type_mask: int, q, rates, thrust: float, thrust_body) -> bool:
        """SET_ATTITUDE_TARGET as PX4 handles it; True if it counted as an offboard signal."""
        use_attitude = not type_mask & 128
        use_rates = not type_mask & 1 and not type_mask & 2
        if not (use_attitude or use_rates):
            return False
        collective = 0.0
        if self.params["MAV_TYPE"] in MULTIROTOR_TYPES:
            collective = float(thrust)
        if type_mask & 64:
            collective = 0.0
        sp = self.offboard
        if use_attitude:
            qv = np.asarray(q, dtype=float)
            n = float(np.sqrt(qv @ qv))
            if not np.isfinite(n) or n < 1e-6:
                return False
            if type_mask & 32 and thrust_body is not None:
                collective = -float(thrust_body[2])
            sp.kind = "attitude"
            sp.q = qv / n
            sp.yaw_rate = math.nan if type_mask & 4 else float(rates[2])
        else:
            if not (math.isfinite(rates[0]) and math.isfinite(rates[1])):
                return False
            sp.kind = "rates"
            sp.rates = np.array((rates[0], rates[1], math.nan if type_mask & 4 else rates[2]), dtype=float)
        sp.thrust = min(max(collective, 0.0), 1.0) if math.isfinite(collective) else 0.0
        sp.level = KIND_LEVELS[sp.kind]
        self.last_signal = now
        return True

    @property
    def offboard_level(self) -> str | None:
        """The offboard level flown (an OffboardControlMode flag name), None before any setpoint."""
        return self.offboard.level or None

    def offboard_mode(self, now: float, level: str | None) -> bool:
        """OffboardControlMode (Zenoh) with ``level`` its first flag set; True if it counted as a signal."""
        kind = LEVEL_KINDS.get(level)
        if kind is None:
            return False
        self.offboard.kind = kind
        self.offboard.level = level
        self.last_signal = now
        return True

    def rates_setpoint(self, rates, thrust_body) -> None:
        """vehicle_rates_setpoint: body rates [rad/s] FRD (NaN yaw: none), normalised thrust vector FRD."""
        sp = self.offboard
        sp.rates = np.array(rates, dtype=float)
        collective = -float(thrust_body[2])
        sp.thrust = min(max(collective, 0.0), 1.0) if math.isfinite(collective) else 0.0

    def thrust_torque_setpoint(self, thrust_body=None, torque=None) -> None:
        """vehicle_thrust_setpoint / vehicle_torque_setpoint: normalised thrust vector and torque, FRD."""
        sp = self.offboard
        for name, value in (("thrust_body", thrust_body), ("torque", torque)):
            if value is not None:
                v = np.array(value, dtype=float)
                setattr(sp, name, np.where(np.isfinite(v), v, 0.0))

    def trajectory_setpoint(self, pos, vel, acc, yaw: float, yaw_rate: float) -> None:
        """trajectory_setpoint: NED position [m], velocity [m/s], acceleration [m/s^2], yaw [rad], yaw rate
        [rad/s]; NaN: not controlled."""
        sp = self.offboard
        sp.position, sp.velocity, sp.acceleration = (np.array(v, dtype=float) for v in (pos, vel, acc))
        sp.yaw, sp.yaw_rate = float(yaw), float(yaw_rate)

    def position_target(self, now: float, type_mask: int, frame: int, pos, vel, acc, yaw, yaw_rate) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED); True if it counted as a signal."""
        if frame != 1:
            return False
        use_pos = (type_mask & 7) != 7
        use_vel = (type_mask & 56) != 56
        use_acc = (type_mask & 448) != 448
        if not (use_pos or use_vel or use_acc):
            return False
        sp = self.offboard
        sp.kind = "position"
        sp.position = np.array([pos[i] if not type_mask & (1 << i) else math.nan for i in range(3)], dtype=float)
        sp.velocity = np.array([vel[i] if not type_mask & (8 << i) else math.nan for i in range(3)], dtype=float)
        sp.acceleration = np.array([acc[i] if not type_mask & (64 << i) else math.nan for i in range(3)],
                                   dtype=float)
        sp.yaw = float(yaw) if not type_mask & 1024 else math.nan
        sp.yaw_rate = float(yaw_rate) if not type_mask & 2048 else math.nan
        sp.level = "position"
        self.last_signal = now
        return True

    def can_arm(self, now: float) -> bool:
        if now < self.boot_checks_time or self.terminated:
            return False
        if self.user_mode is Mode.OFFBOARD:
            return self.signal_ok(now)
        return self.user_mode not in (Mode.LAND, Mode.RTL)

    def command_arm(self, now: float, param1: float, param2: float) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM."""
        request = round(param1) if math.isfinite(param1) else -1
        forced = round(param2) == FORCE_MAGIC if math.isfinite(param2) else False
        if request not in (0, 1):
            self.note(SEV_CRITICAL, "Unsupported ARM_DISARM param")
            return UNSUPPORTED
        if request == 1:
            if self.armed:
                return ACCEPTED
            if not self.can_arm(now):
                self.note(SEV_CRITICAL, "Arming denied: Resolve system health failures first")
                return TEMPORARILY_REJECTED
            self._arm(now)
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not self.landed and not forced:
            self.note(SEV_CRITICAL, "Disarming denied: not landed")
            return TEMPORARILY_REJECTED
        self._disarm("external command" + (" (forced)" if forced else ""))
        return ACCEPTED

    def command_mode(self, now: float, mode: Mode | None) -> int:
        """A mode change request (DO_SET_MODE / SET_MODE / NAV_* commands)."""
        if mode is None:
            self.note(SEV_CRITICAL, "Switching to this mode is not supported by sitl_mock")
            return TEMPORARILY_REJECTED
        if self.armed and mode is Mode.OFFBOARD and not self.signal_ok(now):
            self.note(SEV_CRITICAL, "Switching to Offboard is currently not possible")
            return TEMPORARILY_REJECTED
        if mode is Mode.TAKEOFF:
            self.takeoff_z = math.nan
        self._set_user_mode(mode, now)
        return ACCEPTED

    def command_takeoff(self, now: float, altitude_amsl: float, origin_alt: float) -> int:
        """MAV_CMD_NAV_TAKEOFF: param7 = AMSL altitude [m] (NaN/0: MIS_TAKEOFF_ALT above home)."""
        if math.isfinite(altitude_amsl) and altitude_amsl != 0.0:
            self.takeoff_z = -(altitude_amsl - origin_alt)
        else:
            self.takeoff_z = math.nan
        self._set_user_mode(Mode.TAKEOFF, now)
        return ACCEPTED

    # ---------------------------------------------------------------- state

    def _arm(self, now: float) -> None:
        self.armed = True
        self.arm_time = now
        self.have_taken_off = False
        self.landed_since = now
        self.rate_state[:] = 0.0
        self.pos_ctl.reset()
        if self._x is not None and self.landed:
            self.home = self._x[1:4].copy()
        self.note(SEV_INFO, "Armed by external command")

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.failsafe = False
        self.user_mode = self.mode_after_disarm
        self._set_nav(self.user_mode)
        self.note(SEV_INFO, f"Disarmed by {reason}")

    def _set_user_mode(self, mode: Mode, now: float) -> None:
        self.user_mode = mode
        if mode.name not in PREVENT_ARMING:
            self.mode_after_disarm = mode
        if self.failsafe:
            self.failsafe = False
            self.note(SEV_INFO, "Failsafe deactivated")
        self._set_nav(mode)

    def _set_nav(self, mode: Mode) -> None:
        if mode is self.nav_state and mode is not Mode.TAKEOFF:
            return
        self.nav_state = mode
        if self._x is not None:
            self.hold_point = self._x[1:4].copy()
            self.hold_yaw = self._yaw()
            if not self.landed:
                v = self._x[4:7]
                self.hold_point[:2] += v[:2] * np.abs(v[:2]) / (2.0 * 3.0)
        if mode is Mode.RTL:
            self.rtl_phase = "climb"
        if mode is Mode.TAKEOFF:
            base = self.home[2] if self.landed or self._x is None else self._x[3]
            if math.isnan(self.takeoff_z):
                self.takeoff_z = base - self.params["MIS_TAKEOFF_ALT"]

    def _yaw(self) -> float:
        return float(quat_to_euler(mrp_to_quat(self._x[7:10]))[2])

    @property
    def landed_state(self) -> int:
        if self.landed:
            return ON_GROUND
        if self.nav_state is Mode.TAKEOFF:
            return TAKEOFF_STATE
        if self.nav_state is Mode.LAND or (self.nav_state is Mode.RTL and self.rtl_phase == "descend"):
            return LANDING_STATE
        return IN_AIR

    @property
    def custom_mode(self) -> int:
        return self.nav_state.custom_mode

    @property
    def base_mode(self) -> int:
        flags = 1
        if self.armed:
            flags |= 128
        if self.nav_state in (Mode.HOLD, Mode.LAND, Mode.RTL, Mode.TAKEOFF):
            flags |= 4 | 8 | 16
        elif self.nav_state is Mode.POSCTL:
            flags |= 64 | 16
        elif self.nav_state is Mode.OFFBOARD and self.offboard.kind in ("attitude", "position"):
            flags |= 16
        return flags

    def system_status(self, now: float) -> int:
        if self.terminated:
            return 8
        if self.armed:
            return 5 if self.failsafe else 4
        return 3 if self.can_arm(now) else 0

    # ---------------------------------------------------------------- loop

    def step(self, now: float, dt: float, x: np.ndarray, distance: float = math.nan) -> np.ndarray:
        """Rotor commands (0..1) for the next ``dt`` [s] from PX4's estimate ``x`` at ``now`` and the
        range finder's ``distance`` [m] to the ground (NaN: none)."""
        self.now = now
        self._x = x
        self.distance = distance
        if self._gains_version != self.params.version:
            self.rate_gains = control.rate_gains(self.params)
            self._gains_version = self.params.version
        self._failsafe(now)
        if not self.armed:
            self.thrust_sp = 0.0
            self.rate_sp[:] = 0.0
            self.landed = self.maybe_landed = self.ground_contact = True
            for key in self._since:
                self._since[key] = -math.inf          # disarmed counts as landed for ever (PX4)
            return np.zeros(4)
        q = mrp_to_quat(x[7:10])
        omega = x[10:13]
        self.position_controlled = True
        descend_intent = False
        mode = self.nav_state
        idle = self.landed and mode in (Mode.HOLD, Mode.POSCTL, Mode.LAND, Mode.RTL)
        if idle:
            self.pos_ctl.reset()
            self.thrust_sp = 0.0
            self.rate_sp[:] = 0.0
            self.q_sp = q.copy()
        elif mode is Mode.OFFBOARD and self.offboard.kind == "torque":
            return self._torque_mode(now, x)
        elif mode is Mode.OFFBOARD and self.offboard.kind in ("rates", "attitude"):
            self.position_controlled = False
            sp = self.offboard
            self.thrust_sp = sp.thrust
            if sp.kind == "rates":
                self.rate_sp = sp.rates.copy()
            else:
                self.q_sp = sp.q
                self.rate_sp = self._attitude_rates(q, sp.q, sp.yaw_rate)
        else:
            descend_intent = self._position_mode(now, dt, x, q)
        u = control.rate_control(omega, self.rate_sp, self.thrust_sp, self.rate_gains, self.rate_state,
                                 self.landed or self.maybe_landed, dt)
        self._land_detector(now, x, self.thrust_sp, self.position_controlled and descend_intent,
                            self.position_controlled)
        self._auto_disarm(now)
        if not self.armed:
            return np.zeros(4)
        return u

    def _torque_mode(self, now: float, x) -> np.ndarray:
        """Offboard thrust_and_torque: PX4's rate controller off, the setpoints through its allocation."""
        sp = self.offboard
        self.position_controlled = False
        self.thrust_sp = min(max(-float(sp.thrust_body[2]), 0.0), 1.0)
        self.rate_sp[:] = math.nan
        self.rate_state[:] = 0.0
        u = self.allocation_commands(sp.thrust_body, sp.torque)
        self._land_detector(now, x, self.thrust_sp, False, False)
        self._auto_disarm(now)
        return u if self.armed else np.zeros(4)

    def allocation_commands(self, thrust_body, torque) -> np.ndarray:
        """Rotor commands (0..1) of PX4's control allocation for a normalised thrust vector and torque (FRD),
        on the CA_* rotor geometry of the parameters."""
        if self._allocation_version != self.params.version:
            self._allocation = actuator_map.actuator_map_from_parameters(self.params)
            self._allocation_version = self.params.version
        return self._allocation.motor_commands(torque, min(max(-float(thrust_body[2]), 0.0), 1.0))

    def _attitude_rates(self, q, q_sp, yaw_rate_ff):
        p = self.params
        gains = np.array((p["MC_ROLL_P"], p["MC_PITCH_P"], p["MC_YAW_P"]))
        rate_max = np.radians((p["MC_ROLLRATE_MAX"], p["MC_PITCHRATE_MAX"], p["MC_YAWRATE_MAX"]))
        return control.attitude_control(q, q_sp, gains, rate_max, yaw_rate_ff, p["MC_YAW_WEIGHT"])

    def _position_mode(self, now, dt, x, q) -> bool:
        """Position/velocity control of Hold, Position, Land, Return, Takeoff, offboard position."""
        p = self.params
        pos, vel = x[1:4], x[4:7]
        nan3 = np.full(3, math.nan)
        pos_sp, vel_ff, acc_ff = self.hold_point.copy(), nan3, nan3
        yaw_sp = self.hold_yaw
        xy_max, dn_max = p["MPC_XY_VEL_MAX"], p["MPC_Z_VEL_MAX_DN"]
        mode = self.nav_state
        land_speed = self._land_speed(pos)
        if mode is Mode.OFFBOARD:
            sp = self.offboard
            if sp.kind == "position":
                pos_sp, vel_ff, acc_ff = sp.position.copy(), sp.velocity.copy(), sp.acceleration.copy()
                if math.isfinite(sp.yaw):
                    yaw_sp = sp.yaw
                elif math.isfinite(sp.yaw_rate):
                    self.hold_yaw += sp.yaw_rate * dt
                    yaw_sp = self.hold_yaw
            else:
                vel_ff = np.zeros(3)
        elif mode is Mode.TAKEOFF:
            pos_sp[2] = max(self.takeoff_z, pos[2] - p["MPC_TKO_SPEED"])
            if abs(pos[2] - self.takeoff_z) < 0.2:
                self.hold_point = np.array((pos_sp[0], pos_sp[1], self.takeoff_z))
                self.note(SEV_INFO, "Takeoff complete")
                self._set_user_mode(Mode.HOLD, now)
                self.hold_point[2] = self.takeoff_z
        elif mode is Mode.LAND:
            pos_sp[2] = math.nan
            vel_ff = np.array((0.0, 0.0, land_speed))
        elif mode is Mode.RTL:
            return_z = min(self.home[2] - p["RTL_RETURN_ALT"], self.hold_point[2])
            if self.rtl_phase == "climb":
                pos_sp[2] = return_z
                if abs(pos[2] - return_z) < 0.5:
                    self.rtl_phase = "return"
            if self.rtl_phase == "return":
                pos_sp = np.array((self.home[0], self.home[1], return_z))
                xy_max = p["MPC_XY_CRUISE"]
                if np.hypot(*(pos[:2] - self.home[:2])) < 0.5:
                    self.rtl_phase = "descend"
            if self.rtl_phase == "descend":
                pos_sp = np.array((self.home[0], self.home[1], math.nan))
                vel_ff = np.array((0.0, 0.0, land_speed))
        thr = self.pos_ctl.update(p, pos, vel, pos_sp, vel_ff, acc_ff, xy_max, dn_max, dt, p["MPC_THR_HOVER"])
        self.q_sp = control.attitude_from_thrust(thr, yaw_sp)
        body_z = 2.0 * np.array((q[1] * q[3] + q[0] * q[2], q[2] * q[3] - q[0] * q[1],
                                 0.5 - q[1] * q[1] - q[2] * q[2]))
        self.thrust_sp = max(0.0, float(-thr @ body_z))
        if (self.ground_contact or self.maybe_landed) and not self.landed:
            self.thrust_sp = 0.0                # PX4's position control idles on ground contact
            self.pos_ctl.reset()
        self.rate_sp = self._attitude_rates(q, self.q_sp, math.nan)
        return bool(self.pos_ctl.velocity_sp[2] > DESCENT_VZ_THRESHOLD)

    def _land_speed(self, pos) -> float:
        """PX4's landing speed [m/s down] (FlightTaskAuto): MPC_LAND_SPEED below MPC_LAND_ALT2, MPC_Z_VEL_MAX_DN
        above MPC_LAND_ALT1, linear between; MPC_LAND_CRWL within MPC_LAND_ALT3 of the ground by range finder."""
        p = self.params
        height = self.distance if math.isfinite(self.distance) else self.home[2] - pos[2]
        lo, hi = p["MPC_LAND_ALT2"], p["MPC_LAND_ALT1"]
        share = min(max((height - lo) / (hi - lo), 0.0), 1.0) if hi > lo else float(height >= hi)
        speed = p["MPC_LAND_SPEED"] + share * (p["MPC_Z_VEL_MAX_DN"] - p["MPC_LAND_SPEED"])
        if math.isfinite(self.distance) and self.distance <= p["MPC_LAND_ALT3"]:
            speed = p["MPC_LAND_CRWL"]
        return speed

    def _failsafe(self, now: float) -> None:
        lost = self.armed and self.user_mode is Mode.OFFBOARD and not self.signal_ok(now)
        if lost and not self.failsafe:
            self.failsafe = True
            self.note(SEV_CRITICAL, "Failsafe activated")
            action = int(self.params["COM_OBL_RC_ACT"])
            if action in (6, 7):
                self.terminated = action == 6
                self._disarm("failsafe" if action == 7 else "flight termination")
                return
            fallback = FALLBACKS[action]
            self._set_nav(Mode.RTL if fallback is Mode.POSCTL and not self.rc else fallback)
        elif self.failsafe and not lost:
            self.failsafe = False
            self.note(SEV_INFO, "Failsafe deactivated")
            self._set_nav(self.user_mode)

    def _land_detector(self, now, x, thrust, descend_intent, position_controlled) -> None:
        """PX4's MulticopterLandDetector: ground contact, maybe landed and landed, each held for
        LNDMC_TRIG_TIME (a third of it times 3, as with a range finder) before it is set."""
        p = self.params
        hover, thr_min = p["MPC_THR_HOVER"], p["MPC_THR_MIN"]
        widen = LAND_WIDEN if self.maybe_landed else 1.0
        vertical = abs(x[6]) > LAND_VZ_MAX * widen
        horizontal = math.hypot(x[4], x[5]) > LAND_XY_VEL_MAX
        close = not math.isfinite(self.distance) or self.distance < LAND_CLOSE_TO_GROUND
        low_throttle = thrust <= thr_min + (hover - thr_min) * (0.6 if position_controlled else 0.3)
        contact = low_throttle
        if position_controlled and not (self.maybe_landed or self.landed):
            contact = contact and descend_intent
        contact = contact and close and not horizontal and not vertical
        minimal = thr_min + (hover - thr_min) * 0.1 if position_controlled else p["MPC_MANTHR_MIN"] + 0.01
        rotating = math.hypot(x[10], x[11]) > LAND_ROT_MAX * widen
        hold = p["LNDMC_TRIG_TIME"]
        self.ground_contact = self._hysteresis("ground_contact", contact, now, hold)
        self.maybe_landed = self._hysteresis("maybe_landed", thrust <= minimal and not rotating
                                             and self.ground_contact, now, hold)
        landed = self._hysteresis("landed", self.maybe_landed, now, hold)
        if landed and not self.landed:
            self.landed_since = now
            self.note(SEV_INFO, "Landing detected")
        elif self.landed and not landed and self.armed:
            self.have_taken_off = True
            self.note(SEV_INFO, "Takeoff detected")
        self.landed = landed

    def _hysteresis(self, name: str, condition: bool, now: float, hold: float) -> bool:
        """True once ``condition`` has held for ``hold`` s; False at once when it fails."""
        if not condition:
            self._since[name] = math.nan
            return False
        if math.isnan(self._since[name]):
            self._since[name] = now
        return now - self._since[name] >= hold - 1e-9

    def _auto_disarm(self, now: float) -> None:
        if not self.armed or not self.landed:
            return
        p = self.params
        since = max(self.landed_since, self.arm_time)
        if self.have_taken_off:
            limit = p["COM_DISARM_LAND"]
            reason = "landing"
        else:
            limit = p["COM_DISARM_PRFLT"]
            reason = "auto preflight disarming"
            if limit > 0.0:
                limit += p["COM_SPOOLUP_TIME"]
        if limit > 0.0 and now - since >= limit:
            self._disarm(reason)
