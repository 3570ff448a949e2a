"""PX4's Zenoh bridge (PX4 2026-05, ``src/modules/zenoh``) as the mock's: a client of the companion's router.

Publications at PX4's rates on PX4's keys (``companion.zenoh.px4_msgs``), payloads padded to the lengths
the real build sends; subscriptions decoded, stamped on receipt (simulation time) and queued for the
server's loop, which maps them onto the flight stack. Times on the wire are PX4 boot microseconds.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from companion.control.mrp import quat_to_euler
from companion.mavlink.px4 import Mode
from companion.zenoh import px4_msgs
from companion.zenoh.cdr import CdrError
from sitl_mock.autopilot import mavlink_io as mio
from sitl_mock.autopilot.streams import us

DEFAULT_LOCATOR = "tcp/127.0.0.1:7447"
# Publication rates [Hz] of the real build (tests/data/px4_zenoh_2026-05/traffic.json); the state topics
# go out on every change too.
# PX4 2026-05's publications at rest, speed 1 (tests/data/px4_zenoh_2026-05/traffic.json): rates [Hz] and
# payload lengths [bytes] (the CDR fields, then bytes to ignore: PX4 sends its uORB struct, padded, plus 28).
OUT_RATES_HZ = {
    "vehicle_odometry": 124.4, "vehicle_attitude": 248.8, "vehicle_angular_velocity": 248.8,
    "sensor_combined": 248.8, "vehicle_local_position": 124.4, "vehicle_status": 2.0,
    "vehicle_land_detected": 1.0, "vehicle_control_mode": 2.0,
}
ON_CHANGE = ("vehicle_status", "vehicle_control_mode", "vehicle_land_detected")
PAYLOAD_SIZES = {"vehicle_odometry": 140, "vehicle_attitude": 84, "vehicle_angular_velocity": 68,
                 "sensor_combined": 76, "vehicle_local_position": 220, "vehicle_status": 108,
                 "vehicle_land_detected": 52, "vehicle_control_mode": 52, "vehicle_command_ack": 52}
# In lockstep the state's topics are one frame per period, all stamped at its start (the clock's topic last).
FRAME_TOPICS = ("vehicle_odometry", "vehicle_local_position", "sensor_combined", "vehicle_attitude",
                "vehicle_angular_velocity")
IN_TOPICS = ("vehicle_command", "offboard_control_mode", "vehicle_thrust_setpoint", "vehicle_torque_setpoint",
             "vehicle_rates_setpoint", "trajectory_setpoint")
# The setpoints that end a client's frame and pace the lockstep clock (companion.zenoh.link sends the torque
# setpoint before the thrust setpoint). Their stamp, the answered frame's time, is timestamp_sample [us] where
# the message has one, else the timestamp as sent (PX4 overwrites it on receipt, and so does the mock after).
PACING = ("vehicle_thrust_setpoint", "vehicle_rates_setpoint", "trajectory_setpoint")
NAV_STATES = {Mode.HOLD: 4, Mode.POSCTL: 2, Mode.OFFBOARD: 14, Mode.LAND: 18, Mode.RTL: 5, Mode.TAKEOFF: 17}
ARMING_DISARMED, ARMING_ARMED = 1, 2
ROTARY_WING = 1
# OffboardControlMode flags in PX4's priority order (commander/ModeUtil/control_mode.cpp).
OFFBOARD_FLAGS = ("position", "velocity", "acceleration", "attitude", "body_rate", "thrust_and_torque",
                  "direct_actuator")
CONTROL_FLAGS = ("position", "velocity", "altitude", "climb_rate", "acceleration", "attitude", "rates",
                 "allocation")
_OFFBOARD_LEVEL_FLAGS = {
    "position": CONTROL_FLAGS, "velocity": CONTROL_FLAGS[1:], "acceleration": CONTROL_FLAGS[4:],
    "attitude": CONTROL_FLAGS[5:], "body_rate": CONTROL_FLAGS[6:], "thrust_and_torque": CONTROL_FLAGS[7:],
    "direct_actuator": ()}


def message_type(topic: str):
    """The px4_msgs type of ``topic``."""
    return px4_msgs.BY_TOPIC[topic]


def offboard_level(msg) -> str | None:
    """The first OffboardControlMode flag set, in PX4's order (None: none)."""
    return next((name for name in OFFBOARD_FLAGS if getattr(msg, name)), None)


def control_mode(mode: Mode, armed: bool, level: str | None) -> dict:
    """VehicleControlMode fields of nav state ``mode`` (a multicopter), offboard ``level`` (OFFBOARD only)."""
    if mode is Mode.OFFBOARD:
        on = _OFFBOARD_LEVEL_FLAGS.get(level, ())
        fields = {"flag_control_offboard_enabled": True}
    else:
        on = CONTROL_FLAGS
        fields = {"flag_control_auto_enabled": mode is not Mode.POSCTL, "flag_control_manual_enabled":
                  mode is Mode.POSCTL}
    fields.update({f"flag_control_{name}_enabled": True for name in on})
    fields["flag_armed"] = armed
    fields["flag_multicopter_position_control_enabled"] = "velocity" in on or "acceleration" in on
    return fields


@dataclass
class Inbound:
    """One received message: its topic, fields (``timestamp`` = receipt) and lockstep pacing."""

    topic: str
    msg: object
    paces: bool
    time_boot_ms: float


class ZenohBridge:
    """The mock's Zenoh bridge: one client session, PX4's publications and subscriptions.

    The lockstep loop reads it as it reads a MAVLink link: ``setpoints_received``, ``newest_stamp_ms``,
    ``frames_lost``, ``hold_from_ms`` / ``hold_trailing`` (pipelined), ``inbox`` and ``fileno`` (select).
    """

    def __init__(self, locator: str = DEFAULT_LOCATOR, domain: int = 0, angular_velocity: bool = False,
                 frame_period: float | None = None):
        from companion.zenoh.session import Bus, Inbox

        self.domain = domain
        self.topics = [t for t in OUT_RATES_HZ if angular_velocity or t != "vehicle_angular_velocity"]
        self._step_us = {t: max(1, us(1.0 / OUT_RATES_HZ[t])) for t in self.topics}
        if frame_period is not None:
            for topic in FRAME_TOPICS:
                self._step_us[topic] = us(frame_period)
        self._next_us = dict.fromkeys(self.topics, 0)
        self._last_state: dict[str, tuple] = {}
        self.arrivals = Inbox()
        self.inbox: deque = deque()        # decoded, not yet handed over (pipelined lockstep holds some)
        self.setpoints_received = 0
        self.newest_stamp_ms = -math.inf
        self.hold_from_ms: float | None = None
        self.hold_trailing = True
        self.frames_lost = 0
        self.counters = dict(received=0, malformed=0, oversized=0, sent=0)
        self.bus = Bus("client", locator)
        try:
            self._publish = {t: self.bus.publisher(message_type(t).key("out", domain))
                             for t in (*self.topics, "vehicle_command_ack")}
            for topic in IN_TOPICS:
                self.bus.subscribe(message_type(topic).key("in", domain), self._arrival(topic))
        except Exception:
            self.bus.close()
            raise

    def _arrival(self, topic: str):
        def handler(payload) -> None:
            self.arrivals.put(topic, bytes(payload))
        return handler

    def fileno(self) -> int:
        return self.arrivals.fileno()

    @property
    def heard(self) -> bool:
        """A client has sent something, or subscribes to the state (a companion waits for that before it sends)."""
        return self.counters["received"] > 0 or self.bus.matched(message_type("vehicle_odometry").key("out",
                                                                                                     self.domain))

    def close(self) -> None:
        self.bus.close()

    # ---------------------------------------------------------------- input

    def receive(self, now: float) -> list[Inbound]:
        """Decode what arrived (stamped ``now``, PX4's fix_timestamp); the messages to handle now, oldest first."""
        for topic, payload, *_ in self.arrivals.drain():
            kind = message_type(topic)
            self.counters["received"] += 1
            if len(payload) > kind.payload_size:
                self.counters["oversized"] += 1        # PX4 drops a payload longer than its struct + header
                continue
            try:
                sent = kind.decode(payload)
            except CdrError:
                self.counters["malformed"] += 1
                continue
            msg = sent._replace(timestamp=us(now))
            paces = topic in PACING
            stamp = (getattr(sent, "timestamp_sample", 0) or sent.timestamp) * 1e-3
            if paces:
                self.setpoints_received += 1
                self.newest_stamp_ms = max(self.newest_stamp_ms, stamp)
            self.inbox.append((now, paces, Inbound(topic, msg, paces, stamp)))
        due = len(self.inbox)
        if self.hold_from_ms is not None:
            due = self._releasable(due)
        return [self.inbox.popleft()[2] for _ in range(due)]

    _releasable = mio.Link._releasable

    # ---------------------------------------------------------------- output

    def send(self, topic: str, **fields) -> None:
        payload = message_type(topic).encode(**fields)
        size = PAYLOAD_SIZES.get(topic, 0)
        if len(payload) < size:
            payload += bytes(size - len(payload))
        self._publish[topic](payload)
        self.counters["sent"] += 1

    def send_ack(self, now: float, command: int, result: int, target_system: int, target_component: int) -> None:
        self.send("vehicle_command_ack", timestamp=us(now), command=command, result=result,
                  target_system=target_system, target_component=target_component)

    def due(self, now: float) -> list[str]:
        """The topics due at ``now`` [s] by their rates (each advanced to its next due time)."""
        now_us = us(now)
        out = []
        for topic in self.topics:
            if now_us >= self._next_us[topic]:
                step = self._step_us[topic]
                self._next_us[topic] = (now_us // step + 1) * step
                out.append(topic)
        return out

    def emit(self, now: float, snapshot, fs, sysid: int, compid: int) -> None:
        """Publish what is due at ``now`` [s]: the estimate of ``snapshot(imu)`` (a ``server.Telemetry``; with
        the IMU, FRD, if ``imu``), the flight stack ``fs``'s state, system and component id."""
        t_us = us(now)
        due = set(self.due(now))
        states = {
            "vehicle_status": (fs.armed, fs.nav_state, fs.user_mode, fs.failsafe, fs.can_arm(now)),
            "vehicle_control_mode": (fs.armed, fs.nav_state, fs.offboard_level),
            "vehicle_land_detected": (fs.landed, fs.maybe_landed, fs.ground_contact),
        }
        for topic, state in states.items():
            if state != self._last_state.get(topic):
                self._last_state[topic] = state
                due.add(topic)
        if not due:
            return
        tm = snapshot("sensor_combined" in due)
        q = [float(v) for v in tm.q]
        if "vehicle_odometry" in due:
            self.send("vehicle_odometry", timestamp=t_us, timestamp_sample=t_us, pose_frame=1, position=tm.pos,
                      q=q, velocity_frame=1, velocity=tm.vel, angular_velocity=tm.omega,
                      position_variance=(1e-4,) * 3, orientation_variance=(1e-4,) * 3,
                      velocity_variance=(1e-4,) * 3, quality=100)
        if "vehicle_attitude" in due:
            self.send("vehicle_attitude", timestamp=t_us, timestamp_sample=t_us, q=q, delta_q_reset=(0.0,) * 4)
        if "vehicle_angular_velocity" in due:
            self.send("vehicle_angular_velocity", timestamp=t_us, timestamp_sample=t_us, xyz=tm.omega,
                      xyz_derivative=(0.0,) * 3)
        if "sensor_combined" in due:
            self.send("sensor_combined", timestamp=t_us, gyro_rad=tm.gyro_raw, gyro_integral_dt=4000,
                      accelerometer_m_s2=tm.accel_body, accelerometer_integral_dt=4000)
        if "vehicle_local_position" in due:
            self.send("vehicle_local_position", timestamp=t_us, timestamp_sample=t_us, xy_valid=True, z_valid=True,
                      v_xy_valid=True, v_z_valid=True, x=tm.pos[0], y=tm.pos[1], z=tm.pos[2], vx=tm.vel[0],
                      vy=tm.vel[1], vz=tm.vel[2], z_deriv=tm.vel[2], heading=float(quat_to_euler(tm.q)[2]),
                      heading_good_for_control=True, eph=0.3, epv=0.4, evh=0.1, evv=0.1,
                      vxy_max=math.inf, vz_max=math.inf, hagl_min=math.inf, hagl_max_z=math.inf,
                      hagl_max_xy=math.inf)
        if "vehicle_status" in due:
            self.send("vehicle_status", timestamp=t_us, armed_time=us(fs.arm_time) if fs.armed else 0,
                      arming_state=ARMING_ARMED if fs.armed else ARMING_DISARMED, nav_state=NAV_STATES[fs.nav_state],
                      nav_state_user_intention=NAV_STATES[fs.user_mode], nav_state_display=NAV_STATES[fs.nav_state],
                      vehicle_type=ROTARY_WING, failsafe=fs.failsafe, system_type=2, system_id=sysid,
                      component_id=compid, accepts_offboard_setpoints=True, pre_flight_checks_pass=fs.can_arm(now))
        if "vehicle_control_mode" in due:
            self.send("vehicle_control_mode", timestamp=t_us,
                      **control_mode(fs.nav_state, fs.armed, fs.offboard_level))
        if "vehicle_land_detected" in due:
            self.send("vehicle_land_detected", timestamp=t_us, ground_contact=fs.ground_contact,
                      maybe_landed=fs.maybe_landed, landed=fs.landed, at_rest=fs.landed,
                      close_to_ground_or_skipped_check=True)

