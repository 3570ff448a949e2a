"""The companion's main loop: telemetry -> controller -> SET_ATTITUDE_TARGET, supervised.

One thread. Each pass waits for the socket (at most a few ms), decodes every
waiting message, and if a fresh state arrived runs one control step on it (time
from the autopilot's timestamp) and sends one setpoint. Wall-clock work (heartbeat,
TIMESYNC, status line, log flush, supervision) runs between passes.

The parts: ``MessageRouter`` (received messages), ``FlightSequence`` (the pure sequence and
supervisor), ``ControlStep`` (controller to setpoint, log record), ``Operator`` (output and
prompt), ``Interrupts`` (signals), ``LiveStream`` (``--live-udp``) and ``report`` (status, summary).
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.console import EXIT_FAILED as EXIT_ABORTED
from companion.console import EXIT_OK
from companion.control.protocol import Controller
from companion.flight import report
from companion.flight.control_step import ControlStep
from companion.flight.flightlog import TlogWriter, new_log_path
from companion.flight.interrupts import Interrupts
from companion.flight.live import LiveStream
from companion.flight.mission import Mission
from companion.flight.operator import Operator
from companion.flight.scheduling import set_realtime
from companion.flight.sequence import Action, ActionKind, Command, FlightSequence, Phase, SetpointKind
from companion.flight.settings import CompanionConfig
from companion.mavlink import codec
from companion.mavlink.link import MAV_COMP_ID_ONBOARD_COMPUTER, MavLink
from companion.mavlink.px4 import Mode, mavlink2
from companion.mavlink.router import MessageRouter
from companion.mavlink.system import (
    FAST_UNUSED_STREAMS,
    LANDED_STATE_ON_GROUND,
    AutopilotStatus,
    CommandSender,
    ConsistentVelocity,
    Telemetry,
    TelemetryLimits,
    TimeSync,
    is_autopilot_heartbeat,
    set_mode_params,
)

LOG_BYTES_PER_STEP = 800       # a control step's records in the .tlog (about 610 measured at 100 Hz), with room
LOG_MARGIN_BYTES = 8 << 20     # beside the flight's own records
HOME_WAIT_S = 3.0
HELD_TORQUE_WARN_S = 0.5       # s of COM_OF_LOSS_T above which the torque level warns

@dataclass
class Options:
    """Command-line options of one run."""

    connect: str
    controller: str = "msmc"
    rate: float = 100.0
    log_dir: Path = Path("logs")
    sysid: int | None = None
    compid: int = MAV_COMP_ID_ONBOARD_COMPUTER
    baud: int = 57600
    dry_run: bool = False
    yes: bool = False
    live_udp: tuple[str, int] | None = None
    quiet: bool = False
    config_file: str = "config/companion.toml"
    log_level: str = "info"
    log_file: bool = False
    repeat: int = 1
    signing_key: str | None = None
    speed: float = 1.0                 # the autopilot's seconds per wall second (--speed)
    control: str = "rates"             # "rates" (body rates + thrust) or "torque" (Zenoh: torque + thrust)
    parameters: str | None = None      # MAVLink connection the torque level reads CA_*/SIH_* over (--parameters)
    realtime: int | None = None        # SCHED_FIFO priority of the process (--realtime), None: normal priority

    @property
    def zenoh(self) -> bool:
        """True for PX4's Zenoh bridge (``zenoh:LOCATOR``, ``zenoh+client:LOCATOR``), else MAVLink."""
        return is_zenoh_url(self.connect)


def is_zenoh_url(url: str) -> bool:
    return url.startswith(("zenoh:", "zenoh+client:"))


class Companion:
    """One flight: connect, check, fly the mission, land, disarm, summarise."""

    def __init__(self, options: Options, cfg: CompanionConfig, controller: Controller, mission: Mission):
        self.opt = options
        self.cfg = cfg
        self.mission = mission
        self.status = AutopilotStatus()
        self.flight = FlightSequence(mission, cfg, self.status)
        tl = cfg.telemetry
        source = "attitude_position" if tl.source == "attitude_position" else "odometry"
        self.telemetry = Telemetry(TelemetryLimits(tl.max_position, tl.max_speed, tl.max_rate), source,
                                   velocity_filter=ConsistentVelocity(tl.velocity_from_position_s))
        self.timesync = TimeSync()
        self.step = ControlStep(controller, cfg, options.rate, self.timesync, self.status, options.control)
        self.operator = Operator(options.quiet, options.log_level)
        self.scheduling = ""                         # what --realtime gave, said once the log is open
        self.interrupts = Interrupts()
        self.log_path = new_log_path(options.log_dir)
        self.tlog: TlogWriter | None = None
        self.link: MavLink | None = None
        self.commands: CommandSender | None = None
        self.router: MessageRouter | None = None
        self.live: LiveStream | None = None
        self._requested_attitude_position = source == "attitude_position"
        self._telemetry_requested_at = math.inf
        self.signing_store = None
        self._log_failure_handled = False

    # -- output ----------------------------------------------------------------------------
    def say(self, text: str, log: bool = True, level: int = logging.INFO) -> None:
        self.operator.say(text, log, level)

    def event(self, name: str) -> None:
        fl = self.flight
        t = fl.t_last
        self.operator.phase(name, fl.mission_time(t) if fl.t0 is not None else None,
                            int(t * 1000) if math.isfinite(t) else 0, fl.phase.code)

    # -- lifecycle ---------------------------------------------------------------------------
    def run(self) -> int:
        """Open the link (a LinkError leaves no log behind), then the log, then fly."""
        if self.opt.realtime is not None:          # before the link starts its threads, which inherit it
            refused = set_realtime(self.opt.realtime)
            self.scheduling = (f"scheduling: SCHED_FIFO priority {self.opt.realtime}" if refused is None else
                               f"scheduling: --realtime {self.opt.realtime} refused, {refused}; flying at normal "
                               "priority")
        signing = self.signing_store = None
        if self.opt.signing_key is not None:
            from companion.mavlink.signing import open_signing
            signing, self.signing_store = open_signing(self.opt.signing_key, self.opt.connect)
        if self.opt.zenoh:
            from companion.zenoh.link import ZenohLink
            self.link = ZenohLink(self.opt.connect, self.opt.sysid or 1, self.opt.compid, domain=self.cfg.zenoh.domain,
                                  subscribe_rates=self.cfg.zenoh.body_rates)
        else:
            self.link = MavLink(self.opt.connect, self.opt.sysid or 1, self.opt.compid, self.opt.baud,
                                signing=signing)
        try:
            self.tlog = TlogWriter(self.log_path)
            self.link.tlog = self.tlog.write
            if self.opt.log_file:
                self.operator.open_file(self.log_path.with_suffix(".log"))
            self.operator.link = self.link
            self.step.link = self.link
            self.commands = CommandSender(self.link, self.cfg.link.command_timeout, self.cfg.link.command_retries)
            self.router = MessageRouter(self.link, self.status, self.telemetry, self.commands, self.timesync,
                                        self._on_heartbeat, self._on_statustext)
            self.link.on_foreign = self.router.foreign
            if self.opt.live_udp is not None:
                self.live = LiveStream(self.opt.live_udp, lambda text: self.say(text, level=logging.WARNING))
            code = self._run()
        finally:
            self.interrupts.restore()
            if self.live is not None:
                self.live.close()
            self.link.close()
            if self.tlog is not None:
                self.tlog.close()
            self.operator.close()
        return code

    def _run(self) -> int:
        self.say(f"log: {self.log_path}" + (f" and {self.operator.log_file}" if self.operator.log_file else ""),
                 log=False)
        local = self.link.local_address
        if local is not None and local[1]:
            self.say(f"link: {self.opt.connect}, local UDP port {local[1]}", log=False)
        for line in report.settings_lines(self.cfg, self.step.controller, self.opt.config_file):
            self.say(line)
        if self.scheduling:
            self.say(self.scheduling, level=logging.WARNING if "refused" in self.scheduling else logging.INFO)
        self.step.warm_up(self.flight)
        if not self._wait_heartbeat():
            return EXIT_ABORTED
        if self._occupied():
            return EXIT_ABORTED
        airborne = self.status.armed
        if airborne and not self.opt.dry_run and not self.opt.yes and not self._confirm(airborne):
            self.say(f"the vehicle is armed in {self.status.mode}, in the air: not taking it over without --yes or the "
                     "operator's confirmation (a take-over holds it where it is, then lands it there)",
                     level=logging.WARNING)
            return EXIT_ABORTED
        self._request_telemetry(time.monotonic())
        if self.opt.control == "torque" and not self._read_actuators():
            return EXIT_ABORTED
        if not self._wait_ready():           # also works off what arrived meanwhile
            return EXIT_ABORTED
        if airborne and not self.opt.dry_run:
            self._wait_home()
        if getattr(self.mission, "needs_home", False) and not airborne:
            self._resolve_plan()
        problems = self._preflight_report(airborne)
        if problems:
            for p in problems:
                self.say(f"check failed: {p}", level=logging.WARNING)
            return EXIT_ABORTED
        if self.opt.dry_run:
            self.say("dry run: checks passed, no control sent")
            return EXIT_OK
        if not airborne and not self.opt.yes and not self._confirm(airborne):
            self.say("not confirmed by the operator")
            return EXIT_ABORTED
        if not self._log_ready():
            return EXIT_ABORTED
        self.interrupts.install()
        code = self._fly(airborne)
        for number in range(2, self.opt.repeat + 1):
            if code != EXIT_OK:
                break
            self.say(f"mission {number} of {self.opt.repeat}")
            self.flight = FlightSequence(self.mission, self.cfg, self.status)
            self.step.new_flight()
            if not self._wait_ready():
                return EXIT_ABORTED
            problems = self._preflight_report(False)
            if problems:
                for p in problems:
                    self.say(f"check failed: {p}", level=logging.WARNING)
                return EXIT_ABORTED
            code = self._fly(False)
        return code

    def _fly(self, airborne: bool) -> int:
        """One flight from the ready state (a take-over if ``airborne``) to its end, and its summary."""
        now = time.monotonic()
        self.flight.last_state_wall = now
        self._handle(self.flight.take_over(self.status.home, now) if airborne else self.flight.start(now), now)
        cpu_start, wall_start = time.process_time(), time.monotonic()
        code = self._loop()
        for line in report.summary_lines(self.flight, self.step, self.telemetry, self.link.bad_packets,
                                         self.timesync, time.process_time() - cpu_start,
                                         time.monotonic() - wall_start, self.log_path,
                                         self.link.drop_counts, self.router.ignored):
            self.say(line, log=True)
        return code

    # -- phases before the loop ---------------------------------------------------------------
    def _listen(self, seconds: float, stop=None):
        """Every message received for ``seconds`` [s wall] or until ``stop()``, with our HEARTBEAT going out
        at 1 Hz meanwhile."""
        deadline = time.monotonic() + seconds
        next_hb = 0.0
        while time.monotonic() < deadline and not (stop is not None and stop()):
            now = time.monotonic()
            if now >= next_hb:
                self._send_heartbeat()
                next_hb = now + 1.0 / self.opt.speed
            self.link.wait(0.05)
            yield from self.link.receive()

    def _send_heartbeat(self) -> None:
        self.link.send_heartbeat()
        if self.signing_store is not None:
            self.signing_store.keep(self.link.signing)

    def _signing_problem(self) -> str | None:
        """Why the vehicle cannot be flown with the signing we have: it signs and we have no key, or its
        frames are signed with another key (so it drops all of ours). Decided on its own frames, within
        two of its heartbeats; PX4's own refusals come later, as command results."""
        if self.link.signing is None:
            if self.link.autopilot_signed >= 2:
                return "the vehicle signs its messages; give --signing-key"
        elif self.link.autopilot_bad_signatures >= 2 and self.link.signing.accepted == 0:
            return "PX4 answers none of our signed commands: is the key the vehicle's?"
        return None

    def _wait_heartbeat(self) -> bool:
        self.say(f"waiting for a PX4 heartbeat on {self.opt.connect} "
                 f"(timeout {self.cfg.link.heartbeat_timeout:g} s)", log=False)
        for msg in self._listen(self.cfg.link.heartbeat_timeout, self._signing_problem):
            if is_autopilot_heartbeat(msg):
                if self.link.signing is None and codec.is_signed(msg.get_msgbuf()):
                    self.say("the vehicle signs its messages; give --signing-key", level=logging.ERROR)
                    return False
                self.link.latch_peer()
                self.status.on_heartbeat(msg, time.monotonic())
                self.link.set_target(self.status.system, self.status.component)
                if self.opt.sysid is None:
                    self.link.set_source(self.status.system, self.opt.compid)
                kind = "PX4" if self.status.autopilot == mavlink2.MAV_AUTOPILOT_PX4 else \
                    f"autopilot type {self.status.autopilot} (not PX4)"
                self.say(f"phase: connected to system {self.status.system} component "
                         f"{self.status.component}, {kind}, mode {self.status.mode}, "
                         f"{'armed' if self.status.armed else 'disarmed'}; we are "
                         f"{self.link.source[0]}/{self.link.source[1]}")
                return True
        problem = self._signing_problem()
        if problem is not None:
            self.say(problem, level=logging.ERROR)
            return False
        self.say(f"no PX4 heartbeat (component 1) on {self.opt.connect} within "
                 f"{self.cfg.link.heartbeat_timeout:g} s: is the vehicle connected and the address right?",
                 level=logging.ERROR)
        return False

    def _occupied(self) -> bool:
        """True (and says so) if another offboard controller flies the vehicle: it stays armed in OFFBOARD.

        Armed in OFFBOARD means setpoints reach PX4 from someone (without them PX4 falls back after
        COM_OF_LOSS_T). A companion that died leaves it so only until that fallback; one that flies
        keeps it so. Nothing but our heartbeat is sent while watching.
        """
        st = self.status
        if not (st.armed and st.in_offboard):
            return False
        wait = self.cfg.flight.takeover_wait
        self.say(f"the vehicle is armed in OFFBOARD: watching for {wait:g} s whether another offboard controller "
                 "flies it")
        for msg in self._listen(wait):
            self.router.route(msg, time.monotonic())
            if not (st.armed and st.in_offboard):
                self.say(f"PX4 fell back to {st.mode}: no other offboard controller")
                return False
        self.say(f"refused: the vehicle is still armed in OFFBOARD after {wait:g} s, so another offboard controller "
                 "is flying it; two controllers must never fly one vehicle", level=logging.ERROR)
        return True

    def _wait_home(self) -> None:
        """PX4's home position (the ground of a landing after a take-over): requested, waited for briefly."""
        if self.status.home is not None:
            return
        now = time.monotonic()
        self.commands.send("request home", mavlink2.MAV_CMD_REQUEST_MESSAGE, (mavlink2.MAVLINK_MSG_ID_HOME_POSITION,),
                           now)
        deadline = now + HOME_WAIT_S
        while self.status.home is None and time.monotonic() < deadline:
            self._pass(0.02)

    def _resolve_plan(self) -> None:
        """Build a QGC plan about PX4's home: HOME_POSITION, else the EKF origin (GPS_GLOBAL_ORIGIN), both
        requested and waited for (never the plan's plannedHomePosition). No home, or a plan the companion
        refuses about it (the geofence), is a ConfigError: one line, exit 2, before arming."""
        from companion.config import ConfigError
        from companion.flight.qgc_plan import Home
        from companion.flight.sequence import mission_trajectory
        found: dict = {}
        start = time.monotonic()
        self._send_heartbeat()
        self.commands.send("request home", mavlink2.MAV_CMD_REQUEST_MESSAGE,
                           (mavlink2.MAVLINK_MSG_ID_HOME_POSITION,), start)
        asked_origin = False
        while "HOME_POSITION" not in found and time.monotonic() < start + HOME_WAIT_S:
            self.link.wait(0.02)
            now = time.monotonic()
            for msg in self.link.receive():
                now = time.monotonic()
                kind = msg.get_type()
                if (kind in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN") and msg.get_srcSystem() == self.status.system
                        and msg.get_srcComponent() == self.status.component and (msg.latitude or msg.longitude)):
                    found[kind] = msg
                if self.router.route(msg, now):
                    self._on_fresh_state(time.perf_counter(), now)
            if not asked_origin and now > start + HOME_WAIT_S / 2:
                asked_origin = True
                self.commands.send("request origin", mavlink2.MAV_CMD_REQUEST_MESSAGE,
                                   (mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,), now)
            self.commands.poll(now)
            self._collect_results(now)
        m = self.mission
        if "HOME_POSITION" in found:
            msg = found["HOME_POSITION"]
            home = Home(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3,
                        (float(msg.x), float(msg.y), float(msg.z)), "HOME_POSITION")
        elif "GPS_GLOBAL_ORIGIN" in found:
            msg = found["GPS_GLOBAL_ORIGIN"]
            home = Home(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3, (0.0, 0.0, 0.0),
                        "GPS_GLOBAL_ORIGIN")
        else:
            raise ConfigError(f"{m.path}: no home from the autopilot (no HOME_POSITION or GPS_GLOBAL_ORIGIN within "
                              f"{HOME_WAIT_S:g} s): a plan is flown about the vehicle's home; refusing to arm")
        here = self.telemetry.state.position
        m.resolve(home, (float(here[0] - home.local[0]), float(here[1] - home.local[1])), self.cfg.geofence)
        self.flight.trajectory = mission_trajectory(m, self.cfg.flight)
        self.say(f"plan: {len(m.waypoints)} points about the home {home.latitude:.7f}, {home.longitude:.7f}, "
                 f"{home.altitude:.1f} m AMSL ({home.source})")

    def _log_ready(self) -> bool:
        """The flight log can take the flight: space for it, and what it holds so far is on the disk."""
        steps = self.opt.rate * self.flight.trajectory.duration * self.opt.repeat
        need = steps * LOG_BYTES_PER_STEP + LOG_MARGIN_BYTES
        try:
            free = shutil.disk_usage(self.log_path.parent).free
        except OSError as exc:
            free, why = 0, str(exc)
        else:
            why = f"{free / 1e6:.1f} MB free, the flight needs about {need / 1e6:.1f} MB"
        if free < need:
            self.say(f"refusing to arm: no room for the flight log in {self.log_path.parent} ({why})",
                     level=logging.ERROR)
            return False
        if not self.tlog.sync():
            self.say(f"refusing to arm: {self.tlog.error}", level=logging.ERROR)
            return False
        return True

    def _read_actuators(self) -> bool:
        """The torque level's N m -> normalised map, from PX4's actuator parameters (``[zenoh] parameters``)."""
        from companion.flight.actuators import OFFBOARD_LOSS_TIMEOUT, ActuatorSetupError, read_actuator_map
        try:
            actuator_map, source, params = read_actuator_map(self.opt.parameters or self.cfg.zenoh.parameters,
                                                             self.status.system, self.cfg)
        except ActuatorSetupError as exc:
            self.say(f"torque level: {exc}", level=logging.ERROR)
            return False
        self.step.actuator_map = actuator_map
        self.say(f"actuators: {actuator_map.describe()} ({source})")
        hold = params.get(OFFBOARD_LOSS_TIMEOUT, math.nan)
        if hold > HELD_TORQUE_WARN_S:
            self.say(f"PX4 applies the last torque for {OFFBOARD_LOSS_TIMEOUT} = {hold:g} s after setpoints stop (a "
                     f"dead companion, a lost link) before its failsafe: {OFFBOARD_LOSS_TIMEOUT} = "
                     f"{HELD_TORQUE_WARN_S:g} s limits how far the vehicle tilts and sinks meanwhile (much shorter, "
                     "and a busy link's gaps trip it)", level=logging.WARNING)
        for msg in self.link.receive():         # what arrived meanwhile: bookkeeping only, too old to fly on
            self.router.route(msg, time.monotonic())
        return True

    def _request_telemetry(self, now: float) -> None:
        """SET_MESSAGE_INTERVAL for what the loop flies on (and caps the rest); nothing in a dry run, nothing on
        Zenoh (PX4's bridge publishes at its own rates)."""
        self._telemetry_requested_at = now
        if self.opt.dry_run or self.opt.zenoh:
            return
        if self.telemetry.source == "odometry":
            self.commands.set_message_interval(mavlink2.MAVLINK_MSG_ID_ODOMETRY, self.opt.rate, now)
        else:
            self.commands.set_message_interval(mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, self.opt.rate, now)
            self.commands.set_message_interval(mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.opt.rate, now)
        self.commands.set_message_interval(mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 10.0, now)
        cap = self.cfg.telemetry.other_streams_hz
        if cap > 0:
            unused = FAST_UNUSED_STREAMS + ((mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                                             mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
                                            if self.telemetry.source == "odometry" else ())
            for message_id in unused:
                self.commands.set_message_interval(message_id, cap, now)

    def _wait_ready(self) -> bool:
        deadline = time.monotonic() + self.cfg.flight.state_timeout
        while time.monotonic() < deadline:
            self._pass(0.01)
            if self.flight.phase == Phase.READY:
                return True
        self.say(f"no valid vehicle state within {self.cfg.flight.state_timeout:g} s "
                 f"(rejected: {self.telemetry.rejected or 'none'})", level=logging.ERROR)
        return False

    def _preflight_report(self, airborne: bool) -> list[str]:
        """Print the vehicle and the mission; the problems that stop the flight (or the take-over, if ``airborne``)."""
        st, s = self.status, self.telemetry.state
        self.say(f"vehicle: system {st.system}, type {st.vehicle_type}, mode {st.mode}, "
                 f"{'ARMED' if st.armed else 'disarmed'}, landed_state {st.landed_state}, "
                 f"position {np.array2string(s.position, precision=2)} m NED, telemetry "
                 f"{self.telemetry.source}")
        m = self.mission
        top = float(-np.min(m.trajectory.sample_many(np.linspace(0, m.duration, 400))[0][:, 0, 2]))
        self.say(f"mission: {m.name}, {self.flight.trajectory.duration:.1f} s, up to {top:.1f} m above its "
                 f"ground, anchored at the vehicle's position; rate {self.opt.rate:g} Hz")
        problems = []
        if airborne and st.landed_state == LANDED_STATE_ON_GROUND:
            problems.append("the vehicle is armed on the ground: disarm it first (PX4 also disarms it by itself)")
        elif airborne:
            height = f"{st.home[2] - s.position[2]:.1f} m above home" if st.home is not None else "height unknown"
            self.say(f"the vehicle is ARMED in {st.mode} (landed_state {st.landed_state}, {height}): a take-over "
                     f"holds it where it is for {self.cfg.flight.takeover_hold:g} s, then lands it there",
                     level=logging.WARNING)
            if st.home is None:
                problems.append("no HOME_POSITION from PX4: the ground to land on is unknown, not taking over")
            if self.opt.repeat > 1:
                problems.append("--repeat flies missions from the ground; the vehicle is in the air")
        else:
            if st.landed_state not in (0, LANDED_STATE_ON_GROUND):
                problems.append(f"the vehicle is not on the ground (landed_state {st.landed_state})")
        if self.router.other_controller is not None:
            sysid, compid = self.router.other_controller
            problems.append(f"another offboard controller (system {sysid}, component {compid}) sends setpoints on "
                            "this link; two controllers must never fly one vehicle")
        if st.autopilot != mavlink2.MAV_AUTOPILOT_PX4:
            problems.append(f"autopilot type {st.autopilot} is not PX4 ({mavlink2.MAV_AUTOPILOT_PX4})")
        return problems

    def _confirm(self, airborne: bool) -> bool:
        st = self.status
        if airborne:
            return self.operator.confirm(
                f"System {st.system} is in the air in {st.mode}. Take it over in OFFBOARD, hold it where it is for "
                f"{self.cfg.flight.takeover_hold:g} s, then land it there? [y/N] ")
        level = "torque and thrust" if self.opt.control == "torque" else "body-rate"
        return self.operator.confirm(
            f"Fly mission '{self.mission.name}' on system {st.system} (mode {st.mode}) in OFFBOARD "
            f"with {level} setpoints? The vehicle will arm and take off. [y/N] ")

    # -- the loop ------------------------------------------------------------------------------
    def _loop(self) -> int:
        next_hb = next_status = next_sync = 0.0
        while self.flight.exit_code is None:
            self._pass(0.005)
            now = time.monotonic()
            if self.interrupts.take():
                self._handle(self.flight.interrupt(now), now)
            if now >= next_hb:
                self._send_heartbeat()
                next_hb = now + 1.0 / self.opt.speed
            if now >= next_sync:
                self.link.send_timesync(0, self.timesync.request(time.monotonic_ns()))
                next_sync = now + self.cfg.link.timesync_period
            if now >= next_status:
                line = report.status_line(self.flight, self.step)
                if line is not None:
                    self.say(line, log=False)
                next_status = now + 1.0
            self._handle(self.flight.tick(now), now)
            self.commands.poll(now)
            self._collect_results(now)
            self.tlog.maybe_flush(now)
            if self.tlog.error is not None and not self._log_failure_handled:
                self._log_failure_handled = True
                self._handle(self.flight.log_failed(self.tlog.error, now), now)
        return int(self.flight.exit_code)

    def _pass(self, timeout: float) -> None:
        """Wait for data, decode everything waiting, and step the controller: on the newest state while the
        autopilot's clock runs in real time (a state that waited behind a newer one is stale), else on each
        fresh state as it comes, before the next datagram is read (lockstep and speed factors: the
        simulation waits for the answer to every frame). The step's rate limit holds either way."""
        self.link.wait(timeout)
        now = time.monotonic()
        newest_only = self.timesync.realtime
        arrival = None
        for msg in self.link.receive():
            now = time.monotonic()          # when this message was read: a control step may precede it
            if self.router.route(msg, now):
                if newest_only:
                    arrival = time.perf_counter()
                else:
                    self._on_fresh_state(time.perf_counter(), time.monotonic())
        if arrival is not None:
            self._on_fresh_state(arrival, time.monotonic())
        self._maybe_fall_back_telemetry(now)
        self.commands.poll(now)
        self._collect_results(now)

    def _on_heartbeat(self, previous_mode: str, now: float) -> None:
        if self.status.mode != previous_mode and self.flight.phase not in (Phase.WAITING, Phase.READY):
            self.say(f"PX4 mode {self.status.mode}")
        self._handle(self.flight.on_heartbeat(now), now)

    def _on_statustext(self, msg, text: str) -> None:
        self.operator.px4(text.strip(), msg.severity)
        now = time.monotonic()
        self._handle(self.flight.on_statustext(text, msg.severity, now), now)

    def _on_fresh_state(self, arrival: float, now: float) -> None:
        t, state = self.telemetry.time, self.telemetry.state
        self._handle(self.flight.on_state(t, state, now), now)
        if not self.flight.streaming or not self.step.due(t, self.flight.setpoint_kind):
            return
        kind, sent = self.step.run(t, state, self.flight, arrival)
        if not sent:
            self._handle(self.flight.setpoint_refused(now), now)
            return
        if self.live is not None:
            self.live.send(t, self.flight.phase, self.step.record, kind is SetpointKind.CONTROL, self.step.last_error)

    def _maybe_fall_back_telemetry(self, now: float) -> None:
        if (self.cfg.telemetry.source == "auto" and not self._requested_attitude_position and not self.opt.zenoh
                and self.telemetry.odometry_seen == 0 and now - self._telemetry_requested_at > 1.5):
            self._requested_attitude_position = True
            self.telemetry.source = "attitude_position"
            self.say("no ODOMETRY: using ATTITUDE_QUATERNION + LOCAL_POSITION_NED")
            self._request_telemetry(now)

    def _collect_results(self, now: float) -> None:
        if self.commands.results:
            results, self.commands.results = self.commands.results, []
            for r in results:
                self.operator.debug(f"command {r.name} ({r.command}): "
                                    f"{'no ack' if r.result is None else f'result {r.result}'}")
                self._handle(self.flight.on_command_result(r.name, r.result, now), now)

    def _handle(self, actions: list[Action], now: float) -> None:
        for a in actions:
            if a.kind is ActionKind.EVENT:
                self.event(str(a.value))
            elif a.kind is ActionKind.SAY:
                self.say(str(a.value))
            elif a.kind is ActionKind.WARN:
                self.say(str(a.value), level=logging.WARNING)
            elif a.kind is ActionKind.COMMAND:
                self._command(a.value, now)
            elif a.kind is ActionKind.FINISH:
                self.say(f"finished ({'completed' if a.value == 0 else 'aborted'}: {self.flight.reason})",
                         level=logging.INFO if a.value == 0 else logging.WARNING)

    def _command(self, command: Command, now: float) -> None:
        self.operator.debug(f"command {command}")
        if command.mode is not None:
            self.commands.set_mode(command.mode, now)
            if command is Command.LAND and self.flight.exit_code is not None:
                self.link.send_command_long(mavlink2.MAV_CMD_DO_SET_MODE, set_mode_params(Mode.LAND))
        elif command is Command.ARM:
            self.commands.arm(now)
        elif command is Command.DISARM:
            self.commands.disarm(now)
