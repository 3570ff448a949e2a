"""The flight sequence and safety supervisor: a pure state machine without sockets.

Inputs: the autopilot status (heartbeat), fresh telemetry (autopilot time [s] and
``VehicleState``), command results, the wall clock ``now`` [s] and interrupts.
Outputs: ``Action`` lists (events to print, PX4 commands to send, the end of the
flight with an exit code), ``streaming`` (whether the control loop may send
setpoints), ``setpoint_kind`` and ``reference(t)``.

Phases: waiting -> ready -> streaming -> offboard_requested -> arming -> takeoff ->
mission -> landing -> landed (thrust cut) -> disarming -> done; aborts go to
``aborting`` (PX4 asked for Hold/Land, no more setpoints) or straight to done.

A vehicle already in the air is taken over (``take_over``, docs/companion.md "Taking over"):
the controller's setpoints hold it where it is from the very first one, PX4 is switched to
OFFBOARD (it is armed already), and after ``flight.takeover_hold`` it lands there.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum, StrEnum

import numpy as np

from companion.control.mrp import mrp_tilt_cos, mrp_to_dcm, yaw_of_dcm
from companion.control.state import Reference, VehicleState
from companion.control.trajectory import Crawl, Hold, Line, Trajectory
from companion.flight.mission import Mission
from companion.flight.settings import CompanionConfig
from companion.mavlink.px4 import Mode, mavlink2
from companion.mavlink.system import LANDED_STATE_ON_GROUND, AutopilotStatus


class Phase(StrEnum):
    """Phases of the flight, in order; ``code`` is the number in the log (docs/companion.md)."""

    WAITING = "waiting"
    READY = "ready"
    STREAMING = "streaming"
    OFFBOARD_REQUESTED = "offboard_requested"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    MISSION = "mission"
    LANDING = "landing"
    LANDED = "landed"
    DISARMING = "disarming"
    ABORTING = "aborting"
    DONE = "done"

    @property
    def code(self) -> int:
        return _PHASE_CODES[self]


PHASES = tuple(Phase)
_PHASE_CODES = {phase: code for code, phase in enumerate(PHASES)}
FLYING = (Phase.TAKEOFF, Phase.MISSION, Phase.LANDING)
ARMED_PHASES = FLYING + (Phase.LANDED, Phase.DISARMING)
STREAMING_PHASES = (Phase.STREAMING, Phase.OFFBOARD_REQUESTED, Phase.ARMING) + ARMED_PHASES
CRAWL_RAMP_S = 0.5          # s to reach the crawl speed from rest
MAX_FALSE_CONTACTS = 2      # resumed descents before the landing is handed to PX4
DOWN = np.array([0.0, 0.0, 1.0])
REFUSALS = (mavlink2.MAV_RESULT_DENIED, mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)
REASON_BEFORE_S = 1.0        # a STATUSTEXT this long before a refusal explains it
REASON_AFTER_S = 0.5         # wait this long after a refusal for PX4's STATUSTEXT


class ActionKind(Enum):
    """What the shell does with an ``Action``."""

    EVENT = "event"          # a phase line (value: the event name)
    SAY = "say"              # an operator line (value: the text)
    WARN = "warn"            # an operator line about a problem (value: the text)
    COMMAND = "command"      # a PX4 command (value: a ``Command``)
    FINISH = "finish"        # the end of the flight (value: the exit code)


class Command(StrEnum):
    """The PX4 commands the sequence asks for."""

    OFFBOARD = "offboard"
    HOLD = "hold"
    LAND = "land"
    ARM = "arm"
    DISARM = "disarm"

    @property
    def mode(self) -> Mode | None:
        """The PX4 mode a mode command asks for (None for arm and disarm)."""
        return _COMMAND_MODES.get(self)


_COMMAND_MODES = {Command.OFFBOARD: Mode.OFFBOARD, Command.HOLD: Mode.HOLD, Command.LAND: Mode.LAND}
_MODE_COMMANDS = {mode: command for command, mode in _COMMAND_MODES.items()}


class SetpointKind(Enum):
    """What the control loop streams."""

    IDLE = "idle"            # zero rates and thrust
    CONTROL = "control"      # the controller's output
    CUT = "cut"              # zero rates, the touch-down thrust ramping to 0


@dataclass(frozen=True)
class Action:
    """One output of the sequence: ``kind`` and its ``value`` (see ``ActionKind``)."""

    kind: ActionKind
    value: object


def landing_segments(start, ground_z: float, yaw: float, flight, duration: float | None = None) -> list:
    """The final descent from ``start`` (at rest; NED m) towards the estimated ground ``ground_z``.

    As PX4's own Land: rest to rest down to ``flight.land_crawl_height`` above the ground (in
    ``duration`` s, but peaking at ``flight.land_speed`` at most: PX4's MPC_LAND_SPEED), then a crawl
    at ``flight.land_crawl_speed`` (PX4: MPC_LAND_CRWL below MPC_LAND_ALT3) that goes on through the
    estimated ground, at most ``flight.land_crawl_depth`` below it. A GPS-grade estimate puts the real
    ground up to ~0.8 m above or below the estimated one, so touch-down is decided on contact, never on
    height.
    """
    start = np.asarray(start, dtype=float)
    top = ground_z - flight.land_crawl_height
    segments = []
    crawl_start = start.copy()
    if start[2] < top:
        crawl_start[2] = top
        fastest = 1.875 * (top - start[2]) / flight.land_speed
        segments.append(Line(start, crawl_start, max(duration or 0.0, fastest, 1.0), yaw, None, 5,
                             phase=Phase.LANDING))
    segments.append(crawl_segment(crawl_start, ground_z, yaw, flight))
    return segments


def crawl_segment(start, ground_z: float, yaw: float, flight) -> Crawl:
    """From rest at ``start`` down at ``flight.land_crawl_speed`` to ``land_crawl_depth`` below ``ground_z``."""
    speed = flight.land_crawl_speed
    depth = max(ground_z + flight.land_crawl_depth - float(start[2]), 0.0)
    duration = CRAWL_RAMP_S + max(depth - 0.5 * speed * CRAWL_RAMP_S, 0.0) / speed
    return Crawl(np.asarray(start, dtype=float), DOWN, speed, duration, CRAWL_RAMP_S, yaw, phase=Phase.LANDING)


def mission_trajectory(mission: Mission, flight) -> Trajectory:
    """The mission's trajectory with its final descent replaced by ``landing_segments`` (the mission's
    land duration kept for the part above the crawl height), or with one appended."""
    traj = mission.trajectory
    segments = list(traj.segments)
    if mission.ends_on_ground():
        i = max(k for k, seg in enumerate(segments) if seg.phase == Phase.LANDING)
        begin = traj.sample(float(traj.starts[i]))
        return Trajectory(segments[:i] + landing_segments(begin.position, mission.ground_height, begin.yaw, flight,
                                                          segments[i].duration))
    end = traj.sample(traj.duration)
    return Trajectory(segments + landing_segments(end.position, mission.ground_height, end.yaw, flight))


class FlightSequence:
    """Flight sequence and supervisor for one mission (see the module docstring)."""

    def __init__(self, mission: Mission, cfg: CompanionConfig, status: AutopilotStatus):
        self.mission = mission
        self.cfg = cfg
        self.status = status
        self.phase = Phase.WAITING
        self.streaming = False
        self.exit_code: int | None = None
        self.result_code = 0
        self.reason = ""
        self.trajectory = mission_trajectory(mission, cfg.flight)
        self.home: np.ndarray | None = None
        self.ground_z = 0.0
        self.t0: float | None = None
        self.t_last = -math.inf
        self.state: VehicleState | None = None
        self.last_state_wall: float | None = None
        self.last_reference: Reference | None = None
        self.interrupts = 0
        self._phase_start_t = 0.0
        self._stream_start_t: float | None = None
        self._command_wall = 0.0
        self._command_t = -math.inf
        self._first_command_t = -math.inf
        self._first_command_wall = 0.0
        self._attempts = 0
        self._abort_mode: Mode | None = None
        self._abort_wait_disarm = False
        self._abort_deadline = math.inf
        self._arming_wall = 0.0
        self._arming_t = -math.inf
        self._arm_sent = False
        self._texts: deque = deque(maxlen=16)         # (wall s, text) of PX4's warnings and errors
        self._refused: tuple[str, float] | None = None   # (what, wall s) waiting for PX4's reason
        self.taking_over = False
        self._contact_since: float | None = None
        self._crawl_anchored = False
        self._crawl_thrust = math.nan
        self._thrust_avg = math.nan
        self._last_crawl_t = math.nan
        self.contact_suspected = False  # crawling, and the vehicle no longer follows: the ground may carry it
        self.false_contacts = 0
        self.thrust = math.nan          # normalised thrust commanded last (set by the control loop)

    # -- helpers ---------------------------------------------------------------------------
    def _set_phase(self, phase: Phase, actions: list, event: str | None = None) -> None:
        self.phase = phase
        self._phase_start_t = self.t_last
        if event:
            actions.append(Action(ActionKind.EVENT, event))

    def _finish(self, code: int, reason: str, actions: list) -> list:
        self.streaming = False
        if self.exit_code is None:
            self.exit_code = code
            self.reason = reason
            self.phase = Phase.DONE
            actions.append(Action(ActionKind.FINISH, code))
        return actions

    def _command(self, command: Command, now: float, actions: list, first: bool = True) -> None:
        self._command_wall = now
        self._command_t = self.t_last
        if first:
            self._first_command_wall = now
            self._first_command_t = self.t_last
            self._attempts = 0
        self._attempts += 1
        actions.append(Action(ActionKind.COMMAND, command))

    def height(self) -> float:
        """Height of the vehicle above the take-off point [m] (0 before take-off)."""
        if self.state is None or self.home is None:
            return 0.0
        return float(self.ground_z - self.state.position[2])

    def mission_time(self, t: float) -> float:
        return 0.0 if self.t0 is None else t - self.t0

    @property
    def setpoint_kind(self) -> SetpointKind:
        """What the next setpoint is, from the phase."""
        if self.phase in FLYING or (self.taking_over and self.phase in (Phase.STREAMING, Phase.OFFBOARD_REQUESTED)):
            return SetpointKind.CONTROL
        if self.phase == Phase.LANDED:
            return SetpointKind.CUT
        return SetpointKind.IDLE

    def cut_fraction(self, t: float) -> float:
        """Share of the touch-down thrust still commanded during the cut [0, 1]."""
        span = self.cfg.flight.thrust_cut
        return 0.0 if span <= 0 else min(max(1.0 - (t - self._phase_start_t) / span, 0.0), 1.0)

    def reference(self, t: float) -> Reference:
        """The anchored reference at autopilot time t [s]."""
        ref = self.trajectory.sample(self.mission_time(t))
        self.last_reference = ref
        return ref

    # -- operator ----------------------------------------------------------------------------
    def start(self, now: float) -> list:
        """The operator confirmed (or --yes): stream setpoints, then switch and arm."""
        actions: list = []
        if self.phase != Phase.READY:
            return actions
        self.streaming = True
        self._stream_start_t = self.t_last
        self._set_phase(Phase.STREAMING, actions, "streaming")
        return actions

    def take_over(self, home, now: float) -> list:
        """Take over the vehicle in the air (the operator confirmed, or --yes): hold here, then land here.

        ``home``: PX4's home position [m, NED], the ground of the landing and the geofence's origin.
        Every setpoint from the first is the controller's (an idle one would cut the thrust of a
        flying vehicle); the hold lasts ``flight.takeover_hold`` from the moment PX4 is in OFFBOARD.
        """
        actions: list = []
        if self.phase != Phase.READY or self.state is None:
            return actions
        fl = self.cfg.flight
        here = self.state.position.copy()
        yaw = float(yaw_of_dcm(mrp_to_dcm(self.state.sigma)))
        self.home = np.array(home, dtype=float)
        self.ground_z = float(self.home[2])
        self.trajectory = Trajectory([Hold(here, fl.takeover_hold, yaw, phase=Phase.MISSION)]
                                     + landing_segments(here, self.ground_z, yaw, fl))
        self.t0 = self.t_last
        self.taking_over = True
        self.streaming = True
        self._stream_start_t = self.t_last
        self._set_phase(Phase.STREAMING, actions, "streaming (taking over: holding here, then landing here)")
        return actions

    def _took_over(self, actions: list) -> None:
        """PX4 is in OFFBOARD with our setpoints: the hold starts now, where the vehicle was taken over."""
        self.t0 = self.t_last
        actions.append(Action(ActionKind.EVENT, "offboard"))
        self._set_phase(Phase.MISSION, actions, Phase.MISSION)

    def log_failed(self, why: str, now: float) -> list:
        """The flight log cannot be written: never arm without it; in flight, land under control here."""
        actions: list = []
        if self.exit_code is not None:
            return actions
        self.result_code = 1
        if self.phase in (Phase.TAKEOFF, Phase.MISSION):
            actions.append(Action(ActionKind.WARN, f"{why}: landing under control here"))
            self.reason = "flight log failed in flight"
            self._controlled_landing(actions)
        elif self.phase in (Phase.LANDING, Phase.LANDED, Phase.DISARMING, Phase.ABORTING):
            actions.append(Action(ActionKind.WARN, f"{why}: the landing goes on"))
            self.reason = self.reason or "flight log failed in flight"
        else:
            if self._arm_sent or self.status.armed:
                actions.append(Action(ActionKind.COMMAND, Command.DISARM))
            actions.append(Action(ActionKind.WARN, f"{why}: refusing to arm without a flight log"))
            return self._finish(1, "flight log not writable", actions)
        return actions

    def interrupt(self, now: float) -> list:
        """SIGINT/SIGTERM: first = land under control and disarm; second = PX4 Land and exit."""
        actions: list = []
        self.interrupts += 1
        self.result_code = 1
        if self.exit_code is not None:
            return actions
        if self.interrupts >= 2:
            actions.append(Action(ActionKind.WARN, "second interrupt: commanding PX4 Land and exiting"))
            if self.status.armed:
                actions.append(Action(ActionKind.COMMAND, Command.LAND))
            return self._finish(1, "interrupted twice", actions)
        if self.phase in (Phase.TAKEOFF, Phase.MISSION):
            actions.append(Action(ActionKind.SAY,
                                  "interrupt: landing under control here (interrupt again for PX4 Land)"))
            self._controlled_landing(actions)
        elif self.phase in (Phase.LANDING, Phase.LANDED, Phase.DISARMING):
            actions.append(Action(ActionKind.SAY, "interrupt: already landing; will disarm and exit"))
        elif self.phase == Phase.ABORTING:
            return self._finish(1, "interrupted while aborting", actions)
        else:
            if self.status.armed:
                actions.append(Action(ActionKind.COMMAND, Command.DISARM))
            actions.append(Action(ActionKind.SAY, "interrupt before take-off: stopping"))
            return self._finish(1, "interrupted before take-off", actions)
        return actions

    def _controlled_landing(self, actions: list) -> None:
        yaw = self.last_reference.yaw if self.last_reference is not None else 0.0
        self.trajectory = Trajectory(landing_segments(self.state.position, self.ground_z, yaw, self.cfg.flight))
        self.t0 = self.t_last
        self._contact_since = None
        self._crawl_anchored = False
        self._crawl_thrust = self._thrust_avg = self._last_crawl_t = math.nan
        self.contact_suspected = False
        if self.phase != Phase.LANDING:
            self._set_phase(Phase.LANDING, actions, "landing")

    def _abort_to_px4(self, mode: Mode, why: str, now: float, actions: list, wait_disarm: bool = False) -> list:
        """Stop setpoints at once and hand the vehicle to PX4 ``mode`` (Hold or Land)."""
        self.streaming = False
        self.result_code = 1
        self.reason = why
        actions.append(Action(ActionKind.WARN, f"{why}: stopped control, commanding PX4 {mode.name}"))
        self._abort_mode = mode
        self._abort_wait_disarm = wait_disarm
        self._abort_deadline = now + (self.cfg.flight.abort_timeout if wait_disarm
                                      else max(3 * self.cfg.flight.mode_timeout, 10.0))
        self.phase = Phase.ABORTING
        self._command(_MODE_COMMANDS[mode], now, actions)
        return actions

    # -- inputs ----------------------------------------------------------------------------
    def on_heartbeat(self, now: float) -> list:
        """Call after every autopilot heartbeat (``status`` already updated)."""
        actions: list = []
        st = self.status
        if self.exit_code is not None:
            return actions
        if self._refused is not None:
            return actions
        if self.taking_over and self.phase in (Phase.STREAMING, Phase.OFFBOARD_REQUESTED) and st.in_offboard:
            if st.armed:
                self._took_over(actions)
                return actions
            actions.append(Action(ActionKind.WARN, "the vehicle disarmed before the takeover"))
            return self._finish(1, "disarmed before the takeover", actions)
        if self.phase == Phase.OFFBOARD_REQUESTED and st.in_offboard:
            self._set_phase(Phase.ARMING, actions, "offboard")
            self._arming_wall, self._arming_t, self._arm_sent = now, self.t_last, False
            self._maybe_arm(now, actions)
            return actions
        if self.phase in (Phase.ARMING,) + ARMED_PHASES and not st.in_offboard:
            actions.append(Action(ActionKind.WARN, f"vehicle left OFFBOARD (now {st.mode}): operator or failsafe "
                                         "override, yielding control"))
            return self._finish(1, f"override: mode changed to {st.mode}", actions)
        if self.phase == Phase.ARMING and st.armed:
            self._start_flight(actions)
            return actions
        if self.phase == Phase.ARMING:
            self._maybe_arm(now, actions)
        if self.phase in FLYING and not st.armed:
            actions.append(Action(ActionKind.WARN, "the vehicle disarmed in flight"))
            return self._finish(1, "disarmed by the vehicle", actions)
        if self.phase in (Phase.LANDED, Phase.DISARMING) and not st.armed:
            actions.append(Action(ActionKind.EVENT, "disarmed"))
            done = "taken over and landed" if self.taking_over else "mission completed"
            return self._finish(self.result_code, self.reason or done, actions)
        if self.phase == Phase.ABORTING:
            reached = st.is_mode(self._abort_mode)
            if self._abort_wait_disarm:
                if not st.armed:
                    actions.append(Action(ActionKind.EVENT, "disarmed"))
                    return self._finish(1, self.reason, actions)
            elif reached:
                actions.append(Action(ActionKind.SAY, f"PX4 is in {st.mode}"))
                return self._finish(1, self.reason, actions)
        return actions

    def _start_flight(self, actions: list) -> None:
        self.home = self.state.position.copy()
        self.ground_z = float(self.home[2])
        anchor = self.mission.origin if self.mission.origin is not None else self.mission.start
        offset = self.home - np.asarray(anchor, dtype=float)
        offset[2] = self.home[2] - self.mission.ground_height
        self.trajectory = self.trajectory.translated(offset)
        self.t0 = self.t_last
        actions.append(Action(ActionKind.EVENT, "armed"))
        first = Phase(self.trajectory.phase_at(0.0))
        self._set_phase(first, actions, first)

    def _maybe_arm(self, now: float, actions: list) -> None:
        """Send the arm command once PX4 says it can arm (heartbeat system_status STANDBY)."""
        if not self._arm_sent and self.status.system_status == mavlink2.MAV_STATE_STANDBY:
            self._arm_sent = True
            self._command(Command.ARM, now, actions)

    def on_statustext(self, text: str, severity: int, now: float) -> list:
        """A whole STATUSTEXT from the autopilot; warnings and errors explain refusals."""
        actions: list = []
        if severity > mavlink2.MAV_SEVERITY_WARNING:
            return actions
        self._texts.append((now, text.strip()))
        if self._refused is not None and self.exit_code is None:
            return self._end_refused(text.strip(), actions)
        return actions

    def _end_refused(self, reason: str, actions: list) -> list:
        what, _ = self._refused
        actions.append(Action(ActionKind.WARN, f"PX4 refused {what}: {reason}"))
        return self._finish(1, f"{what} refused: {reason}", actions)

    def _recent_reason(self, now: float) -> str | None:
        for wall, text in reversed(self._texts):
            if now - wall <= REASON_BEFORE_S:
                return text
        return None

    def setpoint_refused(self, now: float) -> list:
        """The control step produced a non-finite setpoint, which was not sent: stop control, PX4 Hold."""
        actions: list = []
        if self.exit_code is not None or not self.streaming:
            return actions
        why = "the controller gave a non-finite setpoint (not sent)"
        if not self.status.armed:
            actions.append(Action(ActionKind.WARN, f"{why}: stopped control (vehicle disarmed)"))
            self.result_code = 1
            return self._finish(1, why, actions)
        return self._abort_to_px4(Mode.HOLD, why, now, actions)

    def on_command_result(self, name: str, result: int | None, now: float) -> list:
        """A final COMMAND_ACK result (None = none after every retry); modes are confirmed from heartbeats.

        A DENIED or TEMPORARILY_REJECTED arm or OFFBOARD request ends the attempt at once, with
        PX4's STATUSTEXT as the reason (sent before the ack, or within REASON_AFTER_S after it).
        """
        actions: list = []
        refused = result in REFUSALS and self.exit_code is None and self._refused is None and (
            (name == Command.ARM and self.phase == Phase.ARMING)
            or (name == Command.OFFBOARD and self.phase == Phase.OFFBOARD_REQUESTED))
        if refused:
            self._refused = ("arming" if name == Command.ARM else "the switch to OFFBOARD", now)
            reason = self._recent_reason(now)
            if reason is not None:
                return self._end_refused(reason, actions)
            return actions
        if result not in (mavlink2.MAV_RESULT_ACCEPTED, None):
            actions.append(Action(ActionKind.WARN, f"PX4 answered {name} with result {result}"))
        return actions

    def on_state(self, t: float, state: VehicleState, now: float) -> list:
        """Fresh, validated telemetry at autopilot time t [s]."""
        actions: list = []
        self.t_last = t
        self.state = state
        self.last_state_wall = now
        if self.exit_code is not None:
            return actions
        if self.phase == Phase.WAITING:
            self._set_phase(Phase.READY, actions)
        elif self.phase == Phase.STREAMING:
            if t - self._stream_start_t >= self.cfg.flight.stream_before:
                self.phase = Phase.OFFBOARD_REQUESTED
                self._command(Command.OFFBOARD, now, actions)
        elif self.phase in FLYING:
            self._supervise(t, state, now, actions)
        elif self.phase in (Phase.OFFBOARD_REQUESTED, Phase.ARMING, Phase.DISARMING):
            if t - self._command_t >= self.cfg.flight.mode_timeout:
                self._retry(now, actions)
        elif self.phase == Phase.LANDED:
            if state.velocity[2] > self.cfg.flight.fall_speed and self.status.landed_state != LANDED_STATE_ON_GROUND:
                self._false_contact(state, now, actions)
                return actions
            since = t - self._phase_start_t
            ground_known = self.status.landed_state == LANDED_STATE_ON_GROUND or self.status.landed_state == 0
            if since >= self.cfg.flight.thrust_cut and (ground_known or since >= self.cfg.flight.thrust_cut + 3.0):
                self.phase = Phase.DISARMING
                self._command(Command.DISARM, now, actions)
        return actions

    def _supervise(self, t: float, state: VehicleState, now: float, actions: list) -> None:
        cfg = self.cfg
        fence = cfg.geofence
        rel = state.position - self.home
        if fence.enabled and self.phase != Phase.LANDING and not fence.contains(rel):
            why = f"geofence crossed at {np.array2string(rel, precision=1)} m from home"
            if fence.action == "px4_land":
                self._abort_to_px4(Mode.LAND, why, now, actions, wait_disarm=True)
                return
            actions.append(Action(ActionKind.WARN, f"{why}: landing under control"))
            self.result_code = 1
            self.reason = "geofence"
            self._controlled_landing(actions)
            return
        tilt = math.degrees(math.acos(min(1.0, max(-1.0, mrp_tilt_cos(state.sigma)))))
        if tilt > cfg.limits.tilt_abort_deg:
            self._abort_to_px4(Mode.LAND, f"tilt {tilt:.0f} deg above the limit {cfg.limits.tilt_abort_deg:g}",
                               now, actions, wait_disarm=True)
            return
        tm = self.mission_time(t)
        ref_phase = Phase(self.trajectory.phase_at(tm))
        if ref_phase in FLYING and ref_phase != self.phase:
            self._set_phase(ref_phase, actions, ref_phase)
        if self.phase == Phase.LANDING:
            self._anchor_crawl(t, state)
            if self._touched_down(t, state):
                self._set_phase(Phase.LANDED, actions, "landed")

    def _anchor_crawl(self, t: float, state: VehicleState) -> None:
        """When the crawl begins, start it afresh where the vehicle is if it lags behind: a controller
        catching up with a reference that runs away would meet the ground faster than the crawl speed."""
        tm = self.mission_time(t)
        i = self.trajectory.segment_index(tm)
        seg = self.trajectory.segments[i]
        if self._crawl_anchored or not isinstance(getattr(seg, "inner", seg), Crawl):
            return
        self._crawl_anchored = True
        ref = self.trajectory.sample(tm)
        start = ref.position.copy()
        start[2] = min(start[2], float(state.position[2]))          # NED: the higher of the two
        # Same clock: the new crawl takes the old one's place (it began at most one sample ago, at rest).
        self.trajectory = Trajectory(self.trajectory.segments[:i] + [
            crawl_segment(start, self.ground_z, ref.yaw, self.cfg.flight)])

    def _touched_down(self, t: float, state: VehicleState) -> bool:
        """Touch-down: PX4's land detector says ON_GROUND, or PX4's ground-contact test done here: the
        vehicle no longer follows the crawl (the crawling reference is ``touchdown_lag`` below the estimate)
        although the thrust has dropped to ``touchdown_thrust`` of what the descent needed while the vehicle
        followed it, for
        ``touchdown_time`` s. Not the estimated vertical speed: a GPS-grade EKF's vz can be 0.3 m/s off
        near the ground, which also lets a vehicle hover while its estimate sinks; the thrust tells the
        two apart (the ground carries the weight). Or the crawl has reached ``land_crawl_depth``: a
        controller fooled by such a vz can also sit on the ground at hover thrust, keeping up with its
        sinking estimate; the thrust cut then probes the ground, and a fall resumes the descent."""
        fl = self.cfg.flight
        if self.status.landed_state == LANDED_STATE_ON_GROUND:
            return True
        tm = self.mission_time(t)
        if tm >= self.trajectory.duration + fl.touchdown_time:
            return True
        ref = self.trajectory.sample(tm)
        lag = ref.position[2] - state.position[2]
        thrust = self.thrust
        if math.isfinite(thrust):
            dt = max(t - self._last_crawl_t, 0.0) if math.isfinite(self._last_crawl_t) else 0.0
            a = min(dt / max(fl.touchdown_time, 1e-3), 1.0)
            self._thrust_avg = thrust if not math.isfinite(self._thrust_avg) else self._thrust_avg + a * (
                thrust - self._thrust_avg)
            if abs(lag) < 0.5 * fl.touchdown_lag:               # following the descent: what it needs
                self._crawl_thrust = self._thrust_avg
        self._last_crawl_t = t
        if ref.position[2] < self.ground_z - fl.land_crawl_height - 1e-6:    # not crawling yet
            self._contact_since = None
            self.contact_suspected = False
            return False
        self.contact_suspected = lag >= 0.5 * fl.touchdown_lag
        unloaded = (math.isfinite(self._crawl_thrust) and math.isfinite(self._thrust_avg)
                    and self._thrust_avg <= fl.touchdown_thrust * self._crawl_thrust)
        if lag >= fl.touchdown_lag and unloaded:
            if self._contact_since is None:
                self._contact_since = t
            return t - self._contact_since >= fl.touchdown_time
        self._contact_since = None
        return False

    def _false_contact(self, state: VehicleState, now: float, actions: list) -> None:
        """The vehicle falls during the thrust cut: it was not on the ground. Resume the crawl from here."""
        self.false_contacts += 1
        speed = float(state.velocity[2])
        if self.false_contacts > MAX_FALSE_CONTACTS:
            self._abort_to_px4(Mode.LAND, f"touch-down not confirmed {self.false_contacts} times", now, actions,
                               wait_disarm=True)
            return
        actions.append(Action(ActionKind.WARN, f"falling at {speed:.2f} m/s during the thrust cut: not on the "
                                               "ground, resuming the final descent"))
        self._controlled_landing(actions)

    def tick(self, now: float) -> list:
        """Wall-clock supervision: stale telemetry, lost heartbeat, command timeouts."""
        actions: list = []
        if self.exit_code is not None:
            return actions
        fl, st = self.cfg.flight, self.status
        if self._refused is not None:
            if now - self._refused[1] > REASON_AFTER_S:
                return self._end_refused("no reason given", actions)
            return actions
        if self.phase == Phase.ABORTING:
            hb_age = now - st.last_heartbeat if st.last_heartbeat is not None else math.inf
            if hb_age > self.cfg.link.heartbeat_lost:
                actions.append(Action(ActionKind.WARN, f"no autopilot heartbeat for {hb_age:.1f} s: the autopilot "
                                                      "is gone, exiting"))
                lost = "no autopilot heartbeat"
                return self._finish(1, self.reason if self.reason.startswith(lost) else f"{self.reason}; then {lost}",
                                    actions)
        if self.phase in STREAMING_PHASES:
            age = now - self.last_state_wall if self.last_state_wall is not None else math.inf
            hb_age = now - st.last_heartbeat if st.last_heartbeat is not None else math.inf
            why = None
            if age > self.cfg.telemetry.stale_timeout:
                why = f"no fresh telemetry for {age:.2f} s (limit {self.cfg.telemetry.stale_timeout:g} s)"
            elif hb_age > self.cfg.link.heartbeat_lost:
                why = f"no autopilot heartbeat for {hb_age:.1f} s"
            if why is not None:
                if not st.armed:
                    actions.append(Action(ActionKind.WARN, f"{why}: stopped control (vehicle disarmed)"))
                    self.result_code = 1
                    return self._finish(1, why, actions)
                mode = Mode.HOLD if self.height() > fl.low_altitude else Mode.LAND
                return self._abort_to_px4(mode, why, now, actions)
        if now - self._command_wall < fl.mode_timeout:
            return actions
        return self._retry(now, actions)

    def _retry(self, now: float, actions: list) -> list:
        """Re-issue a mode/arm/disarm request that the heartbeat has not confirmed yet."""
        fl, st = self.cfg.flight, self.status
        if self.phase == Phase.OFFBOARD_REQUESTED:
            if self._attempts >= 3:
                actions.append(Action(ActionKind.WARN, "PX4 did not switch to OFFBOARD"))
                return self._finish(1, "OFFBOARD refused", actions)
            self._command(Command.OFFBOARD, now, actions, first=False)
        elif self.phase == Phase.ARMING:
            if max(now - self._arming_wall, self.t_last - self._arming_t) > fl.arm_timeout:
                if self._arm_sent:
                    actions.append(Action(ActionKind.WARN, f"PX4 did not arm within {fl.arm_timeout:g} s"))
                    return self._finish(1, "arming not confirmed", actions)
                reason = self._texts[-1][1] if self._texts else "no reason given"
                actions.append(Action(ActionKind.WARN, f"PX4 was not ready to arm within {fl.arm_timeout:g} s "
                                                      f"(system_status {st.system_status}): {reason}"))
                return self._finish(1, f"not ready to arm: {reason}", actions)
            if self._arm_sent:
                self._command(Command.ARM, now, actions, first=False)
        elif self.phase == Phase.DISARMING:
            if max(now - self._first_command_wall, self.t_last - self._first_command_t) > fl.disarm_timeout:
                # Left in OFFBOARD without setpoints PX4 would take its offboard-loss failsafe, Return on current
                # PX4, and climb; its Land mode disarms the vehicle once its land detector agrees.
                return self._abort_to_px4(Mode.LAND, f"PX4 did not disarm within {fl.disarm_timeout:g} s of the "
                                          "touch-down", now, actions, wait_disarm=True)
            self._command(Command.DISARM, now, actions, first=False)
        elif self.phase == Phase.ABORTING:
            if now > self._abort_deadline:
                actions.append(Action(ActionKind.WARN, f"PX4 did not confirm {self._abort_mode.name}; exiting"))
                return self._finish(1, self.reason, actions)
            if not st.is_mode(self._abort_mode):
                self._command(_MODE_COMMANDS[self._abort_mode], now, actions, first=False)
        return actions


@dataclass
class ErrorStats:
    """RMS and maximum of the position error norm [m], per phase."""

    def __post_init__(self):
        self.sums: dict[Phase, list] = {}

    def add(self, phase: Phase, error: float) -> None:
        acc = self.sums.setdefault(phase, [0, 0.0, 0.0])
        acc[0] += 1
        acc[1] += error * error
        acc[2] = max(acc[2], error)

    def table(self) -> list[tuple[Phase, int, float, float]]:
        """(phase, samples, rms, max) in flight order."""
        return [(p, n, math.sqrt(s / n), m) for p, (n, s, m) in sorted(self.sums.items(), key=lambda kv: kv[0].code)]
