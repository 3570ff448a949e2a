"""PX4 over its Zenoh bridge, with the surface of ``companion.mavlink.link.MavLink``.

PX4's uORB topics arrive as CDR (``companion.zenoh.px4_msgs``) and ``Px4Translation`` turns them into
the MAVLink messages the flight loop already reads, as PX4's own MAVLink streams would:
vehicle_status -> HEARTBEAT, vehicle_odometry + vehicle_attitude + vehicle_angular_velocity -> ODOMETRY,
vehicle_land_detected -> EXTENDED_SYS_STATE, vehicle_command_ack -> COMMAND_ACK, vehicle_local_position's
origin -> GPS_GLOBAL_ORIGIN. Each translated message goes into the .tlog as a frame of the autopilot, so a
Zenoh flight reads like a MAVLink one. Out: COMMAND_LONG -> vehicle_command; each setpoint goes with an
offboard_control_mode naming its level: vehicle_rates_setpoint, vehicle_torque_setpoint +
vehicle_thrust_setpoint, or trajectory_setpoint.

PX4 answers no TIMESYNC here. A TIMESYNC request is answered from the newest sample instead: PX4's
publication stamp plus the time since it arrived (one-way, so the offset includes the transport delay, tens
of microseconds on loopback). PX4's bridge stamps every inbound message on receipt; ours carry that estimate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

from companion.mavlink.link import (
    MAV_COMP_ID_AUTOPILOT1,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    LinkError,
    LogOnlyMessages,
    TlogHook,
)
from companion.mavlink.px4 import (
    MAIN_ACRO,
    MAIN_ALTCTL,
    MAIN_AUTO,
    MAIN_MANUAL,
    MAIN_OFFBOARD,
    MAIN_POSCTL,
    MAIN_STABILIZED,
    SUB_FOLLOW_TARGET,
    SUB_LAND,
    SUB_LOITER,
    SUB_MISSION,
    SUB_RTL,
    SUB_TAKEOFF,
    custom_mode,
    mavlink2,
)
from companion.zenoh import px4_msgs as msgs

# VehicleStatus.nav_state -> PX4 (main, sub) mode, as PX4's MAVLink HEARTBEAT reports it (its
# commander/px4_custom_mode.h get_px4_custom_mode).
_NAV = msgs.VehicleStatus
NAV_STATE_MODES = {
    _NAV.NAVIGATION_STATE_MANUAL: (MAIN_MANUAL, 0), _NAV.NAVIGATION_STATE_ALTCTL: (MAIN_ALTCTL, 0),
    _NAV.NAVIGATION_STATE_POSCTL: (MAIN_POSCTL, 0), _NAV.NAVIGATION_STATE_AUTO_MISSION: (MAIN_AUTO, SUB_MISSION),
    _NAV.NAVIGATION_STATE_AUTO_LOITER: (MAIN_AUTO, SUB_LOITER), _NAV.NAVIGATION_STATE_AUTO_RTL: (MAIN_AUTO, SUB_RTL),
    _NAV.NAVIGATION_STATE_POSITION_SLOW: (MAIN_POSCTL, 2), _NAV.NAVIGATION_STATE_ALTITUDE_CRUISE: (11, 0),
    _NAV.NAVIGATION_STATE_ACRO: (MAIN_ACRO, 0), _NAV.NAVIGATION_STATE_DESCEND: (MAIN_AUTO, SUB_LAND),
    _NAV.NAVIGATION_STATE_TERMINATION: (10, 0), _NAV.NAVIGATION_STATE_OFFBOARD: (MAIN_OFFBOARD, 0),
    _NAV.NAVIGATION_STATE_STAB: (MAIN_STABILIZED, 0), _NAV.NAVIGATION_STATE_AUTO_TAKEOFF: (MAIN_AUTO, SUB_TAKEOFF),
    _NAV.NAVIGATION_STATE_AUTO_LAND: (MAIN_AUTO, SUB_LAND),
    _NAV.NAVIGATION_STATE_AUTO_FOLLOW_TARGET: (MAIN_AUTO, SUB_FOLLOW_TARGET),
    _NAV.NAVIGATION_STATE_AUTO_PRECLAND: (MAIN_AUTO, 9), _NAV.NAVIGATION_STATE_ORBIT: (MAIN_POSCTL, 1),
    _NAV.NAVIGATION_STATE_AUTO_VTOL_TAKEOFF: (MAIN_AUTO, 10),
    **{23 + i: (MAIN_AUTO, 11 + i) for i in range(8)},            # NAVIGATION_STATE_EXTERNAL1..8
}
POSITION_MAX_AGE_S = 0.2                          # a state needs a position this recent (PX4's clock)
NO_COVARIANCE = [math.nan] + [0.0] * 20
OFFBOARD_MODE_HZ = 50.0                           # offboard_control_mode's rate beside faster setpoints

# The topics the companion reads, and the one that clocks a state, in order of preference.
SUBSCRIBED = (msgs.VEHICLE_STATUS, msgs.VEHICLE_ODOMETRY, msgs.VEHICLE_ATTITUDE, msgs.VEHICLE_ANGULAR_VELOCITY,
              msgs.VEHICLE_LAND_DETECTED, msgs.VEHICLE_COMMAND_ACK, msgs.VEHICLE_LOCAL_POSITION,
              msgs.VEHICLE_CONTROL_MODE, msgs.FAILSAFE_FLAGS)
CONTROL_MODE_FLAGS = ("flag_armed", "flag_control_offboard_enabled", "flag_control_position_enabled",
                      "flag_control_velocity_enabled", "flag_control_attitude_enabled",
                      "flag_control_rates_enabled", "flag_control_allocation_enabled")


# failsafe_flags' conditions (not its mode requirements), in the message's order.
FAILSAFE_CONDITIONS = tuple(name for name, _, _ in msgs.FAILSAFE_FLAGS.fields
                            if not name.startswith("mode_req_") and name != "timestamp")


def control_mode_bits(msg) -> int:
    """vehicle_control_mode's flags (``CONTROL_MODE_FLAGS``, bit 0 first) as one integer, for the log."""
    return sum(1 << i for i, name in enumerate(CONTROL_MODE_FLAGS) if getattr(msg, name))


class Px4Translation:
    """PX4's uORB samples in, MAVLink messages of the autopilot out (pure; no clock, no I/O).

    ``feed(topic, msg)`` returns the messages a sample completes: a HEARTBEAT per vehicle_status, an
    ODOMETRY per sample of the state's clock (vehicle_angular_velocity once PX4 publishes it, else
    vehicle_attitude, else vehicle_odometry) with the newest attitude, rates and position, the position
    extrapolated over its age with its NED velocity.
    """

    def __init__(self):
        self.system, self.component = 1, MAV_COMP_ID_AUTOPILOT1
        self.position = (0.0, 0.0, 0.0)
        self.velocity = (0.0, 0.0, 0.0)
        self.velocity_ned = True
        self.position_time = -math.inf          # PX4 time of the position [s]
        self.reset_counter = 0
        self.q: tuple | None = None
        self.q_time = -math.inf                 # PX4 time of the attitude [s]: the newer of odometry's and attitude's
        self.rates = (0.0, 0.0, 0.0)
        self.clock = "vehicle_odometry"          # the topic whose samples clock the state (the fastest seen)
        self.landed_state: int | None = None
        self.origin: tuple | None = None
        self.control_mode: int | None = None
        self.nav_state: int | None = None
        self.failsafe_flags: tuple = ()
        self._text_id = 0

    def feed(self, topic: str, m) -> list:
        handler = getattr(self, "_" + topic, None)
        return handler(m) if handler is not None else []

    def _vehicle_status(self, m) -> list:
        self.system, self.component = int(m.system_id) or 1, int(m.component_id) or MAV_COMP_ID_AUTOPILOT1
        self.nav_state = int(m.nav_state)
        armed = m.arming_state == msgs.VehicleStatus.ARMING_STATE_ARMED
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        main, sub = NAV_STATE_MODES.get(int(m.nav_state), (0, 0))
        if m.nav_state == _NAV.NAVIGATION_STATE_TERMINATION:
            state = mavlink2.MAV_STATE_FLIGHT_TERMINATION
        elif armed:
            state = mavlink2.MAV_STATE_CRITICAL if m.failsafe else mavlink2.MAV_STATE_ACTIVE
        else:                           # PX4 reports STANDBY once it would arm (its pre-flight checks pass)
            state = mavlink2.MAV_STATE_STANDBY if m.pre_flight_checks_pass else mavlink2.MAV_STATE_UNINIT
        return [mavlink2.MAVLink_heartbeat_message(int(m.system_type) or mavlink2.MAV_TYPE_QUADROTOR,
                                                   mavlink2.MAV_AUTOPILOT_PX4, base, custom_mode(main, sub), state, 3)]

    def _vehicle_odometry(self, m) -> list:
        t = m.timestamp_sample * 1e-6
        self.position, self.velocity, self.position_time = m.position, m.velocity, t
        self.velocity_ned = m.velocity_frame == msgs.VehicleOdometry.VELOCITY_FRAME_NED
        self.reset_counter = int(m.reset_counter)
        if t >= self.q_time:
            self.q, self.q_time = m.q, t
        if self.clock == "vehicle_odometry":
            self.rates = m.angular_velocity
            return [self._odometry(t)]
        if self.clock == "vehicle_attitude":
            self.rates = m.angular_velocity
        return []

    def _vehicle_attitude(self, m) -> list:
        t = m.timestamp_sample * 1e-6
        if t >= self.q_time:
            self.q, self.q_time = m.q, t
        if self.clock == "vehicle_odometry":
            self.clock = "vehicle_attitude"
        return [self._odometry(t)] if self.clock == "vehicle_attitude" and self._placed else []

    def _vehicle_angular_velocity(self, m) -> list:
        self.rates = m.xyz
        self.clock = "vehicle_angular_velocity"
        return [self._odometry(m.timestamp_sample * 1e-6)] if self.q is not None and self._placed else []

    @property
    def _placed(self) -> bool:
        return self.position_time > -math.inf

    def _odometry(self, t: float):
        """ODOMETRY at PX4 time t [s]: the newest attitude and rates, the position extrapolated to t."""
        age = t - self.position_time
        if not 0.0 <= age < POSITION_MAX_AGE_S:
            age = 0.0
        x, y, z = self.position
        vx, vy, vz = self.velocity
        if self.velocity_ned:
            x, y, z = x + vx * age, y + vy * age, z + vz * age
        child = mavlink2.MAV_FRAME_LOCAL_NED if self.velocity_ned else mavlink2.MAV_FRAME_BODY_FRD
        q = self.q if self.q is not None else (math.nan, math.nan, math.nan, math.nan)
        p, r, w = self.rates
        return mavlink2.MAVLink_odometry_message(
            int(t * 1e6), mavlink2.MAV_FRAME_LOCAL_NED, child, x, y, z, list(q), vx, vy, vz, p, r, w,
            NO_COVARIANCE, NO_COVARIANCE, self.reset_counter & 0xFF, mavlink2.MAV_ESTIMATOR_TYPE_AUTOPILOT, 0)

    def _vehicle_land_detected(self, m) -> list:
        landed = (mavlink2.MAV_LANDED_STATE_ON_GROUND if m.landed or m.maybe_landed
                  else mavlink2.MAV_LANDED_STATE_IN_AIR)
        self.landed_state = landed
        return [mavlink2.MAVLink_extended_sys_state_message(mavlink2.MAV_VTOL_STATE_UNDEFINED, landed)]

    def _vehicle_command_ack(self, m) -> list:
        return [mavlink2.MAVLink_command_ack_message(int(m.command), int(m.result), int(m.result_param1),
                                                     int(m.result_param2), int(m.target_system) & 0xFF,
                                                     int(m.target_component) & 0xFF)]

    def _vehicle_local_position(self, m) -> list:
        if not m.xy_global or not (math.isfinite(m.ref_lat) and math.isfinite(m.ref_lon)):
            return []
        origin = (int(round(m.ref_lat * 1e7)), int(round(m.ref_lon * 1e7)), int(round(m.ref_alt * 1e3)))
        if origin == self.origin:
            return []
        self.origin = origin
        return [mavlink2.MAVLink_gps_global_origin_message(*origin, int(m.ref_timestamp))]

    def _failsafe_flags(self, m) -> list:
        """STATUSTEXT naming the failsafe conditions PX4 flags (PX4's MAVLink side says only "Failsafe
        activated"), once per change; a warning while any is set."""
        flags = tuple(name for name in FAILSAFE_CONDITIONS if getattr(m, name))
        if flags == self.failsafe_flags:
            return []
        self.failsafe_flags = flags
        text = "failsafe flags: " + (", ".join(flags) if flags else "none")
        severity = mavlink2.MAV_SEVERITY_WARNING if flags else mavlink2.MAV_SEVERITY_INFO
        raw = text.encode()
        self._text_id = self._text_id % 0xFFFF + 1
        chunks = [raw[i:i + 50] for i in range(0, len(raw), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")              # a full last chunk would leave the text open
        return [mavlink2.MAVLink_statustext_message(severity, chunk, self._text_id, seq)
                for seq, chunk in enumerate(chunks)]

    def _vehicle_control_mode(self, m) -> list:
        bits = control_mode_bits(m)
        if bits == self.control_mode:
            return []
        self.control_mode = bits
        return [mavlink2.MAVLink_named_value_int_message(int(m.timestamp // 1000) & 0xFFFFFFFF, b"ctl_mode", bits)]


class ZenohLink(LogOnlyMessages):
    """PX4's Zenoh bridge as a link of the flight loop (the surface of ``MavLink``).

    ``url`` is ``zenoh:LOCATOR`` (we listen as a router there; PX4 is a client of it) or
    ``zenoh+client:LOCATOR`` (we join that router). ``domain`` is PX4's ZENOH_DOMAIN_ID.
    """

    signing = None
    autopilot_signed = 0
    autopilot_bad_signatures = 0

    def __init__(self, url: str, source_system: int = 1, source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
                 domain: int = 0, tlog: TlogHook | None = None, subscribe_rates: bool = True):
        from companion.zenoh.session import Bus, Inbox, ZenohError, parse_endpoint
        try:
            mode, locator = parse_endpoint(url)
            self.bus = Bus(mode, locator)
        except (ValueError, ZenohError) as exc:
            raise LinkError(f"cannot open {url!r}: {exc}") from None
        self.url = url
        self.locator = locator
        self.tlog = tlog
        self.inbox = Inbox()
        self.translation = Px4Translation()
        self._autopilot = mavlink2.MAVLink(None, 1, MAV_COMP_ID_AUTOPILOT1)     # the frames of the autopilot
        self._log_encoder = mavlink2.MAVLink(None, source_system, source_component)    # ours, for the log
        self.target_system, self.target_component = 1, MAV_COMP_ID_AUTOPILOT1
        self.received = self.sent = self.undecodable = self.foreign = self.send_errors = 0
        self.on_foreign = None
        self.last_px4_us = 0                    # PX4's newest publication stamp [us] ...
        self.last_arrival = -math.inf           # ... and when it arrived [time.monotonic s]
        self.decode_errors: dict[str, int] = {}
        self._topics: dict[str, object] = {}
        for kind in SUBSCRIBED:
            if kind is msgs.VEHICLE_ANGULAR_VELOCITY and not subscribe_rates:
                continue
            key = kind.key("out", domain)
            self._topics[kind.topic] = kind
            self.bus.subscribe(key, lambda payload, topic=kind.topic: self.inbox.put(topic, payload))
        self._publish = {kind.topic: self.bus.publisher(kind.key("in", domain)) for kind in (
            msgs.VEHICLE_COMMAND, msgs.OFFBOARD_CONTROL_MODE, msgs.VEHICLE_RATES_SETPOINT,
            msgs.VEHICLE_TORQUE_SETPOINT, msgs.VEHICLE_THRUST_SETPOINT, msgs.TRAJECTORY_SETPOINT)}
        self._timesync_replies: list[int] = []
        self._offboard_level: dict | None = None
        self._offboard_sent = -math.inf

    # -- identity, as MavLink --------------------------------------------------------------------
    def set_source(self, system: int, component: int) -> None:
        self._log_encoder.srcSystem, self._log_encoder.srcComponent = system, component

    def set_target(self, system: int, component: int) -> None:
        self.target_system, self.target_component = system, component

    def latch_peer(self) -> None:
        """Nothing to latch: the vehicle is whoever publishes PX4's topics on this session."""

    @property
    def source(self) -> tuple[int, int]:
        return self._log_encoder.srcSystem, self._log_encoder.srcComponent

    @property
    def local_address(self) -> None:
        return None

    @property
    def bad_packets(self) -> int:
        return self.undecodable

    @property
    def drop_counts(self) -> dict[str, int]:
        return {f"undecodable {topic}": n for topic, n in self.decode_errors.items() if n}

    # -- receive --------------------------------------------------------------------------------
    def fileno(self) -> int:
        return self.inbox.fileno()

    def wait(self, timeout: float) -> None:
        self.inbox.wait(max(timeout, 0.0))

    def px4_time_us(self, now: float | None = None) -> int:
        """PX4's clock now [us], from its newest stamp and the wall time since it arrived (0 before any)."""
        if self.last_arrival == -math.inf:
            return 0
        now = time.monotonic() if now is None else now
        return self.last_px4_us + int((now - self.last_arrival) * 1e6)

    def receive(self) -> Iterator:
        """The MAVLink messages PX4's samples waiting now translate to; an undecodable sample is counted."""
        for ns in self._timesync_replies:
            yield self._timesync_reply(ns)
        self._timesync_replies.clear()
        translation, topics = self.translation, self._topics
        for topic, payload, arrival in self.inbox.drain():
            try:
                m = topics[topic].decode(payload)
            except ValueError:
                self.undecodable += 1
                self.decode_errors[topic] = self.decode_errors.get(topic, 0) + 1
                continue
            stamp = m.timestamp
            if stamp > self.last_px4_us:
                self.last_px4_us, self.last_arrival = stamp, arrival
            for out in translation.feed(topic, m):
                enc = self._autopilot
                enc.srcSystem, enc.srcComponent = translation.system, translation.component
                frame = out.pack(enc)
                self.received += 1
                if self.tlog is not None:
                    self.tlog(time.time_ns() // 1000 & ~3, frame)
                yield out

    def _timesync_reply(self, ts1: int):
        """TIMESYNC answering our request ``ts1`` with PX4's clock estimated now (not logged: PX4 sent none)."""
        msg = mavlink2.MAVLink_timesync_message(self.px4_time_us() * 1000, ts1)
        enc = self._autopilot
        enc.srcSystem, enc.srcComponent = self.translation.system, self.translation.component
        msg.pack(enc)
        return msg

    # -- send -----------------------------------------------------------------------------------
    def _put(self, topic: str, payload: bytes) -> bool:
        try:
            self._publish[topic](payload)
        except Exception:  # zenoh raises its own kinds when the session is closing
            self.send_errors += 1
            return False
        self.sent += 1
        return True

    def send_heartbeat(self) -> None:
        """No heartbeat on Zenoh: PX4 watches offboard_control_mode's age instead."""

    def _offboard(self, t_us: int, **level) -> None:
        """offboard_control_mode naming ``level``, at OFFBOARD_MODE_HZ (PX4 needs it at 2 Hz or more; a
        sample per setpoint would be a third of PX4's inbound load at 250 Hz), and at once on a change."""
        now = time.monotonic()
        if level == self._offboard_level and now - self._offboard_sent < 1.0 / OFFBOARD_MODE_HZ:
            return
        self._offboard_level, self._offboard_sent = level, now
        self._put("offboard_control_mode", msgs.OFFBOARD_CONTROL_MODE.encode(timestamp=t_us, **level))

    def send_body_rates(self, time_boot_ms: int, roll_rate: float, pitch_rate: float, yaw_rate: float,
                        thrust: float) -> bool:
        """vehicle_rates_setpoint: body rates [rad/s, FRD] and normalised collective thrust [0, 1] (body -z).

        A non-finite rate or a thrust outside [0, 1] is never sent: returns False.
        """
        if not (math.isfinite(roll_rate) and math.isfinite(pitch_rate) and math.isfinite(yaw_rate)
                and 0.0 <= thrust <= 1.0):
            return False
        t_us = self.px4_time_us()
        self._offboard(t_us, body_rate=True)
        return self._put("vehicle_rates_setpoint", msgs.VEHICLE_RATES_SETPOINT.encode(
            timestamp=t_us, roll=roll_rate, pitch=pitch_rate, yaw=yaw_rate, thrust_body=(0.0, 0.0, -thrust)))

    def send_torque_thrust(self, time_usec: int, torque, thrust: float) -> bool:
        """vehicle_torque_setpoint (normalised, [-1, 1] per FRD axis) and vehicle_thrust_setpoint (normalised
        collective [0, 1] along body -z), with offboard_control_mode thrust_and_torque.

        A non-finite or out-of-range value is never sent: returns False.
        """
        x, y, z = (float(v) for v in torque)
        if not (-1.0 <= x <= 1.0 and -1.0 <= y <= 1.0 and -1.0 <= z <= 1.0 and 0.0 <= thrust <= 1.0):
            return False
        t_us = self.px4_time_us()
        self._offboard(t_us, thrust_and_torque=True)
        ok = self._put("vehicle_torque_setpoint", msgs.VEHICLE_TORQUE_SETPOINT.encode(
            timestamp=t_us, timestamp_sample=time_usec, xyz=(x, y, z)))
        return self._put("vehicle_thrust_setpoint", msgs.VEHICLE_THRUST_SETPOINT.encode(
            timestamp=t_us, timestamp_sample=time_usec, xyz=(0.0, 0.0, -thrust))) and ok

    def send_position_target(self, time_boot_ms: int, position, velocity, acceleration, yaw: float,
                             yaw_rate: float) -> bool:
        """trajectory_setpoint: position [m], velocity [m/s], acceleration [m/s^2] NED, yaw [rad], yaw rate
        [rad/s]; PX4's own position control flies it. A non-finite value is never sent: returns False."""
        values = (*position, *velocity, *acceleration, yaw, yaw_rate)
        if not all(math.isfinite(float(v)) for v in values):
            return False
        t_us = self.px4_time_us()
        self._offboard(t_us, position=True, velocity=True, acceleration=True)
        nan = (math.nan, math.nan, math.nan)
        return self._put("trajectory_setpoint", msgs.TRAJECTORY_SETPOINT.encode(
            timestamp=t_us, position=tuple(position), velocity=tuple(velocity), acceleration=tuple(acceleration),
            jerk=nan, yaw=yaw, yawspeed=yaw_rate))

    def send_command_long(self, command: int, params: tuple, confirmation: int = 0) -> None:
        """vehicle_command with COMMAND_LONG's meaning (PX4 takes MAV_CMD numbers and parameters as they are)."""
        p = tuple(float(v) for v in params) + (0.0,) * (7 - len(params))
        system, component = self.source
        self._put("vehicle_command", msgs.VEHICLE_COMMAND.encode(
            timestamp=self.px4_time_us(), param1=p[0], param2=p[1], param3=p[2], param4=p[3], param5=p[4],
            param6=p[5], param7=p[6], command=command, target_system=self.target_system,
            target_component=self.target_component, source_system=system, source_component=component,
            confirmation=confirmation, from_external=True))
        self._log(mavlink2.MAVLink_command_long_message(self.target_system, self.target_component, command,
                                                        confirmation, *p))


    def send_command_ack(self, command: int, result: int, target_system: int, target_component: int) -> None:
        """Nothing: no command reaches the companion over Zenoh."""

    def send_timesync(self, tc1: int, ts1: int) -> None:
        """A request (tc1 = 0) is answered on the next ``receive`` from PX4's stamps; replies go nowhere."""
        if tc1 == 0 and self.last_arrival > -math.inf:
            self._timesync_replies.append(ts1)

    def close(self) -> None:
        self.bus.close()
