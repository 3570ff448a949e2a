"""The autopilot as seen over MAVLink: heartbeat and mode, commands, telemetry, time.

Pure bookkeeping fed with decoded messages and a clock; the only output is through
``MavLink`` send functions. PX4 modes are decoded from ``custom_mode`` (facts §4):
pymavlink's ``flightmode`` misreads PX4's OFFBOARD with base_mode 129.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.mrp import quat_to_dcm, quat_to_mrp
from companion.state import VehicleState

MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_IN_PROGRESS = 5
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9
LANDED_STATE_ON_GROUND = 1
FORCE_DISARM_MAGIC = 21196
REALTIME_RATE_TOLERANCE = 0.05    # an autopilot clock within 5 % of our clock's rate counts as real time

MSG_ODOMETRY = 331
MSG_ATTITUDE_QUATERNION = 31
MSG_LOCAL_POSITION_NED = 32
MSG_EXTENDED_SYS_STATE = 245
# Streams PX4 sends at 10-100 Hz on an onboard link that the control loop does not use
# (ATTITUDE, HIGHRES_IMU, GLOBAL_POSITION_INT, ATTITUDE_TARGET, SERVO_OUTPUT_RAW, ALTITUDE,
# VFR_HUD, POSITION_TARGET_LOCAL_NED).
FAST_UNUSED_STREAMS = (30, 105, 33, 83, 36, 141, 74, 85)

PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                  7: "STABILIZED", 8: "RATTITUDE", 10: "TERMINATION", 11: "ALTITUDE_CRUISE"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                      8: "FOLLOW_TARGET", 9: "PRECLAND", 10: "VTOL_TAKEOFF"}
PX4_MODES = {"OFFBOARD": (6, 0), "HOLD": (4, 3), "LAND": (4, 6), "POSCTL": (3, 0)}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """custom_mode of a PX4 main/sub mode: (sub << 24) | (main << 16)."""
    return (sub << 24) | (main << 16)


def decode_px4_mode(base_mode: int, custom_mode: int) -> tuple[int, int, str]:
    """(main, sub, name) of a PX4 heartbeat; name "UNKNOWN" without the custom-mode flag."""
    if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return 0, 0, "UNKNOWN"
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    name = PX4_MAIN_MODES.get(main, f"MODE{main}")
    if main == 4:
        name = "AUTO." + PX4_AUTO_SUB_MODES.get(sub, str(sub))
        if sub == 3:
            name = "HOLD"
    return main, sub, name


@dataclass
class AutopilotStatus:
    """The autopilot's last heartbeat and landed state (wall clock ``now`` in s)."""

    system: int = 0
    component: int = 0
    autopilot: int = 0
    vehicle_type: int = 0
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    main_mode: int = 0
    sub_mode: int = 0
    mode: str = "UNKNOWN"
    armed: bool = False
    landed_state: int = 0
    last_heartbeat: float | None = None
    heartbeats: int = 0

    def on_heartbeat(self, msg, now: float) -> bool:
        """Record a heartbeat; True if mode or arming changed."""
        before = (self.mode, self.armed)
        self.system, self.component = msg.get_srcSystem(), msg.get_srcComponent()
        self.autopilot, self.vehicle_type = msg.autopilot, msg.type
        self.base_mode, self.custom_mode, self.system_status = msg.base_mode, msg.custom_mode, msg.system_status
        self.main_mode, self.sub_mode, self.mode = decode_px4_mode(msg.base_mode, msg.custom_mode)
        self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        self.last_heartbeat = now
        self.heartbeats += 1
        return (self.mode, self.armed) != before

    @property
    def in_offboard(self) -> bool:
        return self.main_mode == 6

    def is_mode(self, name: str) -> bool:
        main, sub = PX4_MODES[name]
        return self.main_mode == main and (main != 4 or self.sub_mode == sub)


def is_autopilot_heartbeat(msg) -> bool:
    """A heartbeat from an autopilot's component 1 (not a GCS, not an onboard computer)."""
    return (msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1
            and msg.autopilot != 8 and msg.type not in (6, 18))


# -- commands ----------------------------------------------------------------------------------
@dataclass
class PendingCommand:
    name: str
    command: int
    params: tuple
    sent_at: float
    attempts: int = 1


@dataclass
class CommandResult:
    name: str
    command: int
    result: int | None      # MAV_RESULT, None = no ack after every retry


class CommandSender:
    """COMMAND_LONG with ack matching and retries (timeout and retries per config).

    One command per MAV_CMD id in flight (an ack names only the id). A new request for the
    same id replaces it, unless ``queue`` is set: then it waits for the one in flight to end
    (SET_MESSAGE_INTERVAL for several messages). ``results`` collects every final outcome
    for the caller to read and clear.
    """

    def __init__(self, link, timeout: float = 0.5, retries: int = 3):
        self.link = link
        self.timeout = timeout
        self.retries = retries
        self.pending: dict[int, PendingCommand] = {}
        self.queued: dict[int, list[PendingCommand]] = {}
        self.results: list[CommandResult] = []

    def send(self, name: str, command: int, params: tuple, now: float, queue: bool = False) -> None:
        if queue and command in self.pending:
            waiting = [c for c in self.queued.get(command, []) if c.name != name]
            self.queued[command] = waiting + [PendingCommand(name, command, params, now)]
            return
        self.pending[command] = PendingCommand(name, command, params, now)
        self.link.send_command_long(command, params, 0)

    def _finish(self, command: int, result: CommandResult, now: float) -> None:
        del self.pending[command]
        self.results.append(result)
        waiting = self.queued.get(command)
        if waiting:
            nxt = waiting.pop(0)
            self.send(nxt.name, command, nxt.params, now)

    def on_ack(self, msg, now: float = 0.0) -> CommandResult | None:
        pending = self.pending.get(msg.command)
        if pending is None:
            return None
        if msg.result == MAV_RESULT_IN_PROGRESS:
            pending.sent_at = math.inf
            return None
        result = CommandResult(pending.name, msg.command, msg.result)
        self._finish(msg.command, result, now)
        return result

    def poll(self, now: float) -> None:
        for command, pending in list(self.pending.items()):
            if now - pending.sent_at < self.timeout:
                continue
            if pending.attempts > self.retries:
                self._finish(command, CommandResult(pending.name, command, None), now)
                continue
            pending.attempts += 1
            pending.sent_at = now
            self.link.send_command_long(command, pending.params, min(pending.attempts - 1, 255))

    # PX4 commands by name.
    def set_mode(self, name: str, now: float) -> None:
        main, sub = PX4_MODES[name]
        self.send(name.lower(), MAV_CMD_DO_SET_MODE, (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub), now)

    def arm(self, now: float) -> None:
        self.send("arm", MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), now)

    def disarm(self, now: float, force: bool = False) -> None:
        self.send("disarm", MAV_CMD_COMPONENT_ARM_DISARM, (0.0, FORCE_DISARM_MAGIC if force else 0.0), now)

    def set_message_interval(self, message_id: int, rate_hz: float, now: float) -> None:
        interval = 1e6 / rate_hz if rate_hz > 0 else -1.0
        self.send(f"interval {message_id}", MAV_CMD_SET_MESSAGE_INTERVAL, (message_id, interval), now, queue=True)


# -- telemetry ---------------------------------------------------------------------------------
@dataclass
class TelemetryLimits:
    max_position: float = 1e4
    max_speed: float = 50.0
    max_rate: float = 40.0


class ConsistentVelocity:
    """The estimate's velocity made consistent with its own position: v + LPF(d(position)/dt - v).

    The error model of the paper assumes xi_dot = v. PX4's EKF2 on SIH breaks that: its
    velocity output wanders up to 0.4 m/s from the derivative of its position output for
    seconds, while the position stays within 0.1-0.2 m of the truth (docs/derivation.md,
    "The estimate's velocity"). Below 1/``time_constant`` the derivative of the position
    wins, above it PX4's velocity. A gap, a position reset or time running backwards
    restarts the filter. 0 disables it. Times in autopilot seconds, NED.
    """

    MAX_GAP_S = 0.1

    def __init__(self, time_constant: float):
        self.time_constant = float(time_constant)
        self.bias = np.zeros(3)
        self._pos = np.zeros(3)
        self._t = -math.inf
        self._resets = -1

    def __call__(self, t: float, pos: np.ndarray, vel: np.ndarray, resets: int = 0) -> np.ndarray:
        """The consistent velocity [m/s] for the sample at ``t`` [s] (``resets``: the estimator's reset counter)."""
        if self.time_constant <= 0.0:
            return vel
        dt = t - self._t
        if resets != self._resets or not 0.0 < dt <= self.MAX_GAP_S:
            self.bias[:] = 0.0
        else:
            gain = dt / (self.time_constant + dt)
            for i in range(3):
                self.bias[i] += gain * ((pos[i] - self._pos[i]) / dt - vel[i] - self.bias[i])
        self._pos[:] = pos
        self._t = t
        self._resets = resets
        return vel + self.bias


@dataclass
class Telemetry:
    """ODOMETRY, or ATTITUDE_QUATERNION + LOCAL_POSITION_NED, to a validated ``VehicleState``.

    ``update(msg)`` returns True when a fresh state is ready: ``state`` and ``time``
    (autopilot time since boot, s). Rejected samples are counted by reason.
    """

    limits: TelemetryLimits = field(default_factory=TelemetryLimits)
    source: str = "odometry"
    velocity_filter: ConsistentVelocity = field(default_factory=lambda: ConsistentVelocity(0.0))
    state: VehicleState | None = None
    time: float = -math.inf
    rejected: dict = field(default_factory=dict)
    accepted: int = 0
    odometry_seen: int = 0
    _position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _position_time: float = -math.inf

    def _reject(self, reason: str) -> bool:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return False

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def _accept(self, t: float, pos, vel, q, omega, resets: int = 0) -> bool:
        if not t > self.time:
            return self._reject("old timestamp")
        values = (*pos, *vel, *q, *omega)
        if not all(math.isfinite(v) for v in values):
            return self._reject("not finite")
        p = np.array(pos, dtype=np.float64)
        v = np.array(vel, dtype=np.float64)
        w = np.array(omega, dtype=np.float64)
        quat = np.array(q, dtype=np.float64)
        qn = float(np.sqrt(quat @ quat))
        if not 0.9 < qn < 1.1:
            return self._reject("quaternion not unit")
        if float(np.abs(p).max()) > self.limits.max_position:
            return self._reject("position out of range")
        if float(np.sqrt(v @ v)) > self.limits.max_speed:
            return self._reject("velocity out of range")
        if float(np.sqrt(w @ w)) > self.limits.max_rate:
            return self._reject("body rate out of range")
        self.state = VehicleState(p, self.velocity_filter(t, p, v, resets), quat_to_mrp(quat / qn), w)
        self.time = t
        self.accepted += 1
        return True

    def update(self, msg) -> bool:
        kind = msg.get_type()
        if kind == "ODOMETRY":
            self.odometry_seen += 1
            if self.source != "odometry":
                return False
            vel = (msg.vx, msg.vy, msg.vz)
            if msg.child_frame_id in (MAV_FRAME_BODY_FRD, MAV_FRAME_BODY_NED):
                if all(math.isfinite(v) for v in msg.q) and any(msg.q):
                    vel = tuple(quat_to_dcm(np.array(msg.q, dtype=np.float64)) @ np.array(vel))
            return self._accept(msg.time_usec * 1e-6, (msg.x, msg.y, msg.z), vel, msg.q,
                                (msg.rollspeed, msg.pitchspeed, msg.yawspeed), getattr(msg, "reset_counter", 0))
        if self.source != "attitude_position":
            return False
        if kind == "LOCAL_POSITION_NED":
            values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if not all(math.isfinite(v) for v in values):
                return self._reject("not finite")
            self._position[:] = values[:3]
            self._velocity[:] = values[3:]
            self._position_time = msg.time_boot_ms * 1e-3
            return False
        if kind == "ATTITUDE_QUATERNION":
            t = msg.time_boot_ms * 1e-3
            if not abs(t - self._position_time) < 0.2:
                return self._reject("no recent position")
            return self._accept(t, self._position, self._velocity, (msg.q1, msg.q2, msg.q3, msg.q4),
                                (msg.rollspeed, msg.pitchspeed, msg.yawspeed))
        return False


# -- time --------------------------------------------------------------------------------------
@dataclass
class TimeSync:
    """TIMESYNC offset of the autopilot's boot clock from our monotonic clock (ns), with its drift.

    ``offset_ns`` = autopilot ns - our ns, from the reply with the smallest round trip
    among the last ``window`` replies. The offsets of the window, fitted by a line against
    our clock, give the autopilot clock's rate: PX4 SITL's clock runs about 0.5 % slow,
    lockstep and speed factors run it at another speed altogether. ``realtime`` says
    whether that rate is within ``REALTIME_RATE_TOLERANCE`` of ours; only then does
    ``autopilot_time`` (the fitted line, extrapolated) date a sample.
    """

    window: int = 10
    samples: list = field(default_factory=list)
    offset_ns: int | None = None
    rtt_ns: int | None = None
    drift: float = 0.0
    realtime: bool = False
    _line: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def on_reply(self, tc1: int, ts1: int, now_ns: int) -> None:
        rtt = now_ns - ts1
        if rtt < 0 or tc1 <= 0:
            return
        mid = (ts1 + now_ns) // 2
        self.samples.append((rtt, tc1 - mid, mid))
        del self.samples[:-self.window]
        self.rtt_ns, self.offset_ns, _ = min(self.samples)
        if len(self.samples) < 3:
            return
        t = np.array([m for _, _, m in self.samples], dtype=np.float64)
        offsets = np.array([o for _, o, _ in self.samples], dtype=np.float64)
        t0 = t[-1]
        slope, intercept = np.polyfit(t - t0, offsets, 1)
        self.drift = float(slope)
        self._line = (t0, float(intercept), float(slope))
        self.realtime = abs(self.drift) < REALTIME_RATE_TOLERANCE

    def autopilot_time(self, now_ns: int) -> float | None:
        """The autopilot's time since boot [s] now, if an offset is known."""
        if self.offset_ns is None:
            return None
        if not self.realtime:
            return (now_ns + self.offset_ns) * 1e-9
        t0, intercept, slope = self._line
        return (now_ns + intercept + slope * (now_ns - t0)) * 1e-9
