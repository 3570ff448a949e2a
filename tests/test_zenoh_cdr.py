"""CDR codec of the px4_msgs types on PX4's Zenoh bridge: layouts, errors, PX4's definitions and recorded payloads."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import pytest

from companion.zenoh import msg_check, px4_msgs
from companion.zenoh.cdr import ENCAPSULATION, CdrError, CdrLayout
from companion.zenoh.px4_msgs import VehicleCommand, VehicleOdometry, VehicleStatus

REFERENCE = msg_check.DEFAULT_REFERENCE
DATA = Path(__file__).parent / "data"
RECORDINGS = [p for p in (DATA / "px4_zenoh_cdr" / "payloads.json",) if p.is_file()]
INBOUND = (px4_msgs.VEHICLE_COMMAND, px4_msgs.OFFBOARD_CONTROL_MODE, px4_msgs.VEHICLE_THRUST_SETPOINT,
           px4_msgs.VEHICLE_TORQUE_SETPOINT, px4_msgs.VEHICLE_RATES_SETPOINT, px4_msgs.TRAJECTORY_SETPOINT,
           px4_msgs.ACTUATOR_MOTORS)
needs_reference = pytest.mark.skipif(not (REFERENCE / "type_hashes.txt").is_file(),
                                     reason=f"no PX4 2026-05 reference files at {REFERENCE}")


def _sample(type_name: str, i: int):
    if type_name == "bool":
        return i % 2 == 1
    if type_name.startswith("float"):
        return i + 0.5
    return i % 100 if type_name in ("int8", "uint8", "char", "byte") else i * 1000 + 7


def sample_values(msg) -> dict:
    """A distinct value per field that survives its type exactly (floats k + 0.5, ints within range)."""
    values, k = {}, 1
    for f in msg.fields:
        if f.count:
            values[f.name] = tuple(_sample(f.type, k + j) for j in range(f.count))
            k += f.count
        else:
            values[f.name] = _sample(f.type, k)
            k += 1
    return values


# -- layouts --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("msg", px4_msgs.ALL, ids=lambda m: m.name)
def test_round_trip(msg):
    values = sample_values(msg)
    payload = msg.encode(**values)
    assert payload[:4] == ENCAPSULATION
    assert len(payload) == msg.payload_size == msg.size + 4
    assert msg.decode(payload)._asdict() == values


@pytest.mark.parametrize("msg", px4_msgs.ALL, ids=lambda m: m.name)
def test_missing_fields_are_zero(msg):
    decoded = msg.decode(msg.encode())
    for f in msg.fields:
        value = getattr(decoded, f.name)
        assert value == ((0,) * f.count if f.count else 0), f.name


def test_alignment_counts_from_after_the_header():
    layout = CdrLayout("Mixed", [("a", "uint8"), ("b", "float64"), ("c", "uint16"), ("d", "uint32"), ("e", "int8"),
                                 ("f", "int16", 3)])
    assert layout.offsets == {"a": 0, "b": 8, "c": 16, "d": 20, "e": 24, "f": 26}
    assert layout.size == 32
    payload = layout.encode(a=1, b=2.5, c=3, d=4, e=-5, f=(6, -7, 8))
    body = payload[4:]
    assert body[0] == 1 and body[1:8] == bytes(7)
    assert struct.unpack_from("<d", body, 8) == (2.5,)
    assert struct.unpack_from("<HxxIb", body, 16) == (3, 4, -5)
    assert struct.unpack_from("<3h", body, 26) == (6, -7, 8)


def test_vehicle_odometry_layout():
    o = px4_msgs.VEHICLE_ODOMETRY.layout.offsets
    assert (o["pose_frame"], o["position"], o["q"], o["velocity_frame"], o["velocity"]) == (16, 20, 32, 48, 52)
    assert (o["velocity_variance"], o["reset_counter"], o["quality"]) == (100, 112, 113)
    assert px4_msgs.VEHICLE_ODOMETRY.size == 114


def test_vehicle_command_layout():
    o = px4_msgs.VEHICLE_COMMAND.layout.offsets
    assert (o["param4"], o["param5"], o["param6"], o["param7"], o["command"]) == (20, 24, 32, 40, 44)
    assert (o["source_system"], o["source_component"], o["confirmation"], o["from_external"]) == (50, 52, 54, 55)
    payload = px4_msgs.VEHICLE_COMMAND.encode(command=VehicleCommand.VEHICLE_CMD_COMPONENT_ARM_DISARM, param1=1.0,
                                              target_system=1, target_component=1, from_external=True)
    assert len(payload) == 60
    assert struct.unpack_from("<I", payload, 4 + 44) == (400,)
    assert payload[-1] == 1


@pytest.mark.parametrize("msg, size", [
    (px4_msgs.VEHICLE_ODOMETRY, 114), (px4_msgs.VEHICLE_ATTITUDE, 49), (px4_msgs.SENSOR_COMBINED, 48),
    (px4_msgs.VEHICLE_STATUS, 83), (px4_msgs.VEHICLE_COMMAND, 56), (px4_msgs.VEHICLE_COMMAND_ACK, 25),
    (px4_msgs.OFFBOARD_CONTROL_MODE, 15), (px4_msgs.VEHICLE_THRUST_SETPOINT, 28),
    (px4_msgs.VEHICLE_TORQUE_SETPOINT, 28), (px4_msgs.VEHICLE_LOCAL_POSITION, 216),
    (px4_msgs.TRAJECTORY_SETPOINT, 64), (px4_msgs.ACTUATOR_MOTORS, 68)], ids=lambda v: getattr(v, "name", str(v)))
def test_sizes(msg, size):
    assert msg.size == size


@pytest.mark.parametrize("msg", INBOUND, ids=lambda m: m.name)
def test_inbound_payloads_fit_px4s_limit(msg):
    """PX4 drops an inbound payload longer than its uORB struct + 4 bytes."""
    assert msg.payload_size <= msg_check.uorb_struct_size(msg.fields) + 4


def test_uorb_struct_size():
    assert msg_check.uorb_struct_size(px4_msgs.VEHICLE_ODOMETRY.fields) == 112     # 108 bytes of fields + 4 padding
    assert msg_check.uorb_struct_size(px4_msgs.VEHICLE_CONTROL_MODE.fields) == 24  # 8 + 15 one-byte fields


def test_keys():
    cmd = px4_msgs.VEHICLE_COMMAND
    assert cmd.key("in") == ("0/fmu/in/vehicle_command/px4_msgs::msg::dds_::VehicleCommand_/RIHS01_"
                             "1f0ab537807e2e20e04826633ea2c52e5431bea8eb0187152ff23bd07f1dd30b")
    assert px4_msgs.VEHICLE_ODOMETRY.key("out", domain=3).startswith(
        "3/fmu/out/vehicle_odometry/px4_msgs::msg::dds_::VehicleOdometry_/RIHS01_4295b96a")
    assert px4_msgs.VEHICLE_ODOMETRY.key("in", topic="vehicle_visual_odometry").startswith(
        "0/fmu/in/vehicle_visual_odometry/px4_msgs::msg::dds_::VehicleOdometry_/")
    with pytest.raises(ValueError, match="direction"):
        cmd.key("up")
    with pytest.raises(ValueError, match="domain"):
        cmd.key("in", domain=-1)
    assert px4_msgs.BY_TOPIC["vehicle_status"] is px4_msgs.VEHICLE_STATUS
    assert len(px4_msgs.BY_TOPIC) == len(px4_msgs.ALL)


# -- errors ---------------------------------------------------------------------------------------------------
def one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text and text
    return text


def test_short_payload():
    odom = px4_msgs.VEHICLE_ODOMETRY
    payload = odom.encode()
    for cut in (0, 1, 3, 4, len(payload) - 1):
        with pytest.raises(CdrError, match="needs 118") as exc:
            odom.decode(payload[:cut])
        one_line(exc)


def test_wrong_encapsulation_header():
    payload = px4_msgs.VEHICLE_ATTITUDE.encode()
    with pytest.raises(CdrError, match="encapsulation header 00000000") as exc:
        px4_msgs.VEHICLE_ATTITUDE.decode(b"\x00\x00" + payload[2:])   # CDR big-endian
    one_line(exc)


def test_trailing_bytes_are_ignored():
    values = sample_values(px4_msgs.VEHICLE_ODOMETRY)
    payload = px4_msgs.VEHICLE_ODOMETRY.encode(**values)
    assert px4_msgs.VEHICLE_ODOMETRY.decode(payload + b"\xff" * 22)._asdict() == values
    assert px4_msgs.VEHICLE_ODOMETRY.decode(memoryview(bytearray(payload)))._asdict() == values


@pytest.mark.parametrize("fields, match", [
    ({"q": (1.0, 0.0, 0.0)}, "q has 3 items, needs 4"),
    ({"position": (1.0, 2.0, 3.0, 4.0), "q": (1.0,)}, "position has 4 items, needs 3; q has 1 items, needs 4"),
    ({"position": 1.0}, "VehicleOdometry: "),
    ({"pose_frame": 300}, "VehicleOdometry: "),
    ({"pose_frame": 1.5}, "VehicleOdometry: "),
    ({"timestamp": -1}, "VehicleOdometry: "),
    ({"velocity": ("a", 0, 0)}, "VehicleOdometry: "),
    ({"speed": 1.0}, "no field speed"),
])
def test_bad_values(fields, match):
    with pytest.raises(CdrError, match=match) as exc:
        px4_msgs.VEHICLE_ODOMETRY.encode(**fields)
    one_line(exc)


def test_layout_refuses_nested_and_bad_fields():
    with pytest.raises(CdrError, match="not a CDR primitive"):
        CdrLayout("Triplet", [("timestamp", "uint64"), ("current", "PositionSetpoint")])
    with pytest.raises(CdrError, match="not usable"):
        CdrLayout("Bad", [("_private", "uint8")])
    with pytest.raises(CdrError, match="not a count"):
        CdrLayout("Bad", [("x", "uint8", -1)])


# -- PX4's definitions ----------------------------------------------------------------------------------------
def test_parse_msg():
    text = ("# header comment\n\nuint32 MESSAGE_VERSION = 2\nuint64 timestamp # [us]\n"
            "uint16 DO_THING=203 # no spaces\nuint16 OTHER = 3# tight comment\nfloat32[4] q\n"
            "bool ok\t\t# tab\nPositionSetpoint current\n# TOPICS a b\n")
    parsed = msg_check.parse_msg(text)
    assert parsed.fields == (("timestamp", "uint64", 0), ("q", "float32", 4), ("ok", "bool", 0),
                             ("current", "PositionSetpoint", 0))
    assert parsed.constants == {"MESSAGE_VERSION": 2, "DO_THING": 203, "OTHER": 3}
    with pytest.raises(ValueError, match="line 1"):
        msg_check.parse_msg("float32[3 broken")


@needs_reference
@pytest.mark.parametrize("msg", px4_msgs.ALL, ids=lambda m: m.name)
def test_fields_match_px4_msg(msg):
    parsed = msg_check.parse_msg(msg_check.find_msg(REFERENCE, msg.name).read_text())
    assert parsed.fields == msg.fields
    for name, value in px4_msgs.constants_of(msg.name).items():
        assert parsed.constants[name] == value, name


@needs_reference
def test_type_hashes_match_px4():
    hashes = msg_check.load_type_hashes(REFERENCE / "type_hashes.txt")
    assert {m.name: m.type_hash for m in px4_msgs.ALL} == {m.name: hashes[m.name] for m in px4_msgs.ALL}


@needs_reference
def test_topics_are_on_px4s_bridge():
    """Every type but VehicleAngularVelocity (commented out in this build's list) is on the bridge."""
    text = (REFERENCE / "zenoh_dds_topics.yaml").read_text()
    active = {line.split("/fmu/")[1].split("/", 1)[1].strip() for line in text.splitlines()
              if line.strip().startswith("- topic: /fmu/")}
    bridged = {m.topic for m in px4_msgs.ALL} - {"vehicle_angular_velocity"}
    assert bridged <= active
    assert "vehicle_angular_velocity" not in active


@needs_reference
def test_msg_check_reports_nothing():
    assert msg_check.mismatches(REFERENCE) == []


# -- payloads recorded from PX4 2026-05 ----------------------------------------------------------------------
def recorded():
    for path in RECORDINGS:
        for topic, rec in json.loads(path.read_text())["topics"].items():
            if topic in px4_msgs.BY_TOPIC:
                yield pytest.param(topic, rec, id=f"{path.parent.name}-{topic}")


RECORDED = list(recorded())


@pytest.mark.skipif(not RECORDED, reason="no recorded PX4 Zenoh payloads in tests/data/px4_zenoh_cdr")
@pytest.mark.parametrize("topic, rec", RECORDED)
def test_recorded_payloads_decode(topic, rec):
    msg = px4_msgs.BY_TOPIC[topic]
    assert rec["key"] == msg.key("out")
    payloads = [bytes.fromhex(h) for h in rec["payloads"]]
    decoded = [msg.decode(p) for p in payloads]
    for p in payloads:   # PX4 sends its uORB struct size + header + 24 bytes of margin
        assert len(p) == msg_check.uorb_struct_size(msg.fields) + 4 + 24
    stamps = [d.timestamp for d in decoded]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert 0 < stamps[0] < 600e6
    CHECKS.get(topic, lambda ds: None)(decoded)


def unit_quaternion(q):
    assert abs(math.sqrt(sum(c * c for c in q)) - 1.0) < 1e-5


def check_odometry(ds):
    for d in ds:
        unit_quaternion(d.q)
        assert d.pose_frame == VehicleOdometry.POSE_FRAME_NED
        assert d.velocity_frame in (VehicleOdometry.VELOCITY_FRAME_NED, VehicleOdometry.VELOCITY_FRAME_BODY_FRD)
        assert math.hypot(*d.velocity) < 0.2 and math.hypot(*d.angular_velocity) < 0.1   # at rest
        assert all(v >= 0 for v in d.position_variance + d.orientation_variance + d.velocity_variance)
        assert d.timestamp_sample <= d.timestamp


def check_attitude(ds):
    for d in ds:
        unit_quaternion(d.q)
        # level at rest: tilt = 2 asin(|(x, y)|) below 5 degrees
        assert 2 * math.asin(math.hypot(d.q[1], d.q[2])) < math.radians(5)


def check_sensor_combined(ds):
    for d in ds:
        ax, ay, az = d.accelerometer_m_s2
        assert abs(az + 9.81) < 0.5 and math.hypot(ax, ay) < 0.5       # specific force of gravity, FRD
        assert math.hypot(*d.gyro_rad) < 0.05
        assert 0 < d.gyro_integral_dt < 20_000 and 0 < d.accelerometer_integral_dt < 20_000


def check_local_position(ds):
    for d in ds:
        assert d.xy_valid and d.z_valid and d.v_xy_valid and d.v_z_valid
        assert math.hypot(d.vx, d.vy, d.vz) < 0.2 and abs(d.z) < 1.0
        assert -math.pi <= d.heading <= math.pi
        assert -90 <= d.ref_lat <= 90 and -180 <= d.ref_lon <= 180


def check_status(ds):
    for d in ds:
        assert d.arming_state == VehicleStatus.ARMING_STATE_DISARMED
        assert d.valid_nav_states_mask & (1 << d.nav_state) and d.can_set_nav_states_mask & (1 << d.nav_state)
        assert d.system_id == 9 and d.component_id == 1   # instance 8 -> system id 9
        assert d.armed_time == 0


def check_land_detected(ds):
    for d in ds:
        assert d.landed and not d.freefall


def check_control_mode(ds):
    for d in ds:
        assert not d.flag_armed and not d.flag_control_offboard_enabled
        assert d.flag_control_attitude_enabled and d.flag_control_rates_enabled and d.flag_control_allocation_enabled


def check_failsafe_flags(ds):
    offboard = 1 << VehicleStatus.NAVIGATION_STATE_OFFBOARD
    for d in ds:
        assert d.mode_req_offboard_signal == offboard and d.mode_req_attitude & offboard   # nav-state bitmasks
        assert d.offboard_control_signal_lost                                               # nobody streams
    assert not ds[-1].attitude_invalid and not ds[-1].angular_velocity_invalid             # once the EKF runs


CHECKS = {"vehicle_odometry": check_odometry, "vehicle_attitude": check_attitude,
          "sensor_combined": check_sensor_combined, "vehicle_local_position": check_local_position,
          "vehicle_status": check_status, "vehicle_land_detected": check_land_detected,
          "vehicle_control_mode": check_control_mode, "failsafe_flags": check_failsafe_flags}
