"""The companion's main loop: telemetry -> controller -> SET_ATTITUDE_TARGET, supervised.

One thread. Each pass waits for the socket (at most a few ms), decodes every
waiting message, and if a fresh state arrived runs one control step on it (time
from the autopilot's timestamp) and sends one setpoint. Wall-clock work (heartbeat,
TIMESYNC, status line, log flush, supervision) runs between passes.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.flight import PHASE_CODES, Action, ErrorStats, FlightSequence
from companion.flightlog import CONTROL_ARRAY_ID, CONTROL_ARRAY_NAME, CONTROL_INDEX, TlogWriter, new_log_path
from companion.link import MAV_COMP_ID_ONBOARD_COMPUTER, MavLink
from companion.mission import Mission
from companion.msmc import MsmcConfig, MsmcController
from companion.predictor import StatePredictor
from companion.settings import CompanionConfig
from companion import system
from companion.system import (AutopilotStatus, CommandSender, Telemetry, TelemetryLimits, TimeSync,
                              is_autopilot_heartbeat)

EXIT_OK, EXIT_ABORTED, EXIT_USAGE = 0, 1, 2
LATENCY_SAMPLES = 1 << 16
MAX_AUTO_HORIZON_S = 0.2   # a longer TIMESYNC round trip is not trusted as latency
GRAVITY = 9.81


def build_controller(name: str, gains: MsmcConfig):
    """The controller ``name``; baselines take their model mass and inertia from the MSMC's initial values."""
    if name == "msmc":
        return MsmcController(gains)
    if name == "px4_position":
        from companion.px4_position import Px4PositionControl
        return Px4PositionControl(gains.mass_initial)
    from companion.controllers import make_controller
    return make_controller(name, mass=gains.mass_initial, inertia=gains.inertia_initial,
                           thrust_max=gains.thrust_max)


@dataclass
class Options:
    """Command-line options of one run."""

    connect: str
    controller: str = "msmc"
    mission_name: str = "paper_takeoff_hover_land"
    rate: float = 100.0
    log_dir: Path = Path("logs")
    sysid: int | None = None
    compid: int = MAV_COMP_ID_ONBOARD_COMPUTER
    baud: int = 57600
    dry_run: bool = False
    yes: bool = False
    live_udp: tuple[str, int] | None = None
    quiet: bool = False
    extra: dict = field(default_factory=dict)


class Companion:
    """One flight: connect, check, fly the mission, land, disarm, summarise."""

    def __init__(self, options: Options, cfg: CompanionConfig, gains: MsmcConfig, mission: Mission):
        self.opt = options
        self.cfg = cfg
        self.gains = gains
        self.mission = mission
        self.controller = build_controller(options.controller, gains)
        self.position_target = getattr(self.controller, "position_target", False)
        self.px4_thrust = math.nan
        self.predictor = StatePredictor()
        self.status = AutopilotStatus()
        self.flight = FlightSequence(mission, cfg, self.status)
        tl = cfg.telemetry
        source = "attitude_position" if tl.source == "attitude_position" else "odometry"
        self.telemetry = Telemetry(TelemetryLimits(tl.max_position, tl.max_speed, tl.max_rate), source)
        self.timesync = TimeSync()
        self.stats = ErrorStats()
        self.log_path = new_log_path(options.log_dir)
        self.tlog: TlogWriter | None = None
        self.link: MavLink | None = None
        self.commands: CommandSender | None = None
        self.rate_max = np.radians(np.array(cfg.limits.rate_max_deg_s))
        self.step_period = 1.0 / options.rate
        self.t_last_step = -math.inf
        self.steps = 0
        self.latencies = np.zeros(LATENCY_SAMPLES)
        self.last_thrust = 0.0
        self.last_error = math.nan
        self.saturated = False
        self.record = np.zeros(58)
        self.omega_c = np.zeros(3)
        self._interrupts = 0
        self._handled_interrupts = 0
        self._live = None
        self._t_start = time.monotonic()
        self._requested_attitude_position = source == "attitude_position"
        self._telemetry_requested_at = math.inf
        self._pending_timesync: set[int] = set()
        self._chunks: dict[int, str] = {}

    # -- output ----------------------------------------------------------------------------
    def say(self, text: str, log: bool = True) -> None:
        if not self.opt.quiet:
            print(f"[{time.monotonic() - self._t_start:7.2f}] {text}", flush=True)
        if log and self.link is not None:
            self.link.log_statustext(text[:200])

    def event(self, name: str) -> None:
        t = self.flight.mission_time(self.flight.t_last) if self.flight.t0 is not None else 0.0
        self.say(f"phase: {name}" + (f" (mission t = {t:.2f} s)" if self.flight.t0 is not None else ""))
        if self.link is not None:
            self.link.log_named_value_float(self._boot_ms(), "phase", float(PHASE_CODES.get(self.flight.phase, -1)))

    def _boot_ms(self) -> int:
        t = self.flight.t_last
        return int(t * 1000) if math.isfinite(t) else 0

    # -- lifecycle ---------------------------------------------------------------------------
    def run(self) -> int:
        self.tlog = TlogWriter(self.log_path)
        try:
            self.link = MavLink(self.opt.connect, self.opt.sysid or 1, self.opt.compid, self.opt.baud,
                                tlog=self.tlog.write)
            self.commands = CommandSender(self.link, self.cfg.link.command_timeout, self.cfg.link.command_retries)
            if self.opt.live_udp is not None:
                self._live = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._live.setblocking(False)
            code = self._run()
        finally:
            if self.link is not None:
                self.link.close()
            self.tlog.close()
        return code

    def _warm_up(self) -> None:
        """Compile and exercise the control path once so that the first real step does not wait for numba."""
        from companion import mrp
        from companion.state import VehicleState
        mrp.warm_up()
        ref = self.flight.trajectory.sample(0.0)
        probe = VehicleState(ref.position.copy(), np.zeros(3), np.zeros(3), np.zeros(3))
        if not self.position_target:
            self.controller.step(0.0, probe, ref)
            self.controller.step(0.01, probe, ref)
        self.controller.reset()
        self.cfg.thrust_model.to_normalised(10.0)
        self.predictor.record(0.0, np.zeros(3), 10.0)
        self.predictor.predict(probe, 0.0, 0.02, 1.0)
        self.predictor.clear()

    def _run(self) -> int:
        self.say(f"log: {self.log_path}", log=False)
        self._warm_up()
        if not self._wait_heartbeat():
            return EXIT_ABORTED
        self._request_telemetry(time.monotonic())
        if not self._wait_ready():
            return EXIT_ABORTED
        problems = self._preflight_report()
        if problems:
            for p in problems:
                self.say(f"check failed: {p}")
            return EXIT_ABORTED
        if self.opt.dry_run:
            self.say("dry run: checks passed, no control sent")
            return EXIT_OK
        if not self.opt.yes and not self._confirm():
            self.say("not confirmed by the operator")
            return EXIT_ABORTED
        self._install_signal_handlers()
        now = time.monotonic()
        self.flight.last_state_wall = now
        self._handle(self.flight.start(now), now)
        self._cpu_start, self._wall_start = time.process_time(), time.monotonic()
        code = self._loop()
        self._summary()
        return code

    # -- phases before the loop ---------------------------------------------------------------
    def _wait_heartbeat(self) -> bool:
        deadline = time.monotonic() + self.cfg.link.heartbeat_timeout
        self.say(f"waiting for a PX4 heartbeat on {self.opt.connect} "
                 f"(timeout {self.cfg.link.heartbeat_timeout:g} s)", log=False)
        next_hb = 0.0
        while time.monotonic() < deadline:
            now = time.monotonic()
            if now >= next_hb:
                self.link.send_heartbeat()
                next_hb = now + 1.0
            self.link.wait(0.05)
            for msg in self.link.receive():
                if is_autopilot_heartbeat(msg):
                    self.status.on_heartbeat(msg, time.monotonic())
                    self.link.set_target(self.status.system, self.status.component)
                    if self.opt.sysid is None:
                        self.link.set_source(self.status.system, self.opt.compid)
                    kind = "PX4" if self.status.autopilot == system.MAV_AUTOPILOT_PX4 else \
                        f"autopilot type {self.status.autopilot} (not PX4)"
                    self.say(f"phase: connected to system {self.status.system} component "
                             f"{self.status.component}, {kind}, mode {self.status.mode}, "
                             f"{'armed' if self.status.armed else 'disarmed'}; we are "
                             f"{self.link.source[0]}/{self.link.source[1]}")
                    return True
        self.say(f"no PX4 heartbeat (component 1) on {self.opt.connect} within "
                 f"{self.cfg.link.heartbeat_timeout:g} s: is the vehicle connected and the address right?")
        return False

    def _request_telemetry(self, now: float) -> None:
        if self.telemetry.source == "odometry":
            self.commands.set_message_interval(system.MSG_ODOMETRY, self.opt.rate, now)
        else:
            self.commands.set_message_interval(system.MSG_ATTITUDE_QUATERNION, self.opt.rate, now)
            self.commands.set_message_interval(system.MSG_LOCAL_POSITION_NED, self.opt.rate, now)
        self.commands.set_message_interval(system.MSG_EXTENDED_SYS_STATE, 10.0, now)
        cap = self.cfg.telemetry.other_streams_hz
        if cap > 0:
            unused = system.FAST_UNUSED_STREAMS + ((system.MSG_ATTITUDE_QUATERNION, system.MSG_LOCAL_POSITION_NED)
                                                   if self.telemetry.source == "odometry" else ())
            for message_id in unused:
                self.commands.set_message_interval(message_id, cap, now)
        self._telemetry_requested_at = now

    def _wait_ready(self) -> bool:
        deadline = time.monotonic() + self.cfg.flight.state_timeout
        while time.monotonic() < deadline:
            self._pass(0.01)
            if self.flight.phase == "ready":
                return True
        self.say(f"no valid vehicle state within {self.cfg.flight.state_timeout:g} s "
                 f"(rejected: {self.telemetry.rejected or 'none'})")
        return False

    def _preflight_report(self) -> list[str]:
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
        if st.armed:
            problems.append("the vehicle is already armed; the companion only starts a flight from the ground")
        if st.landed_state not in (0, system.LANDED_STATE_ON_GROUND):
            problems.append(f"the vehicle is not on the ground (landed_state {st.landed_state})")
        if st.autopilot != system.MAV_AUTOPILOT_PX4:
            problems.append(f"autopilot type {st.autopilot} is not PX4 (12)")
        return problems

    def _confirm(self) -> bool:
        st = self.status
        prompt = (f"Fly mission '{self.mission.name}' on system {st.system} (mode {st.mode}) in OFFBOARD "
                  f"with body-rate setpoints? The vehicle will arm and take off. [y/N] ")
        try:
            answer = input(prompt)
        except (EOFError, KeyboardInterrupt):
            return False
        return answer.strip().lower() in ("y", "yes")

    def _install_signal_handlers(self) -> None:
        def handler(signum, frame):
            self._interrupts += 1
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    # -- the loop ------------------------------------------------------------------------------
    def _loop(self) -> int:
        next_hb = next_status = next_sync = 0.0
        while self.flight.exit_code is None:
            self._pass(0.005)
            now = time.monotonic()
            if self._interrupts > self._handled_interrupts:
                self._handled_interrupts += 1
                self._handle(self.flight.interrupt(now), now)
            if now >= next_hb:
                self.link.send_heartbeat()
                next_hb = now + 1.0
            if now >= next_sync:
                self._send_timesync()
                next_sync = now + self.cfg.link.timesync_period
            if now >= next_status:
                self._status_line()
                next_status = now + 1.0
            self._handle(self.flight.tick(now), now)
            self.commands.poll(now)
            self._collect_results(now)
            self.tlog.maybe_flush(now)
        return int(self.flight.exit_code)

    def _pass(self, timeout: float) -> None:
        """Wait for data, decode everything waiting, and step the controller on the newest state."""
        self.link.wait(timeout)
        now = time.monotonic()
        fresh = False
        arrival = 0.0
        for msg in self.link.receive():
            if self._on_message(msg, now):
                fresh = True
                arrival = time.perf_counter()
        if fresh:
            self._on_fresh_state(arrival, time.monotonic())
        self._maybe_fall_back_telemetry(now)
        self.commands.poll(now)
        self._collect_results(now)

    def _on_message(self, msg, now: float) -> bool:
        kind = msg.get_type()
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        from_autopilot = src_sys == self.status.system and src_comp == self.status.component
        if kind in ("ODOMETRY", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"):
            return from_autopilot and self.telemetry.update(msg)
        if kind == "HEARTBEAT":
            if from_autopilot and is_autopilot_heartbeat(msg):
                before = self.status.mode
                self.status.on_heartbeat(msg, now)
                if self.status.mode != before and self.flight.phase not in ("waiting", "ready"):
                    self.say(f"PX4 mode {self.status.mode}")
                self._handle(self.flight.on_heartbeat(now), now)
        elif kind == "EXTENDED_SYS_STATE":
            if from_autopilot:
                self.status.landed_state = msg.landed_state
        elif kind == "ATTITUDE_TARGET":
            if from_autopilot and self.position_target:
                self.px4_thrust = msg.thrust
        elif kind == "COMMAND_ACK":
            ours = msg.target_system in (0, self.link.source[0]) and msg.target_component in (0, self.link.source[1])
            if from_autopilot and ours:
                self.commands.on_ack(msg, now)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                if from_autopilot:
                    self.link.send_timesync(time.monotonic_ns(), msg.ts1)
            elif msg.ts1 in self._pending_timesync:
                self._pending_timesync.discard(msg.ts1)
                self.timesync.on_reply(msg.tc1, msg.ts1, time.monotonic_ns())
        elif kind == "STATUSTEXT":
            if from_autopilot:
                text = self._statustext(msg)
                if text is not None:
                    self.say(f"PX4: {text.strip()}", log=False)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_system == self.link.source[0] and msg.target_component == self.link.source[1]:
                self.link.send_command_ack(msg.command, system.MAV_RESULT_UNSUPPORTED, src_sys, src_comp)
        return False

    def _statustext(self, msg) -> str | None:
        """The whole text of a STATUSTEXT, joining 50-character chunks with the same id."""
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
        chunk_id = getattr(msg, "id", 0)
        if not chunk_id:
            return text
        self._chunks[chunk_id] = self._chunks.get(chunk_id, "") + text
        if len(msg.text) >= 50:
            return None
        return self._chunks.pop(chunk_id)

    def _maybe_fall_back_telemetry(self, now: float) -> None:
        if (self.cfg.telemetry.source == "auto" and not self._requested_attitude_position
                and self.telemetry.odometry_seen == 0 and now - self._telemetry_requested_at > 1.5):
            self._requested_attitude_position = True
            self.telemetry.source = "attitude_position"
            self.say("no ODOMETRY: using ATTITUDE_QUATERNION + LOCAL_POSITION_NED")
            self._request_telemetry(now)

    def _send_timesync(self) -> None:
        ts1 = time.monotonic_ns()
        self._pending_timesync.add(ts1)
        if len(self._pending_timesync) > 20:
            self._pending_timesync = set(sorted(self._pending_timesync)[-10:])
        self.link.send_timesync(0, ts1)

    def _collect_results(self, now: float) -> None:
        if self.commands.results:
            results, self.commands.results = self.commands.results, []
            for r in results:
                self._handle(self.flight.on_command_result(r.name, r.result, now), now)

    def _handle(self, actions: list[Action], now: float) -> None:
        for a in actions:
            if a.kind == "event":
                self.event(str(a.value))
            elif a.kind == "say":
                self.say(str(a.value))
            elif a.kind == "command":
                self._command(str(a.value), now)
            elif a.kind == "finish":
                self.say(f"finished ({'completed' if a.value == 0 else 'aborted'}: {self.flight.reason})")

    def _command(self, name: str, now: float) -> None:
        if name in ("offboard", "hold", "land"):
            self.commands.set_mode(name.upper(), now)
            if name == "land" and self.flight.exit_code is not None:
                self.link.send_command_long(*self._land_command())
        elif name == "arm":
            self.commands.arm(now)
        elif name == "disarm":
            self.commands.disarm(now)

    @staticmethod
    def _land_command():
        main, sub = system.PX4_MODES["LAND"]
        return system.MAV_CMD_DO_SET_MODE, (system.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    # -- control step ------------------------------------------------------------------------
    def _on_fresh_state(self, arrival: float, now: float) -> None:
        tm = self.telemetry
        t, state = tm.time, tm.state
        self._handle(self.flight.on_state(t, state, now), now)
        if not self.flight.streaming or t - self.t_last_step < 0.75 * self.step_period:
            return
        self.t_last_step = t
        fl = self.flight
        kind = fl.setpoint_kind
        rec = self.record
        rec[:] = math.nan
        omega_c = self.omega_c
        if kind == "control" and self.position_target:
            ref = fl.reference(t)
            if not self.controller.due(t):
                return
            self.link.send_position_target(int(t * 1000), ref.position, ref.velocity, ref.acceleration, ref.yaw,
                                           ref.yaw_rate)
            self.last_thrust = (self.px4_thrust if math.isfinite(self.px4_thrust)
                                else self.cfg.thrust_model.to_normalised(self.model_mass() * GRAVITY))
            thrust = math.nan
            omega_c[:] = math.nan
            err = state.position - ref.position
            self.last_error = float(np.sqrt(err @ err))
            self.stats.add(fl.phase, self.last_error)
            rec[CONTROL_INDEX["pos_d"]] = ref.position
            rec[CONTROL_INDEX["vel_d"]] = ref.velocity
            rec[CONTROL_INDEX["yaw_d"]] = ref.yaw
        elif kind == "control":
            ref = fl.reference(t)
            horizon = self.latency_horizon()
            t_effect = t + horizon
            predicted = self.predictor.predict(state, t, t_effect, self.model_mass())
            out = self.controller.step(t_effect, predicted, fl.reference(t_effect) if horizon > 0 else ref,
                                       self.saturated)
            np.clip(out.omega_c, -self.rate_max, self.rate_max, out=omega_c)
            raw = self.cfg.thrust_model.to_normalised(out.thrust)
            lim = self.cfg.limits
            thrust = min(max(raw, lim.thrust_min), lim.thrust_max)
            self.predictor.record(t_effect, omega_c, self.cfg.thrust_model.to_newton(thrust))
            self.saturated = raw >= lim.thrust_max or bool(np.any(np.abs(out.omega_c) > self.rate_max))
            self.last_thrust = thrust
            sig = out.signals
            err = state.position - ref.position
            self.last_error = float(np.sqrt(err @ err))
            self.stats.add(fl.phase, self.last_error)
            rec[CONTROL_INDEX["pos_d"]] = ref.position
            rec[CONTROL_INDEX["vel_d"]] = ref.velocity
            rec[CONTROL_INDEX["sigma_d"]] = sig.get("sigma_d", math.nan)
            rec[CONTROL_INDEX["s1"]] = sig.get("s1", math.nan)
            rec[CONTROL_INDEX["s2"]] = sig.get("s2", math.nan)
            rec[CONTROL_INDEX["s3"]] = sig.get("s3", math.nan)
            rec[CONTROL_INDEX["s4"]] = sig.get("s4", math.nan)
            rec[CONTROL_INDEX["m_hat"]] = sig.get("m_hat", math.nan)
            rec[CONTROL_INDEX["xi_hat"]] = sig.get("xi_hat", math.nan)
            rec[CONTROL_INDEX["T_d"]] = out.thrust
            rec[CONTROL_INDEX["omega_d"]] = sig.get("omega_d", math.nan)
            rec[CONTROL_INDEX["yaw_d"]] = ref.yaw
            rec[CONTROL_INDEX["saturated"]] = float(self.saturated)
        else:
            omega_c[:] = 0.0
            thrust = self.last_thrust * fl.cut_fraction(t) if kind == "cut" else 0.0
        fl.thrust = thrust if math.isfinite(thrust) else self.last_thrust
        if math.isfinite(thrust):
            self.link.send_body_rates(int(t * 1000), float(omega_c[0]), float(omega_c[1]), float(omega_c[2]),
                                      thrust)
        latency = time.perf_counter() - arrival
        self.latencies[self.steps % LATENCY_SAMPLES] = latency
        self.steps += 1
        rec[CONTROL_INDEX["pos"]] = state.position
        rec[CONTROL_INDEX["vel"]] = state.velocity
        rec[CONTROL_INDEX["sigma"]] = state.sigma
        rec[CONTROL_INDEX["omega"]] = state.omega
        rec[CONTROL_INDEX["omega_c"]] = omega_c
        rec[CONTROL_INDEX["thrust"]] = thrust
        rec[CONTROL_INDEX["phase"]] = PHASE_CODES[fl.phase]
        rec[CONTROL_INDEX["t_mission"]] = fl.mission_time(t) if fl.t0 is not None else math.nan
        rec[CONTROL_INDEX["latency_ms"]] = latency * 1e3
        self.link.log_debug_float_array(int(t * 1e6), CONTROL_ARRAY_NAME, CONTROL_ARRAY_ID, rec)
        if self._live is not None:
            self._send_live(t, kind)

    def model_mass(self) -> float:
        """The mass [kg] the controller flies with: its estimate m_hat, or a baseline's model."""
        m_hat = getattr(self.controller, "m_hat", None)
        return float(m_hat) if m_hat is not None else float(self.controller.config.mass)

    def latency_horizon(self) -> float:
        """Seconds from a state sample to the moment its command acts on the vehicle."""
        link = self.cfg.link
        if link.latency_compensation == "fixed":
            return link.latency_s
        if link.latency_compensation == "auto" and self.timesync.rtt_ns is not None:
            return min(self.timesync.rtt_ns * 1e-9, MAX_AUTO_HORIZON_S)
        return 0.0

    def _send_live(self, t: float, kind: str) -> None:
        rec = self.record
        payload = {"timestamp": t, "phase": self.flight.phase, "thrust": float(rec[CONTROL_INDEX["thrust"]][0])}
        for name in ("pos", "pos_d", "omega_c", "s1", "s2"):
            v = rec[CONTROL_INDEX[name]]
            if np.isfinite(v).all():
                payload[name] = {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}
        if kind == "control":
            payload["m_hat"] = float(rec[CONTROL_INDEX["m_hat"]][0])
            payload["error"] = self.last_error
        try:
            self._live.sendto(json.dumps(payload).encode(), self.opt.live_udp)
        except OSError:
            pass

    # -- reporting ---------------------------------------------------------------------------
    def _status_line(self) -> None:
        fl = self.flight
        if fl.phase in ("waiting", "ready"):
            return
        m_hat = self.model_mass()
        t = fl.mission_time(fl.t_last) if fl.t0 is not None else 0.0
        self.say(f"status: {fl.phase:<10} t={t:6.2f} s  error={self.last_error:6.3f} m  "
                 f"thrust={self.last_thrust:5.3f}  m_hat={m_hat:5.3f} kg", log=False)

    def _summary(self) -> None:
        lines = ["summary:", f"  {'phase':<10} {'steps':>6} {'rms [m]':>9} {'max [m]':>9}"]
        for phase, n, rms, mx in self.stats.table():
            lines.append(f"  {phase:<10} {n:>6d} {rms:9.4f} {mx:9.4f}")
        n = min(self.steps, LATENCY_SAMPLES)
        if n:
            lat = self.latencies[:n] * 1e3
            lines.append(f"  setpoints sent: {self.steps}; telemetry-to-setpoint latency median "
                         f"{np.median(lat):.3f} ms, p99 {np.percentile(lat, 99):.3f} ms")
        tm = self.telemetry
        lines.append(f"  telemetry accepted {tm.accepted}, rejected {tm.rejected_total} {tm.rejected or ''}; "
                     f"undecodable packets {self.link.bad_packets}")
        if self.timesync.rtt_ns is not None:
            lines.append(f"  timesync: offset {self.timesync.offset_ns * 1e-9:.6f} s, "
                         f"round trip {self.timesync.rtt_ns * 1e-6:.3f} ms")
        wall = time.monotonic() - self._wall_start
        cpu = time.process_time() - self._cpu_start
        lines.append(f"  cpu {cpu:.2f} s in {wall:.2f} s of flight ({100 * cpu / max(wall, 1e-9):.1f} % of one core)")
        lines.append(f"  m_hat final {self.model_mass():.4f} kg; result: {self.flight.reason or 'completed'}")
        lines.append(f"  log: {self.log_path}")
        for line in lines:
            self.say(line, log=True)
