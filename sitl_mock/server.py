"""The mock's loop: simulation clock (real time, --speed, --lockstep), links, telemetry, glue.

Simulation time advances in ticks of ``TICK`` [s]; each tick runs the plant for
``TICK / PHYSICS_DT`` RK4 steps and emits the telemetry due. Every ``FLIGHT_STACK_EVERY``
ticks (PX4 SIH's 250 Hz) the estimator turns the true state into PX4's estimate and the
flight stack computes new rotor commands from it.
"""

from __future__ import annotations

import math
import os
import select
import struct
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.control import mrp
from companion.control.mrp import mrp_tilt_cos, mrp_to_dcm, mrp_to_quat, quat_to_euler
from companion.mavlink import codec
from sitl_mock.autopilot import control, zenoh_io
from sitl_mock.autopilot import flight_stack as fsm
from sitl_mock.autopilot import mavlink_io as mio
from sitl_mock.autopilot.estimator import Estimator
from sitl_mock.autopilot.flight_stack import FlightStack, Mode, mode_from_px4
from sitl_mock.autopilot.params import SIH_PARAMS, Parameters, vehicle_from_values, vehicle_values
from sitl_mock.autopilot.streams import Streams, us
from sitl_mock.physics.disturbance import Disturbance, Gust
from sitl_mock.physics.plant import Plant
from sitl_mock.physics.vehicle import Vehicle

TICK = 0.002
FLIGHT_STACK_EVERY = 2
FLIGHT_STACK_DT = TICK * FLIGHT_STACK_EVERY
LOCKSTEP_SPIN = 0.0       # s of busy polling for the setpoint before blocking: any spin starved a loaded 2-core machine
PHYSICS_DT = 0.001
PHYSICS_PER_TICK = int(round(TICK / PHYSICS_DT))
EARTH_RADIUS = 6371000.0
TURBULENCE_PERIOD_S = 1800.0   # the turbulence repeats after this (or the run's duration)
MAG_NED = np.array((0.21, 0.015, 0.43))
COMMAND_FRAMES = (0, 3, 5, 6)
ID = mio.MSG_IDS
CMD_ARM, CMD_SET_MODE, CMD_LAND, CMD_TAKEOFF, CMD_RTL = 400, 176, 21, 22, 20
CMD_SET_INTERVAL, CMD_GET_INTERVAL, CMD_REQUEST_MESSAGE, CMD_REQUEST_CAPABILITIES = 511, 510, 512, 520
LANDED_NAMES = {1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}
# Telemetry that needs only the estimate's position, velocity, attitude and rate from the snapshot.
LEAN_TELEMETRY = frozenset(ID[name] for name in (
    "ODOMETRY", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "HEARTBEAT", "EXTENDED_SYS_STATE", "SYS_STATUS",
    "ATTITUDE_TARGET", "BATTERY_STATUS"))
EULER_TELEMETRY = LEAN_TELEMETRY | {ID["ATTITUDE"]}      # ... and the Euler angles
LEAN, EULER, FULL = 0, 1, 2                             # what a snapshot holds (``_snapshot``)
PX4_BUILDS = ("2025-03", "2026-05")                     # --px4: the builds recorded (tests/data/px4_<build>_*.json)
SIGNING_BUILDS = frozenset(("2026-05",))                # the builds that sign (SETUP_SIGNING, a key file)
KEY_FILE = Path("mavlink") / "mavlink-signing-key.bin"  # in PX4's working folder: 32-byte key + uint64 LE timestamp
BLANK_KEY = bytes(codec.KEY_LENGTH)


@dataclass
class Options:
    """Everything the CLI configures; see sitl_mock.cli for meanings."""

    instance: int = 0
    gcs_port: int | None = None
    gcs_remote_port: int = 14550
    onboard_port: int | None = None
    onboard_remote_port: int | None = None
    display_port: int | None = None
    display_remote_port: int | None = None
    remote_host: str = "127.0.0.1"
    bind_host: str = "0.0.0.0"
    vehicle: Vehicle = field(default_factory=Vehicle)
    disturbance: str = "paper"
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)    # N, NED
    turbulence: float = 0.0                              # N, Dryden intensity
    speed: float = 1.0
    lockstep: bool = False
    lockstep_period: float = 0.01
    lockstep_grace: float = 0.05
    lockstep_spin: float = LOCKSTEP_SPIN
    lockstep_pipeline: bool = False
    seed: int = 0
    quiet: bool = False
    loss_in: float = 0.0
    loss_out: float = 0.0
    latency: float = 0.0
    blackouts: tuple[tuple[float, float], ...] = ()
    mass_changes: tuple[tuple[float, float], ...] = ()
    gusts: tuple[Gust, ...] = ()
    boot_checks_time: float = fsm.BOOT_CHECKS_TIME
    duration: float = math.inf
    px4: str = "2025-03"                  # the PX4 build to behave as (PX4_BUILDS)
    signing_key: bytes | None = None      # --signing-key: the key PX4 has from the start (SIGNING_BUILDS only)
    state_dir: Path | None = None         # PX4's working folder: the signing key file (KEY_FILE)
    zenoh: str | None = None              # --zenoh: the router's locator (PX4 is its client); None: no Zenoh
    zenoh_domain: int = 0                 # ZENOH_DOMAIN_ID: the keys' leading domain
    zenoh_angular_velocity: bool = False  # publish vehicle_angular_velocity (PX4 does when configured to)


class Telemetry:
    """Per-tick snapshot of what PX4's estimator would publish (with the vehicle's noise)."""

    def __init__(self):
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.euler = np.zeros(3)
        self.omega = np.zeros(3)
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.geodetic = (0, 0, 0.0)
        self.accel_body = np.zeros(3)
        self.gyro_raw = np.zeros(3)
        self.mag_body = np.zeros(3)


class MockServer:
    """PX4 SITL stand-in: two MAVLink links, a flight stack and the plant."""

    def __init__(self, opt: Options):
        self.opt = opt
        i = opt.instance
        self.vehicle = opt.vehicle
        disturbance = Disturbance(opt.disturbance, seed=opt.seed, wind=opt.wind, turbulence=opt.turbulence,
                                  turbulence_period=min(opt.duration, TURBULENCE_PERIOD_S))
        for gust in opt.gusts:
            disturbance = disturbance.with_gust(gust)
        self.plant = Plant(self.vehicle, disturbance)
        self.params = Parameters({**vehicle_values(self.vehicle), "MAV_SYS_ID": i + 1})
        self._sih_values = {n: self.params[n] for n in SIH_PARAMS}
        self.fs = FlightStack(self.params, boot_checks_time=opt.boot_checks_time, rc=opt.px4 != "2026-05")
        self.x = self.plant.initial_state()
        self.estimator = Estimator(self.vehicle, FLIGHT_STACK_DT, self.params["IMU_GYRO_CUTOFF"], opt.seed)
        self.x_est = self.estimator.update(self.x)
        self.fs.home = self.x_est[1:4].copy()
        self.k = 0
        self.t = 0.0
        self.rotor_cmd = np.zeros(4)
        self.prev_vel = np.zeros(3)
        self.sysid, self.compid = i + 1, 1
        fault_rng = np.random.default_rng(opt.seed + 1)

        def faults():
            return mio.Faults(opt.loss_in, opt.loss_out, opt.latency, tuple(opt.blackouts), fault_rng)

        gcs_port = opt.gcs_port if opt.gcs_port is not None else 18570 + i
        ob_port = opt.onboard_port if opt.onboard_port is not None else 14580 + i
        ob_remote = opt.onboard_remote_port if opt.onboard_remote_port is not None else 14540 + i
        display_port = opt.display_port if opt.display_port is not None else 19450 + i
        display_remote = opt.display_remote_port if opt.display_remote_port is not None else 19410 + i
        self.links = [
            mio.Link("gcs", "normal", gcs_port, (opt.remote_host, opt.gcs_remote_port) if opt.gcs_remote_port else None,
                     self.sysid, self.compid, faults(), opt.bind_host),
            mio.Link("onboard", "onboard", ob_port, (opt.remote_host, ob_remote) if ob_remote else None,
                     self.sysid, self.compid, faults(), opt.bind_host),
            mio.Link("display", "display", display_port, (opt.remote_host, display_remote) if display_remote else None,
                     self.sysid, self.compid, mio.Faults(), opt.bind_host),
        ]
        self.streams = {link.name: Streams(link.mode) for link in self.links}
        self.telemetry = Telemetry()
        self.mass_changes = sorted(opt.mass_changes)
        self.epoch_us = int(time.time() * 1e6)
        self.uid = 0x5349544C00000000 + i
        self.statustext_id = 0
        self._last_report = None
        self.running = True
        self.cpu_start = None
        self.graces = 0
        self.ping_seq = 0
        self.signing_key: bytes | None = None
        self._start_signing()
        self.zenoh = None
        if opt.zenoh is not None:
            from sitl_mock.autopilot.zenoh_io import ZenohBridge
            self.zenoh = ZenohBridge(opt.zenoh, opt.zenoh_domain, opt.zenoh_angular_velocity,
                                     opt.lockstep_period if opt.lockstep else None)
        self.pacers = [*self.links, *([self.zenoh] if self.zenoh else [])]    # what paces the lockstep clock

    # ---------------------------------------------------------------- output

    def log(self, text: str) -> None:
        if not self.opt.quiet:
            print(f"[sitl_mock t={self.t:9.3f}] {text}", flush=True)

    def _report(self) -> None:
        fs = self.fs
        for severity, text in fs.events:
            self.statustext_id = (self.statustext_id + 1) & 0xFFFF or 1
            for link in self.links:
                mio.send_statustext(link, self.t, severity, text, self.statustext_id)
            self.log(f"STATUSTEXT {text}")
        fs.events.clear()
        state = (fs.armed, fs.nav_state, fs.failsafe, fs.landed_state)
        last = self._last_report
        if state == last:
            return
        if last is None or state[0] != last[0]:
            self.log("ARMED" if fs.armed else "DISARMED")
        if last is None or state[1] != last[1]:
            self.log(f"MODE {fs.nav_state.label} (custom_mode {fs.custom_mode})")
        if last is not None and state[2] != last[2]:
            self.log(f"FAILSAFE {'ON -> ' + fs.nav_state.label if fs.failsafe else 'OFF'}")
        if last is None or state[3] != last[3]:
            self.log(f"LANDED_STATE {LANDED_NAMES[fs.landed_state]}")
        self._last_report = state

    def _snapshot(self, level: int = FULL) -> Telemetry:
        """PX4's estimate (the estimator's latest step); from ``EULER`` on also the Euler angles, with ``FULL``
        the geodetic position and the IMU with SIH's noise too (``LEAN_TELEMETRY`` messages need none of
        them, ``EULER_TELEMETRY`` only the angles)."""
        tm, x, est = self.telemetry, self.x, self.x_est
        tm.omega = est[10:13].copy()
        tm.pos = est[1:4].copy()
        tm.vel = est[4:7].copy()
        tm.q = mrp_to_quat(est[7:10])
        if level >= EULER:
            tm.euler = quat_to_euler(tm.q)
        if level == FULL:
            r = mrp_to_dcm(x[7:10])
            accel_ned = (x[4:7] - self.prev_vel) / TICK
            accel_ned[2] -= self.vehicle.body.gravity
            tm.accel_body = r.T @ accel_ned + self.estimator.accel_noise
            tm.gyro_raw = self.estimator.raw_gyro.copy()
            tm.mag_body = r.T @ MAG_NED
            tm.geodetic = self._geodetic(tm.pos)
        return tm

    def _range_distance(self) -> float:
        """SIH's downward range finder [m]: height over the ground along the body z axis (-1: no reading)."""
        tilt_cos = mrp_tilt_cos(self.x[7:10])
        height = self.vehicle.ground_height - self.x[3]
        distance = height / tilt_cos if tilt_cos > 0.1 else -1.0
        return distance if 0.0 <= distance <= DISTANCE_SENSOR_MAX else math.nan

    def _geodetic(self, pos) -> tuple[int, int, float]:
        p = self.params
        lat0, lon0 = p["SIH_LOC_LAT0"], p["SIH_LOC_LON0"]
        lat = lat0 + math.degrees(pos[0] / EARTH_RADIUS)
        lon = lon0 + math.degrees(pos[1] / (EARTH_RADIUS * math.cos(math.radians(lat0))))
        return int(round(lat * 1e7)), int(round(lon * 1e7)), p["SIH_LOC_H0"] - pos[2]

    def _send_message(self, link: mio.Link, mid: int, tm: Telemetry) -> bool:
        """Emit one telemetry message ``mid`` on ``link``; False if the mock has no such stream."""
        t, fs = self.t, self.fs
        if mid == ID["HEARTBEAT"]:
            mio.send_heartbeat(link, t, int(self.params["MAV_TYPE"]), fs.base_mode, fs.custom_mode,
                               fs.system_status(t))
        elif mid == ID["ATTITUDE"]:
            mio.send_attitude(link, t, tm.euler, tm.omega)
        elif mid == ID["ATTITUDE_QUATERNION"]:
            mio.send_attitude_quaternion(link, t, tm.q, tm.omega)
        elif mid == ID["LOCAL_POSITION_NED"]:
            mio.send_local_position_ned(link, t, tm.pos, tm.vel)
        elif mid == ID["ODOMETRY"]:
            e = self.vehicle.estimate
            mio.send_odometry(link, t, tm.pos, tm.q, tm.vel, tm.omega, max(max(e.position_error) ** 2, 1e-6),
                              max(max(e.velocity_error) ** 2, 1e-6), max(max(e.attitude_error) ** 2, 1e-6))
        elif mid == ID["HIGHRES_IMU"]:
            amsl = self._geodetic(self.x[1:4])[2]
            mio.send_highres_imu(link, t, tm.accel_body, tm.gyro_raw, tm.mag_body, pressure_hpa(amsl), amsl)
        elif mid == ID["ATTITUDE_TARGET"]:
            mio.send_attitude_target(link, t, fs.q_sp, fs.rate_sp if np.all(np.isfinite(fs.rate_sp))
                                     else np.nan_to_num(fs.rate_sp), fs.thrust_sp)
        elif mid == ID["EXTENDED_SYS_STATE"]:
            mio.send_extended_sys_state(link, t, fs.landed_state)
        elif mid == ID["SYS_STATUS"]:
            mio.send_sys_status(link, t, fs.can_arm(t), 16200, 100)
        elif mid == ID["BATTERY_STATUS"]:
            mio.send_battery_status(link, t, 16200, 100)
        elif mid == ID["SYSTEM_TIME"]:
            mio.send_system_time(link, t, self.epoch_us + mio.boot_us(t))
        elif mid == ID["GLOBAL_POSITION_INT"]:
            lat, lon, alt = tm.geodetic
            mio.send_global_position_int(link, t, lat, lon, alt, fs.home[2] - tm.pos[2], tm.vel, tm.euler[2])
        elif mid == ID["HOME_POSITION"]:
            lat, lon, alt = self._geodetic(fs.home)
            mio.send_home_position(link, t, lat, lon, alt, fs.home)
        elif mid == ID["TIMESYNC"]:
            mio.send_timesync(link, t, 0, int(round(t * 1e9)))
        elif mid == ID["VFR_HUD"]:
            mio.send_vfr_hud(link, t, math.hypot(tm.vel[0], tm.vel[1]), int(math.degrees(tm.euler[2]) % 360),
                             int(round(100 * fs.thrust_sp)), tm.geodetic[2], -tm.vel[2])
        elif mid == ID["ALTITUDE"]:
            mio.send_altitude(link, t, tm.geodetic[2], -tm.pos[2], fs.home[2] - tm.pos[2])
        elif mid == ID["GPS_RAW_INT"]:
            lat, lon, alt = tm.geodetic
            mio.send_gps_raw_int(link, t, lat, lon, alt, tm.vel, tm.euler[2])
        elif mid == ID["SERVO_OUTPUT_RAW"]:
            mio.send_servo_output_raw(link, t, self.x[13:17])
        elif mid == ID["POSITION_TARGET_LOCAL_NED"]:
            sp = fs.hold_point
            mio.send_position_target_local_ned(link, t, sp, fs.pos_ctl.velocity_sp, fs.hold_yaw)
        elif mid == ID["AUTOPILOT_VERSION"]:
            mio.send_autopilot_version(link, t, self.uid)
        else:
            return self._send_more(link, mid, tm)
        return True

    def _send_more(self, link: mio.Link, mid: int, tm: Telemetry) -> bool:
        """The streams PX4 sends besides state: sensors, status, identification; False if no such stream."""
        t, fs, x = self.t, self.fs, self.x
        if mid == ID["HIL_STATE_QUATERNION"]:
            lat, lon, alt = self._geodetic(x[1:4])
            r = mrp_to_dcm(x[7:10])
            accel_ned = (x[4:7] - self.prev_vel) / TICK
            accel_ned[2] -= self.vehicle.body.gravity
            mio.send_hil_state_quaternion(link, t, mrp_to_quat(x[7:10]), x[10:13], lat, lon, alt, x[4:7],
                                          r.T @ accel_ned)
        elif mid == ID["ESTIMATOR_STATUS"]:
            e = self.vehicle.estimate
            mio.send_estimator_status(link, t, float(np.hypot(*e.position_error[:2])) or 0.01,
                                      e.position_error[2] or 0.01)
        elif mid == ID["DISTANCE_SENSOR"]:
            mio.send_distance_sensor(link, t, self._range_distance(), DISTANCE_SENSOR_MAX)
        elif mid == ID["SCALED_PRESSURE"]:
            mio.send_scaled_pressure(link, t, pressure_hpa(self._geodetic(x[1:4])[2]))
        elif mid == ID["PING"]:
            self.ping_seq += 1
            mio.send_ping(link, t, self.ping_seq)
        elif mid == ID["MISSION_CURRENT"]:
            mio.send_mission_current(link, t)
        elif mid == ID["VIBRATION"]:
            mio.send_vibration(link, t, np.array(self.vehicle.sensors.accel_noise) * 0.1)
        elif mid == ID["OPEN_DRONE_ID_LOCATION"]:
            lat, lon, alt = tm.geodetic
            mio.send_open_drone_id_location(link, t, lat, lon, alt, fs.home[2] - tm.pos[2], tm.vel,
                                            math.degrees(tm.euler[2]))
        elif mid == ID["OPEN_DRONE_ID_SYSTEM"]:
            lat, lon, alt = self._geodetic(fs.home)
            mio.send_open_drone_id_system(link, t, lat, lon, alt, (self.epoch_us + mio.boot_us(t)) * 1e-6)
        elif mid == ID["LINK_NODE_STATUS"]:
            mio.send_link_node_status(link, t)
        elif mid == ID["TIME_ESTIMATE_TO_TARGET"]:
            mio.send_time_estimate_to_target(link, t)
        elif mid == ID["CURRENT_EVENT_SEQUENCE"]:
            mio.send_current_event_sequence(link, t, self.statustext_id)
        elif mid == ID["CURRENT_MODE"]:
            mio.send_current_mode(link, t, fs.custom_mode, fs.user_mode.custom_mode)
        else:
            return False
        return True

    def _emit_telemetry(self) -> None:
        tm, level = None, -1
        now_us = us(self.t)
        for link in self.links:
            streams = self.streams[link.name]
            if now_us < streams.earliest or link.silent:
                continue
            due = streams.due(self.t)
            if not due:
                continue
            need = LEAN if LEAN_TELEMETRY.issuperset(due) else EULER if EULER_TELEMETRY.issuperset(due) else FULL
            if need > level:
                tm, level = self._snapshot(need), need
            for mid in due:
                self._send_message(link, mid, tm)

    # ---------------------------------------------------------------- signing (PX4 of 2026-05)

    @property
    def signs(self) -> bool:
        return self.opt.px4 in SIGNING_BUILDS

    def _start_signing(self) -> None:
        """The key at boot: ``--signing-key`` (its timestamp the wall clock's now, as a key just provisioned;
        written to the state folder), else the state folder's key file (PX4 reads it at boot; a blank key
        there is no key)."""
        if not self.signs:
            return
        opt = self.opt
        if opt.signing_key is not None:
            stamp = codec.signing_timestamp(time.time())
            self._set_signing(opt.signing_key, stamp)
            if opt.state_dir is not None:
                self._write_key_file(opt.signing_key, stamp)
            return
        if opt.state_dir is None:
            return
        try:
            data = (opt.state_dir / KEY_FILE).read_bytes()
        except OSError:
            return
        if len(data) >= codec.KEY_LENGTH + 8 and data[:codec.KEY_LENGTH] != BLANK_KEY:
            self._set_signing(data[:codec.KEY_LENGTH], struct.unpack_from("<Q", data, codec.KEY_LENGTH)[0])

    def _set_signing(self, key: bytes | None, timestamp: int = 0) -> None:
        """One key for all links (None: no signing); each link's clock starts at ``timestamp``."""
        self.signing_key = key
        for link in self.links:
            link.set_signing(key, timestamp)

    def _write_key_file(self, key: bytes, timestamp: int) -> None:
        """PX4's key file (mode 0600) in the state folder, if there is one; a failure is one line, as PX4's log."""
        if self.opt.state_dir is None:
            return
        path = self.opt.state_dir / KEY_FILE
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "wb") as out:
                out.write(key + struct.pack("<Q", timestamp))
            os.chmod(path, 0o600)
        except OSError as exc:
            self.log(f"MAVLink signing: cannot write {path}: {exc.strerror or exc}")

    def _setup_signing(self, msg) -> None:
        """SETUP_SIGNING as PX4 of 2026-05 (which never answers it; its verdicts are lines of its log). It gets
        here only past the signing check: unsigned while PX4 has no key, else signed with PX4's key."""
        if not self._for_me(msg.target_system, msg.target_component, True):
            return
        if self.fs.armed:
            self.log("MAVLink signing: rejected while armed")
            return
        key = bytes(msg.secret_key)
        if key == BLANK_KEY:
            self._set_signing(None)
            self._write_key_file(BLANK_KEY, 0)
            self.log("MAVLink signing disabled")
            return
        self._set_signing(key, msg.initial_timestamp)
        self._write_key_file(key, msg.initial_timestamp)
        self.log("MAVLink signing key accepted")

    def signing_line(self) -> str:
        """The frames signing dropped per link, for the exit line ('' without a key at any time)."""
        parts = []
        for link in self.links:
            if link.signing_drops or link.signing is not None:
                kinds = ", ".join(f"{kind} {n}" for kind, n in sorted(link.signing_drops.items()))
                parts.append(f"{link.name} {link.counters['signing_dropped']}" + (f" ({kinds})" if kinds else ""))
        return "; signing dropped: " + ", ".join(parts) if parts else ""

    # ---------------------------------------------------------------- input

    def _for_me(self, target_system: int, target_component: int, allow_broadcast_system: bool = False) -> bool:
        system_ok = target_system == self.sysid or (allow_broadcast_system and target_system == 0)
        return system_ok and target_component in (self.compid, 0)

    def _handle(self, link: mio.Link, msg) -> None:
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid:
            return
        mid = msg.get_msgId()
        t = self.t
        if mid == ID["SET_ATTITUDE_TARGET"]:
            if self._for_me(msg.target_system, msg.target_component, True):
                thrust_body = getattr(msg, "thrust_body", None)
                self.fs.attitude_target(t, msg.type_mask, msg.q,
                                        (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
                                        msg.thrust, thrust_body)
        elif mid == ID["SET_POSITION_TARGET_LOCAL_NED"]:
            if self._for_me(msg.target_system, msg.target_component, True):
                self.fs.position_target(t, msg.type_mask, msg.coordinate_frame, (msg.x, msg.y, msg.z),
                                        (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw,
                                        msg.yaw_rate)
        elif mid == ID["COMMAND_LONG"]:
            if self._for_me(msg.target_system, msg.target_component):
                p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
                self._command(link, msg, msg.command, p, None)
        elif mid == ID["COMMAND_INT"]:
            if self._for_me(msg.target_system, msg.target_component):
                p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
                self._command(link, msg, msg.command, p, msg.frame)
        elif mid == ID["SET_MODE"]:
            if msg.target_system == self.sysid:
                main, sub = (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF
                result = self._set_mode(msg.base_mode, main, sub)
                mio.send_command_ack(link, t, CMD_SET_MODE, result, msg.get_srcSystem(), msg.get_srcComponent())
        elif mid == ID["TIMESYNC"]:
            if msg.tc1 == 0:
                mio.send_timesync(link, t, max(1, int(round(t * 1e9))), msg.ts1)
        elif mid == ID["PARAM_REQUEST_LIST"]:
            if self._for_me(msg.target_system, msg.target_component):
                self._send_all_params(link)
        elif mid == ID["PARAM_REQUEST_READ"]:
            if self._for_me(msg.target_system, msg.target_component):
                self._param_read(link, mio.decode_param_id(msg.param_id), msg.param_index)
        elif mid == ID["PARAM_SET"]:
            if self._for_me(msg.target_system, msg.target_component):
                self._param_set(link, mio.decode_param_id(msg.param_id), msg.param_value, msg.param_type)
        elif mid == ID["SETUP_SIGNING"]:
            if self.signs:
                self._setup_signing(msg)

    def _set_mode(self, base_mode: float, main: float, sub: float) -> int:
        if not math.isfinite(base_mode) or not int(base_mode) & 1:
            return fsm.DENIED
        mode = mode_from_px4(int(main) if math.isfinite(main) else -1, int(sub) if math.isfinite(sub) else 0)
        return self.fs.command_mode(self.t, mode)

    def _command(self, link: mio.Link, msg, command: int, p, frame: int | None) -> None:
        result = self._command_result(link, command, p, frame)
        mio.send_command_ack(link, self.t, command, result, msg.get_srcSystem(), msg.get_srcComponent())
        self._report()

    def _command_result(self, link: mio.Link | None, command: int, p, frame: int | None) -> int:
        """MAV_RESULT of a command (COMMAND_LONG: ``frame`` None; COMMAND_INT; Zenoh VehicleCommand: ``link``
        None, where the link's stream commands are unsupported)."""
        t, fs = self.t, self.fs
        result = fsm.UNSUPPORTED
        if frame is not None and frame not in COMMAND_FRAMES:
            result = 9
        elif command == CMD_ARM:
            result = fs.command_arm(t, p[0], p[1])
        elif command == CMD_SET_MODE:
            result = self._set_mode(p[0], p[1], p[2])
        elif command == CMD_LAND:
            result = fs.command_mode(t, Mode.LAND)
        elif command == CMD_RTL:
            result = fs.command_mode(t, Mode.RTL)
        elif command == CMD_TAKEOFF:
            alt = p[6] if frame is None else float(p[6])
            result = fs.command_takeoff(t, alt, self.params["SIH_LOC_H0"])
        elif link is None:
            pass
        elif command == CMD_SET_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            extra_ok = all(v == 0 or not math.isfinite(v) for v in (p[2], p[3])) and (p[6] == 0)
            ok = extra_ok and math.isfinite(p[1]) and self.streams[link.name].set_interval(msg_id, p[1], t)
            result = fsm.ACCEPTED if ok else fsm.FAILED
            if ok:
                period = self.opt.lockstep_period + 1e-9
                link.frame_ids = frozenset(m for m, iv in self.streams[link.name].intervals.items() if iv <= period)
        elif command == CMD_GET_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            mio.send_message_interval(link, t, msg_id & 0xFFFF, self.streams[link.name].interval_us(msg_id))
            result = fsm.ACCEPTED
        elif command in (CMD_REQUEST_MESSAGE, CMD_REQUEST_CAPABILITIES):
            msg_id = ID["AUTOPILOT_VERSION"] if command == CMD_REQUEST_CAPABILITIES else (
                int(p[0]) if math.isfinite(p[0]) else -1)
            ok = msg_id != ID["HEARTBEAT"] and self._send_message(link, msg_id, self._snapshot())
            result = fsm.ACCEPTED if ok else fsm.DENIED
        return result

    def _handle_zenoh(self, item) -> None:
        """One message of PX4's Zenoh bridge, as PX4's uORB subscribers take it (stamped on receipt)."""
        fs, m, topic = self.fs, item.msg, item.topic
        if topic == "vehicle_command":
            if self._for_me(m.target_system, m.target_component, True):
                p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
                result = self._command_result(None, m.command, p, None)
                self.zenoh.send_ack(self.t, m.command, result, m.source_system, m.source_component)
        elif topic == "offboard_control_mode":
            fs.offboard_mode(self.t, zenoh_io.offboard_level(m))
        elif topic == "vehicle_thrust_setpoint":
            fs.thrust_torque_setpoint(thrust_body=m.xyz)
        elif topic == "vehicle_torque_setpoint":
            fs.thrust_torque_setpoint(torque=m.xyz)
        elif topic == "vehicle_rates_setpoint":
            fs.rates_setpoint((m.roll, m.pitch, m.yaw), m.thrust_body)
        elif topic == "trajectory_setpoint":
            fs.trajectory_setpoint(m.position, m.velocity, m.acceleration, m.yaw, m.yawspeed)

    def _send_all_params(self, link: mio.Link) -> None:
        p, t = self.params, self.t
        count = len(p.names)
        mio.send_param_value(link, t, "_HASH_CHECK", p.hash(), 5, count, -1)
        for index, name in enumerate(p.names):
            mio.send_param_value(link, t, name, p[name], p.specs[name].kind, count, index)

    def _param_read(self, link: mio.Link, name: str, index: int) -> None:
        p = self.params
        if index >= 0:
            if index >= len(p.names):
                return
            name = p.names[index]
        elif name == "_HASH_CHECK":
            mio.send_param_value(link, self.t, name, p.hash(), 5, len(p.names), -1)
            return
        if name not in p:
            return
        mio.send_param_value(link, self.t, name, p[name], p.specs[name].kind, len(p.names), p.index(name))

    def _param_set(self, link: mio.Link, name: str, wire_value: float, kind: int) -> None:
        p = self.params
        if name not in p or kind != p.specs[name].kind:
            return
        value = mio.float_as_int32(wire_value) if kind == 6 else wire_value
        p.set(name, value, kind)
        self._apply_params()
        for out in self.links:
            mio.send_param_value(out, self.t, name, p[name], kind, len(p.names), p.index(name))

    def _apply_params(self) -> None:
        p = self.params
        sih = {n: p[n] for n in SIH_PARAMS}
        if sih != self._sih_values:
            self._sih_values = sih
            self.vehicle = vehicle_from_values(self.vehicle, sih)
            self.plant.set_vehicle(self.vehicle)
            self.estimator.configure(self.vehicle, p["IMU_GYRO_CUTOFF"])
        elif p["IMU_GYRO_CUTOFF"] != self.estimator.gyro_cutoff_hz:
            self.estimator.configure(self.vehicle, p["IMU_GYRO_CUTOFF"])
        sysid, compid = int(p["MAV_SYS_ID"]), int(p["MAV_COMP_ID"])
        if (sysid, compid) != (self.sysid, self.compid):
            self.sysid, self.compid = sysid, compid
            for link in self.links:
                link.set_ids(sysid, compid)

    def poll_input(self, readable: list | None = None) -> None:
        """Handle every datagram waiting on any link (no blocking); ``readable``: the links select found
        readable just before (default: ask select), the others are read only for delayed messages due."""
        if readable is None:
            readable = self.wait(0.0)
        for link in self.links:
            if link not in readable and not link.inbox:
                continue
            for msg in link.receive(self.t):
                try:
                    self._handle(link, msg)
                except Exception as exc:  # a malformed field must never stop the mock
                    link.counters["malformed"] += 1
                    if not self.opt.quiet:
                        print(f"[sitl_mock] dropped {msg.get_type()}: {exc!r}", file=sys.stderr, flush=True)
        if self.zenoh is not None:
            for item in self.zenoh.receive(self.t):
                try:
                    self._handle_zenoh(item)
                except Exception as exc:  # a malformed field must never stop the mock
                    self.zenoh.counters["malformed"] += 1
                    if not self.opt.quiet:
                        print(f"[sitl_mock] dropped Zenoh {item.topic}: {exc!r}", file=sys.stderr, flush=True)
        self._report()

    # ---------------------------------------------------------------- clock

    def tick(self) -> None:
        """Advance the simulation by one control tick and emit what is due."""
        while self.mass_changes and self.mass_changes[0][0] <= self.t + 1e-9:
            _, mass = self.mass_changes.pop(0)
            self.vehicle = self.vehicle.with_mass(mass)
            self.plant.set_vehicle(self.vehicle)
            self.log(f"MASS {mass:g} kg")
        stack_step = self.k % FLIGHT_STACK_EVERY == 0
        if stack_step:
            self.x_est = self.estimator.update(self.x)
            self.rotor_cmd = self.fs.step(self.t, FLIGHT_STACK_DT, self.x_est, self._range_distance())
            self.x[13:17] = self.plant.motor_step(self.x[13:17], self.rotor_cmd, FLIGHT_STACK_DT)
        self.prev_vel = self.x[4:7].copy()
        self.x = self.plant.advance_held(self.x, self.x[13:17], PHYSICS_DT, PHYSICS_PER_TICK)
        self.k += 1
        self.t = self.k * TICK
        if stack_step:                  # only the flight stack and the input handling change what it reports
            self._report()
        self._emit_telemetry()
        if self.zenoh is not None:
            self._emit_zenoh()
        for link in self.links:
            if link.outbox:
                link.flush(self.t)

    def _emit_zenoh(self) -> None:
        self.zenoh.emit(self.t, lambda imu: self._snapshot(FULL if imu else EULER), self.fs, self.sysid, self.compid)

    def wait(self, timeout: float) -> list:
        """Block up to ``timeout`` [s] until a link is readable; the readable links (all of them on an error)."""
        try:
            return select.select(self.pacers, [], [], max(0.0, timeout))[0]
        except (InterruptedError, ValueError, OSError):
            return self.pacers

    def run(self) -> None:
        warm_up(self.vehicle)
        self.cpu_start = time.process_time()
        self._report()
        if self.opt.lockstep:
            self._run_lockstep()
        else:
            self._run_realtime()

    def _run_realtime(self) -> None:
        speed = self.opt.speed
        wall0 = time.monotonic()
        while self.running and self.t < self.opt.duration:
            self.poll_input()
            target = (time.monotonic() - wall0) * speed
            budget_end = time.monotonic() + 0.005
            while self.t + TICK <= target + 1e-12 and time.monotonic() < budget_end:
                self.tick()
            self.wait((self.t + TICK - (time.monotonic() - wall0) * speed) / speed)

    def _run_lockstep(self) -> None:
        """One period per setpoint of the client. Serial: each period waits for the answer to the frame
        (the per-period telemetry) just sent, and applies it. Pipelined: each period waits for the
        answer to the frame before, by its stamp (time_boot_ms = the answered telemetry's time, as the
        companion stamps its setpoints), and applies it: a link with one period of latency, and the
        client computes the next answer while the mock simulates this period."""
        period = self.opt.lockstep_period
        ticks_per_period = max(1, int(round(period / TICK)))
        grace = self.opt.lockstep_grace
        lag = 1 if self.opt.lockstep_pipeline else 0
        pacers = self.pacers
        while self.running and not (any(link.counters["datagrams"] for link in self.links)
                                    or (self.zenoh is not None and self.zenoh.heard)):
            for link in self.links:
                self._send_message(link, ID["HEARTBEAT"], self.telemetry)
            self.wait(0.25)
            self.poll_input()
        self._emit_telemetry()
        if self.zenoh is not None:
            self._emit_zenoh()
        first_frame_t = self.t
        consumed = sum(p.setpoints_received for p in pacers)
        lost_at_start = deque([0] * (lag + 2), maxlen=lag + 2)     # frames lost, at each recent period start
        while self.running and self.t < self.opt.duration:
            start = now = time.monotonic()
            deadline = start + grace
            spin_until = start + self.opt.lockstep_spin
            lost_at_start.append(sum(p.frames_lost for p in pacers))
            answered_t = self.t - lag * period                     # the time of the frame this period answers
            # No wait when that frame was lost (simulated loss: no answer will come) or never sent.
            wait = lost_at_start[-1 - lag] == lost_at_start[-2 - lag] and answered_t > first_frame_t - 1e-9
            hold_from_ms = (answered_t + 0.5 * period) * 1e3
            if lag:
                self._hold_setpoints(hold_from_ms)
            received = consumed
            readable = self._first_wait(spin_until, deadline) if wait else None
            while wait:
                self.poll_input(readable)
                now = time.monotonic()
                if lag:
                    answered = any(p.newest_stamp_ms >= hold_from_ms - period * 1e3 for p in pacers)
                else:
                    received = sum(p.setpoints_received for p in pacers)
                    answered = received > consumed
                if answered or now >= deadline:
                    self.graces += not answered
                    break
                readable = self.wait(0.0 if now < spin_until else deadline - now)
            if lag:
                self._hold_setpoints(hold_from_ms, trailing=wait and not answered)
                self.poll_input([] if wait and answered else None)      # hand over what the new limit allows
            elif not wait:
                self.poll_input()
                received = sum(p.setpoints_received for p in pacers)
            consumed = received
            for _ in range(ticks_per_period):
                self.tick()

    def _first_wait(self, spin_until: float, deadline: float) -> list | None:
        """The links readable at a period's start, after waiting for one as the period's waits do (serial
        lockstep: the answer to the telemetry just sent cannot be there yet); None, to poll all of them, while
        a link holds delayed messages."""
        if any(p.inbox for p in self.pacers):
            return None
        now = time.monotonic()
        return self.wait(0.0 if now < spin_until else deadline - now)

    def _hold_setpoints(self, stamp_ms: float, trailing: bool = False) -> None:
        """Let the links hand over only setpoints stamped before ``stamp_ms`` [ms] and what came before
        each; what came after the last, too, if ``trailing`` (the client did not answer in time)."""
        for pacer in self.pacers:
            pacer.hold_from_ms = stamp_ms
            pacer.hold_trailing = not trailing

    def close(self) -> None:
        for link in self.links:
            link.close()
        if self.zenoh is not None:
            self.zenoh.close()

    def cpu_line(self) -> str:
        """Simulated time and the CPU the loop used (after the warm-up), for the exit line."""
        cpu = time.process_time() - self.cpu_start if self.cpu_start is not None else 0.0
        return (f"simulated {self.t:.2f} s; cpu {cpu:.2f} s after start-up, {time.process_time():.2f} s in all"
                + (f"; lockstep periods advanced without a setpoint after the grace: {self.graces}"
                   if self.opt.lockstep else "") + self.signing_line())


def pressure_hpa(amsl_m: float) -> float:
    """Standard-atmosphere pressure [hPa] at ``amsl_m`` metres above sea level."""
    return 1013.25 * (1.0 - 2.25577e-5 * amsl_m) ** 5.25588


DISTANCE_SENSOR_MAX = 100.0     # m (SIH_DISTSNSR_MAX)


def warm_up(vehicle: Vehicle) -> None:
    """Run every compiled kernel of the flight stack and the plant once on a throwaway vehicle.

    The first call of a numba function compiles it (seconds on a fresh checkout); doing it
    before the links open keeps a lockstep client from seeing the simulator stall mid-flight.
    """
    mrp.warm_up()
    plant = Plant(vehicle, Disturbance("paper"))
    fs = FlightStack(Parameters(vehicle_values(vehicle)), boot_checks_time=0.0)
    estimator = Estimator(vehicle, FLIGHT_STACK_DT, 40.0)
    x = plant.initial_state()
    t = 0.0

    def run(ticks: int) -> None:
        nonlocal x, t
        for _ in range(ticks):
            u = fs.step(t, FLIGHT_STACK_DT, estimator.update(x))
            x = plant.advance(x, u, PHYSICS_DT, int(round(FLIGHT_STACK_DT / PHYSICS_DT)))
            t += FLIGHT_STACK_DT

    fs.command_mode(t, Mode.POSCTL)
    fs.command_arm(t, 1.0, 0.0)
    run(5)
    fs.attitude_target(t, 7, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), 0.6, np.zeros(3))
    fs.command_mode(t, Mode.OFFBOARD)
    run(5)
    fs.attitude_target(t, 128, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), 0.6, np.zeros(3))
    run(5)
    control.attitude_from_thrust(np.array([0.0, 0.0, -0.5]), 0.0)
    nan3 = np.full(3, math.nan)
    control.PositionControl().update(fs.params, x[1:4], x[4:7], np.zeros(3), nan3, nan3, 12.0, 1.5, TICK, 0.5)
