"""The control step: one setpoint per fresh state, and that step's record in the flight log.

With a controller phase, the state is carried over the link latency and PX4's rate loop
(``StatePredictor``), the controller runs at the time its command will act on the attitude
that loop is converging to, the body rates are clipped to
``limits.rate_max_deg_s`` and the thrust goes through the thrust model and ``limits``.
Otherwise the setpoint is idle (zero rates and thrust) or the touch-down thrust cut.
Every setpoint sent is one SET_ATTITUDE_TARGET and one DEBUG_FLOAT_ARRAY record.
While the ground carries the vehicle (``GroundContact``) an adaptive controller's estimates hold.
"""

from __future__ import annotations

import math
import time

import numpy as np

from companion.control.predictor import StatePredictor
from companion.control.protocol import Controller, model_mass
from companion.control.state import Signals, VehicleState
from companion.flight.flightlog import CONTROL_ARRAY_ID, CONTROL_ARRAY_NAME, CONTROL_INDEX, ControlRecord
from companion.flight.sequence import ErrorStats, FlightSequence, Phase, SetpointKind
from companion.flight.settings import CompanionConfig
from companion.mavlink.system import LANDED_STATE_ON_GROUND, AutopilotStatus, TimeSync

LATENCY_SAMPLES = 1 << 16
MAX_AUTO_HORIZON_S = 0.2   # a longer measured horizon is not trusted as latency
GRAVITY = 9.81
# The controller's internal signals the control record holds (companion.flight.flightlog.CONTROL_LAYOUT).
RECORDED_SIGNALS = ("sigma_d", "s1", "s2", "s3", "s4", "m_hat", "xi_hat", "omega_d", "d_hat", "kv_hat")
# Thrust well below hover (docs/derivation.md, "Adaptation on the ground"): the commanded T_d below this share
# of m_hat g for LOW_THRUST_TIME_S asks for a downward acceleration above (1 - share) g = 4.9 m/s^2 for longer
# than any flight manoeuvre here does; on the ground it is the thrust the position loop winds down to.
LOW_THRUST_FRACTION = 0.5
LOW_THRUST_TIME_S = 0.1


class GroundContact:
    """Whether the ground may carry the vehicle, decided once per control step from what the companion knows.

    Any of: PX4's land detector says ON_GROUND (EXTENDED_SYS_STATE landed_state 1); the landing crawls (its
    reference within ``land_crawl_height`` of the estimated ground: the real ground is anywhere from there
    on, and the sequence's contact suspicion, a stalled crawl, lies inside it); or the commanded thrust has
    been below ``fraction`` of the weight m_hat g for ``hold_s``. Pure apart from the time the low thrust
    began; ``reset`` forgets it.
    """

    def __init__(self, fraction: float = LOW_THRUST_FRACTION, hold_s: float = LOW_THRUST_TIME_S):
        self.fraction = fraction
        self.hold_s = hold_s
        self._low_since = math.nan

    def reset(self) -> None:
        self._low_since = math.nan

    def update(self, t: float, landed_state: int, crawling: bool, thrust: float, weight: float) -> bool:
        """True if the ground may carry the vehicle at time t [s]. ``crawling``: the reference is in the
        landing crawl; ``thrust`` [N]: the last commanded T_d; ``weight`` [N]: m_hat g (either NaN: no
        thrust test)."""
        if not thrust < self.fraction * weight:       # also NaN
            self._low_since = math.nan
        elif math.isnan(self._low_since):
            self._low_since = t
        return (landed_state == LANDED_STATE_ON_GROUND or crawling
                or t - self._low_since >= self.hold_s)       # False while _low_since is NaN


def signal_copy(layout: dict) -> tuple[np.ndarray, np.ndarray]:
    """(indices into a Signals' values, indices into the control record) of the ``RECORDED_SIGNALS`` in
    ``layout`` (a Signals layout: name -> int or slice)."""
    source, target = [], []
    for name in RECORDED_SIGNALS:
        if name not in layout:
            continue
        index = layout[name]
        src = [index] if isinstance(index, int) else list(range(index.start, index.stop))
        dst = list(range(CONTROL_INDEX[name].start, CONTROL_INDEX[name].stop))
        if len(src) != len(dst):
            raise ValueError(f"signal {name!r} has {len(src)} values, the control record {len(dst)}")
        source += src
        target += dst
    return np.array(source, dtype=np.intp), np.array(target, dtype=np.intp)


class ControlStep:
    """Controller, limits and thrust model between a state sample and the setpoint on the wire."""

    def __init__(self, controller: Controller, cfg: CompanionConfig, rate: float, timesync: TimeSync,
                 status: AutopilotStatus | None = None, level: str = "rates"):
        self.controller = controller
        self.level = level                  # "rates": body rates + thrust; "torque": normalised torque + thrust
        self.actuator_map = None            # companion.control.actuator_map.ActuatorMap, for the torque level
        self.torque_n = np.zeros(3)         # normalised torque as sent [-1, 1], FRD
        self.position_target = getattr(controller, "position_target", False)
        self.cfg = cfg
        self.timesync = timesync
        self.status = status or AutopilotStatus()
        self.link = None
        self.predictor = StatePredictor(rate_time_constant=cfg.rate_loop.time_constant)
        self.rate_max = np.radians(np.array(cfg.limits.rate_max_deg_s))
        self._rate_max = self.rate_max.tolist()
        self.step_period = 1.0 / rate
        self.t_last_step = -math.inf
        self.steps = 0
        self.latencies = np.zeros(LATENCY_SAMPLES)
        self.last_thrust = 0.0
        self.last_error = math.nan
        self.saturated = False
        self.record = ControlRecord()
        self._signals_layout, self._signals_copy = None, None
        self.omega_c = np.zeros(3)
        self.stats = ErrorStats()
        # While the ground carries the vehicle an adaptive controller's estimates hold (its step's
        # ground_contact): the adaptation would take the weight the ground carries for a lighter vehicle.
        self.adaptive = hasattr(controller, "estimates")
        self.ground = GroundContact()
        self.ground_contact = False
        self.last_thrust_n = math.nan

    def warm_up(self, flight: FlightSequence) -> None:
        """Compile and exercise the control path once so that the first real step does not wait for numba."""
        from companion.control import mrp
        mrp.warm_up()
        ref = flight.trajectory.sample(0.0)
        probe = VehicleState(ref.position.copy(), np.zeros(3), np.zeros(3), np.zeros(3))
        if not self.position_target:
            self.controller.step(0.0, probe, ref)
            self.controller.step(0.01, probe, ref)
        self.controller.reset()
        self.cfg.thrust_model.to_normalised(10.0)
        self.predictor.record(0.0, np.zeros(3), 10.0)
        self.predictor.predict(probe, 0.0, 0.02, 1.0)
        self.predictor.clear()

    def new_flight(self) -> None:
        """The next flight from the ground in the same process (``--repeat``) starts as a fresh process
        would: the estimates at their configured initial values, no predictor history, fresh error
        statistics."""
        self.controller.reset()
        self.predictor.clear()
        self.stats = ErrorStats()
        self.ground.reset()
        self.ground_contact = False
        self.last_thrust_n = math.nan

    def due(self, t: float, kind: SetpointKind = SetpointKind.CONTROL) -> bool:
        """True if a state at autopilot time t [s] gets a step (at most ``rate``, on autopilot time;
        position targets for PX4's own control at the pace of ``px4_position``)."""
        if t - self.t_last_step < 0.75 * self.step_period:
            return False
        return not (self.position_target and kind is SetpointKind.CONTROL) or self.controller.due(t)

    def model_mass(self) -> float:
        return model_mass(self.controller)

    def latency_horizon(self, t_sample: float) -> float:
        """Seconds from the state sample taken at autopilot time ``t_sample`` to the moment its command acts.

        ``auto``: the sample's age now (TIMESYNC), half the round trip for the uplink and the
        rate loop's delay inside the autopilot; 0 while the autopilot clock is not known to
        run in real time (lockstep, a speed factor), where no wall-clock measure applies.
        """
        link = self.cfg.link
        if self.level == "torque":
            return 0.0                      # the predictor models PX4's rate loop, which the torque level bypasses
        if link.latency_compensation == "fixed":
            return link.latency_s
        ts = self.timesync
        if link.latency_compensation == "off" or not ts.realtime:
            return 0.0
        age = ts.autopilot_time(time.monotonic_ns()) - t_sample
        horizon = min(max(age, 0.0), MAX_AUTO_HORIZON_S) + 0.5e-9 * ts.rtt_ns + self.cfg.rate_loop.delay
        return min(horizon, MAX_AUTO_HORIZON_S)

    def run(self, t: float, state: VehicleState, flight: FlightSequence, arrival: float) -> tuple[SetpointKind, bool]:
        """Send the setpoint for the state at autopilot time t [s] (received at ``arrival``, perf_counter s).

        Returns the kind of setpoint and whether it went out: a non-finite one never does (it is
        only logged), and the caller must stop control.
        """
        self.t_last_step = t
        kind = flight.setpoint_kind
        rec = self.record
        rec.clear()
        omega_c = self.omega_c
        if kind is SetpointKind.CONTROL and self.position_target:
            thrust, sent = self._position_target(t, state, flight)
        else:
            if kind is SetpointKind.CONTROL:
                thrust = self._control(t, state, flight)
            else:
                omega_c[:] = 0.0
                self.torque_n[:] = 0.0
                thrust = self.last_thrust * flight.cut_fraction(t) if kind is SetpointKind.CUT else 0.0
            if self.level == "torque":
                sent = self.link.send_torque_thrust(int(t * 1e6), self.torque_n, thrust)
            else:
                sent = self.link.send_body_rates(int(t * 1000), float(omega_c[0]), float(omega_c[1]),
                                                 float(omega_c[2]), thrust)
        flight.thrust = thrust if math.isfinite(thrust) else self.last_thrust
        latency = time.perf_counter() - arrival
        if sent:
            self.latencies[self.steps % LATENCY_SAMPLES] = latency
            self.steps += 1
        rec.set("pos", state.position)
        rec.set("vel", state.velocity)
        rec.set("sigma", state.sigma)
        rec.set("omega", state.omega)
        rec.set("omega_c", omega_c)
        rec.set("thrust", thrust)
        rec.set("phase", flight.phase.code)
        rec.set("t_mission", flight.mission_time(t) if flight.t0 is not None else math.nan)
        rec.set("latency_ms", latency * 1e3)
        self.link.log_debug_float_array(int(t * 1e6), CONTROL_ARRAY_NAME, CONTROL_ARRAY_ID, rec.data)
        return kind, sent

    def _position_target(self, t: float, state: VehicleState, flight: FlightSequence) -> tuple[float, bool]:
        """PX4's own position control flies the reference: (PX4's thrust as it reports it, sent)."""
        ref = flight.reference(t)
        self.omega_c[:] = math.nan
        sent = self.link.send_position_target(int(t * 1000), ref.position, ref.velocity, ref.acceleration,
                                              ref.yaw, ref.yaw_rate)
        reported = self.status.thrust_setpoint
        self.last_thrust = (reported if math.isfinite(reported)
                            else self.cfg.thrust_model.to_normalised(self.model_mass() * GRAVITY))
        self._track(state, ref, flight)
        return self.last_thrust, sent

    def _track(self, state: VehicleState, ref, flight: FlightSequence) -> None:
        """The position error of this step into the statistics, the reference into the record."""
        err = state.position - ref.position
        self.last_error = float(np.sqrt(err @ err))
        self.stats.add(flight.phase, self.last_error)
        rec = self.record
        rec.set("pos_d", ref.position)
        rec.set("vel_d", ref.velocity)
        rec.set("yaw_d", ref.yaw)

    def _record_signals(self, signals) -> None:
        """The controller's signals that the record has a field for (``RECORDED_SIGNALS``) into it; those it
        lacks stay NaN. The MSMC's come as one array with a fixed layout: one indexed copy per step."""
        data = self.record.data
        if not isinstance(signals, Signals):
            for name in RECORDED_SIGNALS:
                data[CONTROL_INDEX[name]] = signals.get(name, math.nan)
            return
        if signals.layout is not self._signals_layout:
            self._signals_layout, self._signals_copy = signals.layout, signal_copy(signals.layout)
        source, target = self._signals_copy
        data[target] = signals.values[source]

    def _control(self, t: float, state: VehicleState, flight: FlightSequence) -> float:
        """The controller's setpoint into ``omega_c``; returns the normalised thrust."""
        ref = flight.reference(t)
        horizon = self.latency_horizon(t)
        t_effect = t + horizon
        mass = self.model_mass()
        predicted = self.predictor.predict(state, t, t_effect, mass)
        settled = self.predictor.settled(predicted)
        ref_effect = flight.reference(t_effect) if horizon > 0 else ref
        if self.adaptive:
            crawling = (flight.phase is Phase.LANDING
                        and ref.position[2] >= flight.ground_z - self.cfg.flight.land_crawl_height - 1e-6)
            self.ground_contact = self.ground.update(t, self.status.landed_state, crawling, self.last_thrust_n,
                                                     mass * GRAVITY)
            out = self.controller.step(t_effect, settled, ref_effect, self.saturated, self.ground_contact)
            self.last_thrust_n = out.thrust
        else:
            out = self.controller.step(t_effect, settled, ref_effect, self.saturated)
        omega_c = self.omega_c
        wanted = out.omega_c.tolist()
        torque = self.level == "torque"
        if not (math.isfinite(out.thrust) and all(math.isfinite(w) for w in wanted)
                and (not torque or math.isfinite(float(out.torque.sum())))):
            np.clip(out.omega_c, -self.rate_max, self.rate_max, out=omega_c)
            self.record.set("T_d", out.thrust)
            self.record.set("tau_d", out.torque)
            return math.nan                 # refused at the wire; the caller stops control
        saturated = False
        for i, (w, w_max) in enumerate(zip(wanted, self._rate_max)):
            saturated = saturated or (abs(w) > w_max and not torque)
            omega_c[i] = min(max(w, -w_max), w_max)
        if torque:
            u = self.actuator_map.torque_to_normalised(out.torque)
            saturated = saturated or float(np.max(np.abs(u))) > 1.0
            np.clip(u, -1.0, 1.0, out=self.torque_n)
        raw = self.cfg.thrust_model.to_normalised(out.thrust)
        lim = self.cfg.limits
        thrust = min(max(raw, lim.thrust_min), lim.thrust_max)
        self.predictor.record(t_effect, omega_c, self.cfg.thrust_model.to_newton(thrust))
        self.saturated = raw >= lim.thrust_max or saturated
        self.last_thrust = thrust
        self._track(state, ref, flight)
        rec = self.record
        rec.set("horizon_ms", horizon * 1e3)
        self._record_signals(out.signals)
        rec.set("T_d", out.thrust)
        rec.set("tau_d", out.torque)
        rec.set("saturated", float(self.saturated))
        return thrust
