"""The mock's Zenoh bridge (PX4 2026-05): keys, payloads, commands, thrust_and_torque offboard, lockstep.

A router Bus stands in for the companion; the mock runs in-process as its client, driven period by period.
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh")

from companion.control.actuator_map import actuator_map_from_parameters  # noqa: E402
from companion.zenoh import px4_msgs  # noqa: E402
from companion.zenoh.session import Bus, Inbox  # noqa: E402
from sitl_mock.autopilot import zenoh_io  # noqa: E402
from sitl_mock.runs.fly_mock import free_port  # noqa: E402
from sitl_mock.server import TICK, MockServer, Options  # noqa: E402

TRAFFIC = Path(__file__).parent / "data" / "px4_zenoh_2026-05" / "traffic.json"
PERIOD = 0.01
SYSID = 1


class Companion:
    """The router side: collects PX4's publications, publishes PX4's inbound topics."""

    def __init__(self, port: int):
        self.bus = Bus("router", f"tcp/127.0.0.1:{port}")
        self.inbox = Inbox()
        self.sizes: dict[str, set] = {}
        self.latest: dict[str, object] = {}
        self.odometry_count = 0
        for topic in (*zenoh_io.OUT_RATES_HZ, "vehicle_command_ack"):
            self.bus.subscribe(px4_msgs.BY_TOPIC[topic].key("out"),
                               lambda payload, topic=topic: self.inbox.put(topic, bytes(payload)))
        self._pub = {t: self.bus.publisher(px4_msgs.BY_TOPIC[t].key("in")) for t in zenoh_io.IN_TOPICS}

    def put(self, topic: str, **fields) -> None:
        self._pub[topic](px4_msgs.BY_TOPIC[topic].encode(**fields))

    def collect(self) -> list:
        out = []
        for topic, payload, *_ in self.inbox.drain():
            self.sizes.setdefault(topic, set()).add(len(payload))
            msg = px4_msgs.BY_TOPIC[topic].decode(payload)
            self.latest[topic] = msg
            self.odometry_count += topic == "vehicle_odometry"
            out.append((topic, msg))
        return out

    def close(self) -> None:
        self.bus.close()


def _options(port: int, **kw) -> Options:
    return Options(gcs_port=0, gcs_remote_port=0, onboard_port=0, onboard_remote_port=0, display_port=0,
                   display_remote_port=0, disturbance="none", quiet=True, boot_checks_time=0.0, px4="2026-05",
                   zenoh=f"tcp/127.0.0.1:{port}", **kw)


class Flight:
    """The mock in-process, advanced one lockstep period at a time by the test."""

    def __init__(self, port: int):
        self.companion = Companion(port)
        self.server = MockServer(_options(port))
        self.amap = actuator_map_from_parameters(self.server.params)
        self.hover = self.amap.hover_fraction(self.server.vehicle.body.mass, self.server.vehicle.body.gravity)

    def send(self, messages) -> None:
        before = self.server.zenoh.counters["received"]
        for topic, fields in messages:
            self.companion.put(topic, **fields)
        bridge = self.server.zenoh
        for _ in range(500):
            bridge.arrivals.wait(0.01)
            self.server.poll_input()
            if bridge.counters["received"] - before >= len(messages):
                break
        self.companion_wait()

    def companion_wait(self) -> None:
        self.companion.inbox.wait(0.0)
        self.companion.collect()

    def run(self, seconds: float, thrust: float | None, torque=(0.0, 0.0, 0.0)) -> None:
        """Advance ``seconds`` with offboard thrust_and_torque setpoints each period (None: send nothing)."""
        for _ in range(int(round(seconds / PERIOD))):
            if thrust is not None:
                self.send(offboard_frame(thrust, torque))
            for _ in range(int(round(PERIOD / TICK))):
                self.server.tick()
            self.companion.inbox.wait(0.005)
            self.companion.collect()

    def command(self, command: int, *params: float):
        p = dict(zip(("param1", "param2", "param3", "param4", "param5", "param6", "param7"), params))
        self.send([("vehicle_command", dict(command=command, target_system=SYSID, target_component=1,
                                            source_system=SYSID, source_component=190, from_external=True, **p))])
        for _ in range(200):
            self.companion.inbox.wait(0.01)
            self.companion.collect()
            ack = self.companion.latest.pop("vehicle_command_ack", None)
            if ack is not None and ack.command == command:
                return ack
        raise AssertionError(f"no vehicle_command_ack for {command}")

    def close(self) -> None:
        self.server.close()
        self.companion.close()


def offboard_frame(thrust: float, torque) -> list:
    return [("offboard_control_mode", dict(thrust_and_torque=True)),
            ("vehicle_torque_setpoint", dict(xyz=tuple(torque))),
            ("vehicle_thrust_setpoint", dict(xyz=(0.0, 0.0, -thrust)))]


@pytest.fixture(scope="module")
def flight():
    f = Flight(free_port())
    figures = {}
    try:
        f.run(0.2, None)
        figures["sizes_disarmed"] = {t: sorted(s) for t, s in f.companion.sizes.items()}
        f.run(0.1, f.hover)
        figures["mode_ack"] = f.command(176, 1.0, 6.0, 0.0)        # DO_SET_MODE custom, main 6 = OFFBOARD
        figures["arm_ack"] = f.command(400, 1.0)
        f.run(0.05, 0.6)
        figures["control_mode"] = f.companion.latest["vehicle_control_mode"]
        figures["status_armed"] = f.companion.latest["vehicle_status"]
        f.run(1.0, 0.6)                                              # climb
        f.run(0.3, f.hover)                                          # motors settle on hover
        x = f.server.x
        figures["hover_start"] = (x[3], x[6])
        f.run(1.5, f.hover)
        figures["hover_end"] = f.server.x[3]
        u = 0.05
        f.run(0.3, f.hover, (u, 0.0, 0.0))
        p0, t0 = f.server.x[10], f.server.t
        f.run(0.1, f.hover, (u, 0.0, 0.0))
        p1, t1 = f.server.x[10], f.server.t
        figures["roll"] = (u, p0, p1, t1 - t0)
        f.run(0.1, f.hover)
        loss_start = f.server.t
        f.run(f.server.params["COM_OF_LOSS_T"] + 0.2, None)
        figures["status_lost"] = f.companion.latest["vehicle_status"]
        figures["loss_time"] = f.server.t - loss_start
        figures["sizes"] = {t: sorted(s) for t, s in f.companion.sizes.items()}
        yield f, figures
    finally:
        f.close()


def test_keys_and_payload_sizes(flight):
    f, fig = flight
    bridge = f.server.zenoh
    for topic in bridge.topics:
        assert topic in fig["sizes"], f"nothing on {topic}"
        kind = px4_msgs.BY_TOPIC[topic]
        assert min(fig["sizes"][topic]) >= kind.payload_size
        assert max(fig["sizes"][topic]) == max(kind.payload_size, zenoh_io.PAYLOAD_SIZES.get(topic, 0))
    if not TRAFFIC.is_file():
        pytest.skip(f"{TRAFFIC} absent: the real build's keys and sizes not compared")
    traffic = json.loads(TRAFFIC.read_text())
    real = {entry["topic"]: entry for entry in traffic.get("out", traffic.get("topics", []))} \
        if isinstance(traffic.get("out", traffic.get("topics")), list) else traffic.get("out", {})
    for topic in bridge.topics:
        if topic in real:
            entry = real[topic]
            assert entry.get("key", px4_msgs.BY_TOPIC[topic].key("out")) == px4_msgs.BY_TOPIC[topic].key("out")
            sizes = entry.get("sizes") or [entry.get("size")]
            assert set(fig["sizes"][topic]) <= set(sizes), topic


def test_arm_and_offboard_acks(flight):
    _, fig = flight
    assert fig["mode_ack"].result == 0
    assert fig["arm_ack"].result == 0
    status = fig["status_armed"]
    assert status.arming_state == 2 and status.nav_state == 14


def test_thrust_and_torque_control_mode(flight):
    _, fig = flight
    cm = fig["control_mode"]
    assert cm.flag_armed and cm.flag_control_offboard_enabled and cm.flag_control_allocation_enabled
    assert not cm.flag_control_rates_enabled and not cm.flag_control_attitude_enabled


def test_hover_thrust_holds_altitude(flight):
    """Zero torque and the hover collective: only drag acts, z(T) = z0 + vz0 (1 - exp(-k T / m)) m / k."""
    f, fig = flight
    z0, vz0 = fig["hover_start"]
    vehicle = f.server.vehicle
    k = vehicle.aero.linear_drag / vehicle.body.mass
    predicted = z0 + vz0 * ((1.0 - math.exp(-1.5 * k)) / k if k > 0.0 else 1.5)
    assert z0 < -0.5                                      # it climbed
    assert abs(fig["hover_end"] - predicted) < 0.02       # motors within exp(-6) of hover after 0.3 s


def test_roll_torque_gives_the_predicted_angular_acceleration(flight):
    """Normalised roll torque u: J_x dp/dt = G_xx u - k_w p (motor lag settled after 6 time constants)."""
    f, fig = flight
    u, p0, p1, dt = fig["roll"]
    vehicle = f.server.vehicle
    gain = f.amap.torque_gain[0, 0]
    predicted = (gain * u - vehicle.aero.angular_damping * 0.5 * (p0 + p1)) / vehicle.body.inertia[0]
    assert (p1 - p0) / dt == pytest.approx(predicted, rel=0.03)


def test_offboard_loss_returns(flight):
    """PX4 2026-05 without RC: offboard loss (COM_OF_LOSS_T on receipt time) -> failsafe, Return."""
    _, fig = flight
    status = fig["status_lost"]
    assert status.failsafe and status.nav_state == 5


def test_lockstep_advances_on_each_thrust_setpoint():
    """--lockstep over Zenoh: one period per vehicle_thrust_setpoint answering the frame (odometry) just sent."""
    port = free_port()
    companion = Companion(port)
    server = MockServer(_options(port, lockstep=True, lockstep_period=PERIOD, lockstep_grace=2.0, duration=0.3))
    thread = threading.Thread(target=server.run, daemon=True)
    answered = 0
    try:
        thread.start()
        companion.put("offboard_control_mode", thrust_and_torque=True)
        while thread.is_alive() and answered < 40:
            companion.inbox.wait(0.5)
            frames = [m for t, m in companion.collect() if t == "vehicle_odometry"]
            for _ in frames:
                for topic, fields in offboard_frame(0.0, (0.0, 0.0, 0.0)):
                    companion.put(topic, **fields)
                answered += 1
        thread.join(10.0)
    finally:
        server.running = False
        thread.join(5.0)
        server.close()
        companion.close()
    periods = int(round(0.3 / PERIOD))
    assert server.t == pytest.approx(0.3)
    assert server.graces == 0
    assert np.isclose(server.zenoh.setpoints_received, periods, atol=1)
