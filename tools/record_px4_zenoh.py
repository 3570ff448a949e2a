"""Record PX4's Zenoh traffic (2026-05 build) into tests/data/px4_zenoh_2026-05/traffic.json.

    python -m tools.record_px4_zenoh --seconds 10

Boots PX4 with its Zenoh bridge (``tools.px4_sitl.start_px4_zenoh``: vehicle_angular_velocity and
actuator_motors beside the default publications), listens as the router, and records for every key:
samples, payload sizes, arrival rate [Hz], PX4's attachment and the hex of the first payloads. Then an
exchange on the ground: setpoints streamed at 50 Hz (offboard_control_mode thrust_and_torque, zero torque,
thrust z = -0.3, too little to lift the 1 kg SIH quad), ARM, DO_SET_MODE OFFBOARD, vehicle_control_mode and
vehicle_status while in OFFBOARD, then DISARM: each command's payload and the acks that answer it.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

from companion.zenoh import px4_msgs as m
from companion.zenoh.session import Bus, ZenohError
from tools.px4_sitl import ZENOH_BUILD, build_missing, start_px4_zenoh

OUT = Path(__file__).resolve().parent.parent / "tests" / "data" / "px4_zenoh_2026-05" / "traffic.json"
VEHICLE_CMD_COMPONENT_ARM_DISARM = 400
VEHICLE_CMD_DO_SET_MODE = 176
PX4_CUSTOM_MAIN_MODE_OFFBOARD = 6
FORCE_DISARM = 21196.0
SETPOINT_HZ = 50.0
THRUST_Z = -0.3


class KeyLog:
    """Samples of one key: count, sizes, arrival times [monotonic s], the first ``keep`` payloads."""

    def __init__(self, keep: int):
        self.keep, self.count, self.sizes, self.first, self.last = keep, 0, set(), None, None
        self.payloads: list[bytes] = []
        self.attachment: bytes | None = None

    def add(self, payload: bytes, attachment: bytes | None, now: float) -> None:
        self.count += 1
        self.sizes.add(len(payload))
        self.first = now if self.first is None else self.first
        self.last = now
        if len(self.payloads) < self.keep:
            self.payloads.append(payload)
            if self.attachment is None:
                self.attachment = attachment

    def summary(self) -> dict:
        span = (self.last - self.first) if self.count > 1 else 0.0
        return {"samples": self.count, "payload_sizes": sorted(self.sizes),
                "rate_hz": round((self.count - 1) / span, 1) if span > 0 else None,
                "attachment_hex": self.attachment.hex() if self.attachment else None,
                "payloads_hex": [p.hex() for p in self.payloads]}


class Recorder:
    """Every sample on the bus, by key; ``mark`` starts a fresh window (the exchange's)."""

    def __init__(self, keep: int):
        self.keep = keep
        self.lock = threading.Lock()
        self.keys: dict[str, KeyLog] = {}
        self.events: list[tuple[float, str, bytes]] = []   # samples of the keys in ``watch``, with arrival
        self.watch: set[str] = set()

    def on_sample(self, sample) -> None:
        now = time.monotonic()
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self.lock:
            log = self.keys.get(key)
            if log is None:
                log = self.keys[key] = KeyLog(self.keep)
            log.add(payload, attachment, now)
            if key in self.watch:
                self.events.append((now, key, payload))

    def mark(self) -> dict[str, KeyLog]:
        with self.lock:
            keys, self.keys = self.keys, {}
        return keys


def command(px4, cmd: int, param1: float = 0.0, param2: float = 0.0) -> bytes:
    return m.VEHICLE_COMMAND.encode(command=cmd, param1=param1, param2=param2, target_system=px4.sysid,
                                    target_component=1, source_system=255, source_component=190,
                                    from_external=True)


def exchange(px4, bus: Bus, rec: Recorder) -> dict:
    """Setpoints at 50 Hz, ARM, OFFBOARD, DISARM on the ground; what was sent and what PX4 answered."""
    ack_key, mode_key = m.VEHICLE_COMMAND_ACK.key("out"), m.VEHICLE_CONTROL_MODE.key("out")
    status_key = m.VEHICLE_STATUS.key("out")
    rec.watch = {ack_key, mode_key, status_key}
    send_cmd = bus.publisher(m.VEHICLE_COMMAND.key("in"))
    send_ocm = bus.publisher(m.OFFBOARD_CONTROL_MODE.key("in"))
    send_thrust = bus.publisher(m.VEHICLE_THRUST_SETPOINT.key("in"))
    send_torque = bus.publisher(m.VEHICLE_TORQUE_SETPOINT.key("in"))
    ocm = m.OFFBOARD_CONTROL_MODE.encode(thrust_and_torque=True)
    thrust = m.VEHICLE_THRUST_SETPOINT.encode(xyz=(0.0, 0.0, THRUST_Z))
    torque = m.VEHICLE_TORQUE_SETPOINT.encode(xyz=(0.0, 0.0, 0.0))
    stop = threading.Event()

    def stream():
        period, t = 1.0 / SETPOINT_HZ, time.monotonic()
        while not stop.is_set():
            send_ocm(ocm)
            send_thrust(thrust)
            send_torque(torque)
            t += period
            stop.wait(max(0.0, t - time.monotonic()))

    t0 = time.monotonic()
    sent: list[dict] = []

    def do(name: str, payload: bytes, settle: float, want=None, patience: float = 5.0) -> bool:
        """Send every 0.5 s until an ack of the command arrives (``want``: the result to wait for), ``patience``
        [s] at most; True if it did."""
        cmd = m.VEHICLE_COMMAND.decode(payload).command
        deadline = time.monotonic() + patience
        while True:
            start = len(rec.events)
            sent.append({"name": name, "t": round(time.monotonic() - t0, 3), "payload_hex": payload.hex()})
            send_cmd(payload)
            time.sleep(0.5)
            acks = [m.VEHICLE_COMMAND_ACK.decode(p) for _, k, p in rec.events[start:] if k == ack_key]
            acks = [a for a in acks if a.command == cmd]
            done = bool(acks) and (want is None or any(a.result == want for a in acks))
            if done or time.monotonic() > deadline:
                break
        time.sleep(settle)
        return done

    thread = threading.Thread(target=stream, name="setpoints", daemon=True)
    thread.start()
    try:
        time.sleep(1.0)
        do("arm", command(px4, VEHICLE_CMD_COMPONENT_ARM_DISARM, 1.0), 0.2, want=0)
        do("offboard", command(px4, VEHICLE_CMD_DO_SET_MODE, 1.0, PX4_CUSTOM_MAIN_MODE_OFFBOARD), 1.5)
        stop.set()                                       # no thrust: the land detector lets PX4 disarm
        if not do("disarm", command(px4, VEHICLE_CMD_COMPONENT_ARM_DISARM, 0.0), 0.0, want=0, patience=0.4):
            do("force_disarm", command(px4, VEHICLE_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM), 0.5, want=0)
    finally:
        stop.set()
        thread.join(1.0)
    names = {ack_key: "vehicle_command_ack", mode_key: "vehicle_control_mode", status_key: "vehicle_status"}
    types = {ack_key: m.VEHICLE_COMMAND_ACK, mode_key: m.VEHICLE_CONTROL_MODE, status_key: m.VEHICLE_STATUS}
    received, last = [], {}
    for t, key, payload in rec.events:
        if t < t0:
            continue
        decoded = types[key].decode(payload)
        if key != ack_key and last.get(key) == decoded[1:]:
            continue                                     # the same state again: keep changes only
        last[key] = decoded[1:]
        fields = {f: v for f, v in decoded._asdict().items() if key != status_key or f in (
            "timestamp", "arming_state", "nav_state", "failsafe")}
        received.append({"t": round(t - t0, 3), "topic": names[key], "payload_hex": payload.hex(), "decoded": fields})
    return {"setpoints": {"rate_hz": SETPOINT_HZ, "offboard_control_mode_hex": ocm.hex(),
                          "vehicle_thrust_setpoint_hex": thrust.hex(), "vehicle_torque_setpoint_hex": torque.hex(),
                          "thrust_z": THRUST_Z},
            "sent": sent, "received": received}


def record(seconds: float, keep: int, instance: int, out: Path) -> dict:
    px4 = start_px4_zenoh(instance)
    bus = None
    try:
        bus = Bus("router", f"tcp/127.0.0.1:{px4.zenoh_port}")
        rec = Recorder(keep)
        t_open = time.monotonic()
        bus.subscribe_samples("**", rec.on_sample)
        while not rec.keys and time.monotonic() - t_open < 20.0:
            time.sleep(0.01)
        if not rec.keys:
            raise RuntimeError(f"PX4 published nothing on tcp/127.0.0.1:{px4.zenoh_port} within 20 s")
        first_after = time.monotonic() - t_open
        time.sleep(1.0)                                  # PX4's slow topics settle in
        rec.mark()
        time.sleep(seconds)
        keys = rec.mark()
        peers = bus.connected_peers()
        swap = exchange(px4, bus, rec)
        data = {"build": ZENOH_BUILD, "instance": px4.instance, "locator": f"tcp/127.0.0.1:{px4.zenoh_port}",
                "seconds_at_rest": seconds, "first_sample_after_router_open_s": round(first_after, 3),
                "peers": [kind for kind, _ in peers],
                "keys": {key: log.summary() for key, log in sorted(keys.items())}, "exchange": swap}
    finally:
        if bus is not None:
            bus.close()
        px4.stop()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=1) + "\n")
    return data


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.record_px4_zenoh", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="recording at rest [s] (default 10)")
    ap.add_argument("--keep", type=int, default=2, help="payloads kept per key, as hex (default 2)")
    ap.add_argument("--instance", type=int, default=6, help="PX4 instance (Zenoh port 7450+N; default 6)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    missing = build_missing(ZENOH_BUILD)
    if missing:
        print(missing, file=sys.stderr)
        return 2
    try:
        data = record(args.seconds, args.keep, args.instance, args.out)
    except (RuntimeError, ZenohError, OSError) as exc:
        print(f"record_px4_zenoh: {exc}", file=sys.stderr)
        return 1
    for key, log in data["keys"].items():
        print(f"{log['rate_hz'] or 0:7.1f} Hz {log['payload_sizes']} {key.split('/')[3]}")
    for item in data["exchange"]["received"]:
        print(f"{item['t']:6.2f} {item['topic']}: {item['decoded']}")
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
