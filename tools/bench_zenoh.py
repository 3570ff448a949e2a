"""Zenoh link figures: the companion's hot path in-process; telemetry age and setpoint-to-actuator latency live.

    python -m tools.bench_zenoh                        # in-process: us per received sample, per setpoint sent
    python -m tools.bench_zenoh --px4 --mock --json out.json

In-process (``ZenohLink`` on a router session of a free local port): per received sample, the handler's
``Inbox.put`` to the translated MAVLink message and its frame for the log (decode, ``Px4Translation``, pack);
per setpoint, ``send_torque_thrust`` (offboard_control_mode + vehicle_torque_setpoint + vehicle_thrust_setpoint
encoded and put, a client session on loopback subscribed to them). Medians over ``--repeat`` batches of
``--number`` calls, with min and max.

``--px4``: real PX4 2026-05 (instance ``--instance``, Zenoh port 7450+N) as a client of our router.
- Telemetry age of vehicle_angular_velocity, vehicle_attitude, vehicle_odometry: arrival in Python minus
  PX4's ``timestamp_sample``. PX4's clock offset is unknown and SITL's clock runs about 0.5 % slow (its
  248.8 Hz), so the offset is the line through the per-second minima of (arrival - stamp), lowered to the
  fastest sample (``ClockFit``): the age is relative to the fastest sample (its transport time is not in it);
  the constant-offset figure (the minimum over the run) is printed beside it. PX4 stamps in 4 ms lockstep
  ticks. PX4's own publication delay is ``timestamp - timestamp_sample``.
- Setpoint-to-actuator: armed in OFFBOARD thrust_and_torque on the ground (thrust ``--thrust``, too little to
  lift), roll torque alternating +-``--torque`` every ``--step-ms``, setpoints at ``--rate``; the wall time from
  the put of a step's first setpoint to the arrival of the first actuator_motors sample whose roll pattern
  (the roll row of ``sih_quad_wrench_matrix``: motors 1, 2 against 0, 3) has the new sign. PX4 publishes its
  vehicle_torque_setpoint back (stamped on receipt) and actuator_motors carries the torque setpoint's
  ``timestamp_sample``: so PX4's receipt-to-allocator time is on its own clock. SIH lets the quad rock on its
  ground contact: at +-0.05 and thrust 0.2 it tilted up to 29 deg and PX4 left OFFBOARD for a failsafe in 2 of
  4 runs, hence the defaults +-0.02 and 0.1 (10 deg). The run reports the failsafe flags raised and the tilt.
``--mock``: sitl_mock --zenoh in real time: the telemetry age (the mock publishes no actuator_motors).
The load average is printed before and after.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from companion.console import Parser, number, run
from companion.control.actuator_map import ROLL, sih_quad_wrench_matrix
from companion.mavlink.px4 import MAIN_OFFBOARD, mavlink2, split_custom_mode
from companion.zenoh import px4_msgs as msgs
from sitl_mock.runs.fly_mock import free_port
from tools.bench import per_call_us
from tools.bench_companion import loadavg

TELEMETRY = (msgs.VEHICLE_ANGULAR_VELOCITY, msgs.VEHICLE_ATTITUDE, msgs.VEHICLE_ODOMETRY)
SETPOINTS = (msgs.OFFBOARD_CONTROL_MODE, msgs.VEHICLE_TORQUE_SETPOINT, msgs.VEHICLE_THRUST_SETPOINT)
ROLL_PATTERN = np.sign(sih_quad_wrench_matrix(1.0, 1.0, 1.0, 1.0)[ROLL])     # motor weights of +roll torque
CMD_DO_SET_MODE, CMD_ARM_DISARM, FORCE_DISARM = 176, 400, 21196.0
DEFAULT_INSTANCE = 5


def percentiles_ms(values_s) -> dict:
    """n, p50, p99, max [ms] of durations [s] (NaN without values)."""
    v = np.asarray(values_s, dtype=float) * 1e3
    if v.size == 0:
        return {"n": 0, "p50": math.nan, "p99": math.nan, "max": math.nan}
    return {"n": int(v.size), "p50": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


# -- in-process -------------------------------------------------------------------------------------------
def _samples() -> dict[str, bytes]:
    """One payload per telemetry topic, as PX4 sends it at rest on the ground."""
    q = (1.0, 0.0, 0.0, 0.0)
    return {
        "vehicle_odometry": msgs.VEHICLE_ODOMETRY.encode(
            timestamp=1_000_000, timestamp_sample=999_800, pose_frame=1, position=(0.1, 0.2, -0.05), q=q,
            velocity_frame=1, velocity=(0.01, 0.0, 0.0), angular_velocity=(0.001, 0.002, 0.003), quality=100),
        "vehicle_attitude": msgs.VEHICLE_ATTITUDE.encode(timestamp=1_000_100, timestamp_sample=1_000_000, q=q),
        "vehicle_angular_velocity": msgs.VEHICLE_ANGULAR_VELOCITY.encode(
            timestamp=1_000_100, timestamp_sample=1_000_000, xyz=(0.001, 0.002, 0.003)),
    }


def bench_hot_path(number: int = 2000, repeat: int = 15) -> dict:
    """us per call (median, min, max): each telemetry topic received and translated, a setpoint encoded and sent."""
    import zenoh

    from companion.zenoh.link import ZenohLink
    from companion.zenoh.session import Bus

    locator = f"tcp/127.0.0.1:{free_port()}"
    link = ZenohLink(f"zenoh:{locator}", tlog=lambda t_us, frame: None)
    peer = subscribers = None
    try:
        figures: dict = {"send_torque_thrust_no_subscriber_us": per_call_us(
            lambda: link.send_torque_thrust(1_000_000, (0.05, 0.0, 0.0), 0.2), number, repeat)}
        peer = Bus("client", locator)
        subscribers = [peer.session.declare_subscriber(kind.key("in"), zenoh.handlers.RingChannel(1))
                       for kind in SETPOINTS]
        link.bus.wait_peer(5.0)
        payloads = _samples()
        for topic in ("vehicle_odometry", "vehicle_attitude"):
            link.inbox.put(topic, payloads[topic])
        list(link.receive())
        put, receive = link.inbox.put, link.receive
        for kind in TELEMETRY:
            topic, payload = kind.topic, payloads[kind.topic]

            def one(topic=topic, payload=payload):
                put(topic, payload)
                for _ in receive():
                    pass
            figures[f"receive_{topic}_us"] = per_call_us(one, number, repeat)
        figures["translated_messages"] = link.received
        figures["encode_torque_thrust_us"] = per_call_us(lambda: (
            msgs.OFFBOARD_CONTROL_MODE.encode(timestamp=1, thrust_and_torque=True),
            msgs.VEHICLE_TORQUE_SETPOINT.encode(timestamp=1, timestamp_sample=1, xyz=(0.05, 0.0, 0.0)),
            msgs.VEHICLE_THRUST_SETPOINT.encode(timestamp=1, timestamp_sample=1, xyz=(0.0, 0.0, -0.2))),
            number, repeat)
        figures["send_torque_thrust_us"] = per_call_us(
            lambda: link.send_torque_thrust(1_000_000, (0.05, 0.0, 0.0), 0.2), number, repeat)
        figures["send_errors"] = link.send_errors
        return figures
    finally:
        for sub in subscribers or ():
            sub.undeclare()
        if peer is not None:
            peer.close()
        link.close()


# -- live runs --------------------------------------------------------------------------------------------
class Probe:
    """Samples of PX4's topics on the link's session, with arrival [time.monotonic s], decoded after the run."""

    def __init__(self, link, kinds):
        from companion.zenoh.session import Inbox
        self.inbox = Inbox()
        self.kinds = {kind.topic: kind for kind in kinds}
        self.items: list = []
        for kind in kinds:
            link.bus.subscribe(kind.key("out"), lambda payload, topic=kind.topic: self.inbox.put(topic, payload))

    def collect(self) -> None:
        self.items.extend(self.inbox.drain())

    def decoded(self, topic: str) -> list[tuple[float, object]]:
        kind = self.kinds[topic]
        return [(arrival, kind.decode(payload)) for t, payload, arrival in self.items if t == topic]

    def close(self) -> None:
        self.inbox.close()


class ClockFit:
    """Our clock minus PX4's [s] along the run: the line through the per-second minima of (arrival -
    timestamp_sample) over the telemetry, lowered to touch the fastest sample (so it includes the fastest
    transport). PX4 SITL's clock may run at another rate than the wall clock (``skew_ppm``)."""

    def __init__(self, arrival: np.ndarray, lag: np.ndarray, window_s: float = 1.0):
        bins = np.floor((arrival - arrival.min()) / window_s)
        keys = np.unique(bins)
        t = np.array([arrival[bins == k][np.argmin(lag[bins == k])] for k in keys])
        m = np.array([lag[bins == k].min() for k in keys])
        self.slope, self.intercept = np.polyfit(t, m, 1) if t.size > 1 else (0.0, float(m[0]))
        self.intercept += float((lag - self(arrival)).min())
        self.skew_ppm = float(self.slope * 1e6)

    def __call__(self, t):
        return self.intercept + self.slope * np.asarray(t, dtype=float)


def clock_fit(probe: Probe) -> ClockFit | None:
    rows = [(a, a - m.timestamp_sample * 1e-6) for kind in TELEMETRY for a, m in probe.decoded(kind.topic)]
    if not rows:
        return None
    arrival, lag = (np.array(v) for v in zip(*rows))
    return ClockFit(arrival, lag)


def telemetry_age(probe: Probe, fit: ClockFit | None) -> dict:
    """Per telemetry topic: age over the fastest sample (offset ``fit``), PX4's publication delay."""
    out = {}
    for kind in TELEMETRY:
        rows = probe.decoded(kind.topic)
        if not rows or fit is None:
            out[kind.topic] = {"samples": 0}
            continue
        arrival = np.array([a for a, _ in rows])
        sample_us = np.array([m.timestamp_sample for _, m in rows], dtype=np.int64)
        sample = sample_us * 1e-6
        stamp = np.array([m.timestamp for _, m in rows], dtype=float) * 1e-6
        lag = arrival - sample
        span = arrival[-1] - arrival[0]
        out[kind.topic] = {
            "samples": int(lag.size), "rate_hz": (lag.size - 1) / span if span > 0 else math.nan,
            "age_over_fastest_ms": percentiles_ms(lag - fit(arrival)),
            "age_over_fastest_constant_offset_ms": percentiles_ms(lag - lag.min()),
            "publication_delay_ms": percentiles_ms(stamp - sample),
            "stamp_resolution_us": int(np.gcd.reduce(np.diff(sample_us))) if sample_us.size > 1 else 0}
    return out


class Vehicle:
    """The link's HEARTBEAT and COMMAND_ACK as the run goes; setpoints and commands out."""

    def __init__(self, link, probe: Probe):
        self.link, self.probe = link, probe
        self.armed = self.offboard = False
        self.acks: list[tuple[int, int]] = []
        self.changes: list[tuple[float, bool, bool]] = []      # (time.monotonic s, armed, offboard)

    def poll(self) -> None:
        for msg in self.link.receive():
            if isinstance(msg, mavlink2.MAVLink_heartbeat_message):
                self.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                self.offboard = split_custom_mode(msg.custom_mode)[0] == MAIN_OFFBOARD
                if not self.changes or self.changes[-1][1:] != (self.armed, self.offboard):
                    self.changes.append((time.monotonic(), self.armed, self.offboard))
            elif isinstance(msg, mavlink2.MAVLink_command_ack_message):
                self.acks.append((msg.command, msg.result))
        self.probe.collect()

    def stream(self, seconds: float, rate: float, torque: float, thrust: float, until=None) -> bool:
        """Setpoints at ``rate`` [Hz] for ``seconds`` or until ``until()``; True if it came."""
        period, t_next = 1.0 / rate, time.monotonic()
        deadline = t_next + seconds
        while time.monotonic() < deadline:
            self.link.send_torque_thrust(self.link.px4_time_us(), (torque, 0.0, 0.0), thrust)
            self.poll()
            if until is not None and until():
                return True
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        return until is None

    def command(self, cmd: int, params: tuple, done, rate: float, thrust: float, patience: float = 10.0) -> bool:
        """``cmd`` every 0.5 s, setpoints streaming between, until ``done()``; False after ``patience`` [s]."""
        deadline = time.monotonic() + patience
        while time.monotonic() < deadline:
            self.link.send_command_long(cmd, params)
            if self.stream(0.5, rate, 0.0, thrust, until=done):
                return True
        return False


def torque_steps(vehicle: Vehicle, steps: int, step_s: float, rate: float, torque: float,
                 thrust: float) -> list[dict]:
    """Roll torque +-``torque`` alternating every ``step_s``; per step: sign, marker, put time [monotonic s]."""
    link, period = vehicle.link, 1.0 / rate
    per_step = max(1, round(step_s * rate))
    marker, out = 0, []
    t_next = time.monotonic()
    for i in range(steps * per_step):
        sign = 1.0 if (i // per_step) % 2 == 0 else -1.0
        marker = max(marker + 1, link.px4_time_us())
        t_put = time.monotonic()
        link.send_torque_thrust(marker, (sign * torque, 0.0, 0.0), thrust)
        if i % per_step == 0:
            out.append({"sign": sign, "marker": marker, "t_put": t_put})
        vehicle.poll()
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))
    return out


def actuator_latency(probe: Probe, steps: list[dict]) -> dict:
    """Put-to-actuator_motors figures of the steps (the first step, from zero torque, is left out)."""
    motors = probe.decoded("actuator_motors")
    echoes = {m.timestamp_sample: (a, m.timestamp) for a, m in probe.decoded("vehicle_torque_setpoint")}
    arrival = np.array([a for a, _ in motors])
    roll = np.array([float(np.dot(ROLL_PATTERN, m.control[:4])) for _, m in motors])
    wall, same, receipt_to_motors, put_to_echo = [], [], [], []
    missed = 0
    for step in steps[1:]:
        after = np.flatnonzero((arrival > step["t_put"]) & (np.sign(roll) == step["sign"]))
        if after.size == 0:
            missed += 1
            continue
        k = int(after[0])
        wall.append(arrival[k] - step["t_put"])
        m = motors[k][1]
        same.append(m.timestamp_sample == step["marker"])
        echo = echoes.get(m.timestamp_sample)
        if echo is not None:
            receipt_to_motors.append((m.timestamp - echo[1]) * 1e-6)
        own = echoes.get(step["marker"])
        if own is not None:
            put_to_echo.append(own[0] - step["t_put"])
    return {"steps": len(steps) - 1, "missed": missed, "actuator_samples": len(motors),
            "put_to_actuator_arrival_ms": percentiles_ms(wall),
            "first_reflecting_sample_is_from_the_step_setpoint": int(sum(same)),
            "px4_receipt_to_actuator_motors_ms": percentiles_ms(receipt_to_motors),
            "put_to_torque_echo_arrival_ms": percentiles_ms(put_to_echo)}


def raised_flags(probe: Probe, t0: float) -> list[tuple[float, str]]:
    """(time after ``t0`` [s], name) of each failsafe_flags boolean that came on after the first sample."""
    out, before = [], None
    for arrival, m in probe.decoded("failsafe_flags"):
        on = {k for k, v in m._asdict().items() if v is True}
        if before is not None:
            out.extend((round(arrival - t0, 3), name) for name in sorted(on - before))
        before = on
    return out


def max_tilt_deg(probe: Probe) -> float:
    """Largest angle between body z and NED down over vehicle_attitude [deg]: the quad rocks on the ground."""
    cos = [1.0 - 2.0 * (m.q[1] ** 2 + m.q[2] ** 2) for _, m in probe.decoded("vehicle_attitude")]
    return float(np.degrees(np.arccos(np.clip(min(cos), -1.0, 1.0)))) if cos else math.nan


def bench_px4(instance: int, steps: int, step_ms: float, rate: float, torque: float, thrust: float) -> dict:
    """Telemetry age and setpoint-to-actuator latency on PX4 2026-05 (booted here, stopped at the end)."""
    from companion.zenoh.link import ZenohLink
    from tools.px4_sitl import ZENOH_PUBLISHERS, px4_command, start_px4_zenoh, zenoh_port

    port = zenoh_port(instance)
    px4 = start_px4_zenoh(instance, port, publishers=(*ZENOH_PUBLISHERS, "vehicle_torque_setpoint", "failsafe_flags"))
    link = probe = None
    try:
        for name, value in (("COM_DISARM_PRFLT", "-1"), ("COM_LOW_BAT_ACT", "0")):   # it sits armed on the ground
            px4_command(px4, "param", "set", name, value)
        link = ZenohLink(f"zenoh:tcp/127.0.0.1:{port}", source_system=255, source_component=190)
        link.set_target(px4.sysid, 1)
        probe = Probe(link, (*TELEMETRY, msgs.ACTUATOR_MOTORS, msgs.VEHICLE_TORQUE_SETPOINT, msgs.FAILSAFE_FLAGS))
        if not link.bus.wait_peer(30.0):
            raise RuntimeError(f"PX4 did not connect to tcp/127.0.0.1:{port} within 30 s")
        vehicle = Vehicle(link, probe)
        vehicle.stream(20.0, rate, 0.0, thrust, until=lambda: len(probe.items) > 500)
        vehicle.stream(2.0, rate, 0.0, thrust)
        if not vehicle.command(CMD_DO_SET_MODE, (1.0, 6.0), lambda: vehicle.offboard, rate, thrust):
            raise RuntimeError(f"PX4 did not switch to OFFBOARD (acks {vehicle.acks[-3:]})")
        if not vehicle.command(CMD_ARM_DISARM, (1.0,), lambda: vehicle.armed, rate, thrust):
            raise RuntimeError(f"PX4 did not arm (acks {vehicle.acks[-3:]})")
        vehicle.stream(0.5, rate, 0.0, thrust)
        t0 = time.monotonic()
        plan = torque_steps(vehicle, steps + 1, step_ms * 1e-3, rate, torque, thrust)
        t_end = time.monotonic()
        stayed = vehicle.armed and vehicle.offboard and not any(t0 < t <= t_end for t, *_ in vehicle.changes)
        vehicle.stream(0.3, rate, 0.0, 0.0)
        disarmed = vehicle.command(CMD_ARM_DISARM, (0.0,), lambda: not vehicle.armed, rate, 0.0, patience=1.5) \
            or vehicle.command(CMD_ARM_DISARM, (0.0, FORCE_DISARM), lambda: not vehicle.armed, rate, 0.0)
        probe.collect()
        fit = clock_fit(probe)
        return {"instance": instance, "locator": f"tcp/127.0.0.1:{port}", "steps_seconds": t_end - t0,
                "armed_offboard_throughout": stayed, "disarmed": disarmed,
                "state_changes_s": [(round(t - t0, 3), a, o) for t, a, o in vehicle.changes],
                "failsafe_flags_raised_s": raised_flags(probe, t0),
                "max_tilt_deg": max_tilt_deg(probe),
                "px4_clock_skew_ppm": fit.skew_ppm if fit else math.nan,
                "telemetry": telemetry_age(probe, fit), "actuator": actuator_latency(probe, plan)}
    finally:
        if probe is not None:
            probe.close()
        if link is not None:
            link.close()
        px4.stop()


def bench_mock(seconds: float) -> dict:
    """Telemetry age of sitl_mock --zenoh in real time (a client of our router on a free port)."""
    from companion.zenoh.link import ZenohLink
    from sitl_mock.runs.fly_mock import start_mock_process, stop_process

    port = free_port()
    link = ZenohLink(f"zenoh:tcp/127.0.0.1:{port}")
    probe = Probe(link, TELEMETRY)
    proc = None
    try:
        proc, _ = start_mock_process(["--px4", "2026-05", "--zenoh", f"tcp/127.0.0.1:{port}",
                                      "--zenoh-angular-velocity", "--disturbance", "none", "--quiet"],
                                     subprocess.DEVNULL)
        if not link.bus.wait_peer(30.0):
            raise RuntimeError(f"sitl_mock did not connect to tcp/127.0.0.1:{port} within 30 s")
        vehicle = Vehicle(link, probe)
        vehicle.stream(20.0, 50.0, 0.0, 0.0, until=lambda: len(probe.items) > 100)
        probe.items.clear()
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            link.wait(0.05)
            vehicle.poll()
        fit = clock_fit(probe)
        return {"seconds": seconds, "clock_skew_ppm": fit.skew_ppm if fit else math.nan,
                "telemetry": telemetry_age(probe, fit),
                "actuator": "n/a: the mock publishes no actuator_motors"}
    finally:
        if proc is not None:
            stop_process(proc)
        probe.close()
        link.close()


# -- output -----------------------------------------------------------------------------------------------
def _row(label: str, p: dict) -> str:
    return f"  {label:48s} {p['p50']:8.3f} {p['p99']:8.3f} {p['max']:8.3f} {p['n']:7d}"


def show(figures: dict) -> None:
    hot = figures["in_process"]
    print("in-process (us per call: median, min-max):")
    for key, value in hot.items():
        if isinstance(value, tuple):
            print(f"  {key:48s} {value[0]:8.2f}   ({value[1]:.2f}-{value[2]:.2f})")
    for name in ("px4", "mock"):
        live = figures.get(name)
        if not isinstance(live, dict):
            if live:
                print(f"{name}: {live}")
            continue
        skew = live.get("px4_clock_skew_ppm", live.get("clock_skew_ppm"))
        print(f"{name}: telemetry age over the fastest sample (PX4's clock offset: the line through the minima of "
              f"arrival - timestamp_sample, skew {skew:.0f} ppm)")
        print(f"  {'ms':48s} {'p50':>8s} {'p99':>8s} {'max':>8s} {'n':>7s}")
        for topic, t in live["telemetry"].items():
            if t["samples"]:
                print(_row(f"{topic} age", t["age_over_fastest_ms"]))
                print(_row(f"{topic} age, constant offset", t["age_over_fastest_constant_offset_ms"]))
                print(_row(f"{topic} PX4 publication delay", t["publication_delay_ms"]))
        act = live["actuator"]
        if isinstance(act, dict):
            print(_row("setpoint put -> actuator_motors arrival", act["put_to_actuator_arrival_ms"]))
            print(_row("PX4 torque receipt -> actuator_motors (PX4 clock)", act["px4_receipt_to_actuator_motors_ms"]))
            print(_row("put -> torque setpoint echo arrival", act["put_to_torque_echo_arrival_ms"]))
            print(f"  steps {act['steps']}, missed {act['missed']}, first reflecting sample from the step's own "
                  f"setpoint {act['first_reflecting_sample_is_from_the_step_setpoint']}; armed in OFFBOARD "
                  f"throughout: {live['armed_offboard_throughout']}; disarmed: {live['disarmed']}; "
                  f"(t [s], armed, offboard): {live['state_changes_s']}; failsafe flags raised: "
                  f"{live['failsafe_flags_raised_s'] or 'none'}; max tilt {live['max_tilt_deg']:.1f} deg")
        else:
            print(f"  actuator: {act}")


def build_parser():
    p = Parser(prog="python -m tools.bench_zenoh", description=__doc__.splitlines()[0])
    p.add_argument("--number", type=number(1, 10**6, int), default=2000, help="calls per batch (2000)")
    p.add_argument("--repeat", type=number(1, 1000, int), default=15, help="batches (15)")
    p.add_argument("--px4", action="store_true", help="also measure on real PX4 2026-05")
    p.add_argument("--mock", action="store_true", help="also measure against sitl_mock --zenoh in real time")
    p.add_argument("--instance", type=number(0, 99, int), default=DEFAULT_INSTANCE,
                   help=f"PX4 instance, Zenoh port 7450+N ({DEFAULT_INSTANCE})")
    p.add_argument("--steps", type=number(2, 10000, int), default=200, help="torque steps (200)")
    p.add_argument("--step-ms", type=number(20, 2000), default=100.0, help="time between torque steps [ms] (100)")
    p.add_argument("--rate", type=number(50, 500), default=100.0, help="setpoint rate [Hz] (100)")
    p.add_argument("--torque", type=number(0.01, 0.2), default=0.02, help="roll torque step, normalised (0.02)")
    p.add_argument("--thrust", type=number(0.0, 0.3), default=0.1, help="collective thrust on the ground (0.1)")
    p.add_argument("--mock-seconds", type=number(1, 600), default=10.0, help="mock telemetry window [s] (10)")
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the figures there")
    return p


def main(argv=None) -> int:
    return run("python -m tools.bench_zenoh", _main, argv)


def _main(argv) -> int:
    args = build_parser().parse_args(argv)
    figures: dict = {"load_average_before": loadavg()}
    print(f"load average before: {figures['load_average_before']}")
    figures["in_process"] = bench_hot_path(args.number, args.repeat)
    if args.px4:
        from tools.px4_sitl import ZENOH_BUILD, build_missing
        missing = build_missing(ZENOH_BUILD)
        figures["px4"] = f"skipped: {missing}" if missing else bench_px4(
            args.instance, args.steps, args.step_ms, args.rate, args.torque, args.thrust)
    if args.mock:
        figures["mock"] = bench_mock(args.mock_seconds)
    figures["load_average_after"] = loadavg()
    show(figures)
    print(f"load average after: {figures['load_average_after']}")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=1, default=float) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
