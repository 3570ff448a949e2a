"""PX4's uORB samples -> the MAVLink messages the flight loop reads (companion.zenoh.link.Px4Translation)."""

from __future__ import annotations

import math

import pytest

from companion.mavlink.px4 import Mode, mavlink2, mode_name
from companion.mavlink.system import AutopilotStatus, Telemetry, is_autopilot_heartbeat
from companion.zenoh import px4_msgs as msgs
from companion.zenoh.link import NAV_STATE_MODES, Px4Translation, control_mode_bits


def sample(kind, **fields):
    """A sample as PX4 would publish it: encoded, then decoded as the link decodes it."""
    return kind.decode(kind.encode(**fields))


def status(nav_state, armed=True, system=3, ready=True, failsafe=False):
    return sample(msgs.VEHICLE_STATUS, timestamp=1, nav_state=nav_state, system_id=system, component_id=1,
                  pre_flight_checks_pass=ready, failsafe=failsafe,
                  system_type=mavlink2.MAV_TYPE_QUADROTOR,
                  arming_state=msgs.VehicleStatus.ARMING_STATE_ARMED if armed else
                  msgs.VehicleStatus.ARMING_STATE_DISARMED)


def packed(msg, translation):
    enc = mavlink2.MAVLink(None, translation.system, translation.component)
    msg.pack(enc)
    return msg


def test_every_navigation_state_has_a_mode():
    names = [n for n in vars(msgs.VehicleStatus) if n.startswith("NAVIGATION_STATE_")]
    assert names
    for name in names:
        assert getattr(msgs.VehicleStatus, name) in NAV_STATE_MODES, name


@pytest.mark.parametrize("nav_state, mode", [(14, Mode.OFFBOARD), (4, Mode.HOLD), (18, Mode.LAND), (5, Mode.RTL),
                                             (2, Mode.POSCTL), (17, Mode.TAKEOFF)])
def test_vehicle_status_is_a_px4_heartbeat(nav_state, mode):
    tr = Px4Translation()
    (hb,) = tr.feed("vehicle_status", status(nav_state))
    packed(hb, tr)
    assert is_autopilot_heartbeat(hb)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (3, 1)
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    main, sub, _ = mode_name(hb.base_mode, hb.custom_mode)
    assert mode.matches(main, sub)
    st = AutopilotStatus()
    st.on_heartbeat(hb, 0.0)
    assert st.armed and st.is_mode(mode) and st.autopilot == mavlink2.MAV_AUTOPILOT_PX4


def test_disarmed_status_clears_the_armed_flag():
    tr = Px4Translation()
    (hb,) = tr.feed("vehicle_status", status(4, armed=False))
    assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.mark.parametrize("armed, ready, failsafe, system_status", [
    (False, True, False, mavlink2.MAV_STATE_STANDBY), (False, False, False, mavlink2.MAV_STATE_UNINIT),
    (True, True, False, mavlink2.MAV_STATE_ACTIVE), (True, True, True, mavlink2.MAV_STATE_CRITICAL)])
def test_system_status_says_whether_px4_would_arm(armed, ready, failsafe, system_status):
    (hb,) = Px4Translation().feed("vehicle_status", status(4, armed=armed, ready=ready, failsafe=failsafe))
    assert hb.system_status == system_status


def odometry(t_us, position=(1.0, 2.0, -3.0), velocity=(0.5, -1.0, 0.2), q=(1.0, 0.0, 0.0, 0.0),
             rates=(0.1, 0.2, 0.3)):
    return sample(msgs.VEHICLE_ODOMETRY, timestamp=t_us, timestamp_sample=t_us, pose_frame=1, position=position,
                  q=q, velocity_frame=msgs.VehicleOdometry.VELOCITY_FRAME_NED, velocity=velocity,
                  angular_velocity=rates)


def test_odometry_alone_clocks_the_state():
    tr = Px4Translation()
    (odo,) = tr.feed("vehicle_odometry", odometry(1_000_000))
    assert odo.get_type() == "ODOMETRY" and odo.time_usec == 1_000_000
    assert (odo.x, odo.y, odo.z) == pytest.approx((1.0, 2.0, -3.0))
    assert (odo.rollspeed, odo.pitchspeed, odo.yawspeed) == pytest.approx((0.1, 0.2, 0.3))


def test_body_rates_clock_the_state_with_the_newest_attitude_and_an_extrapolated_position():
    tr = Px4Translation()
    tr.feed("vehicle_odometry", odometry(1_000_000))
    half = math.sqrt(0.5)
    assert len(tr.feed("vehicle_attitude", sample(msgs.VEHICLE_ATTITUDE, timestamp=1_002_000,
                                                  timestamp_sample=1_002_000, q=(half, 0.0, 0.0, half)))) == 1
    out = tr.feed("vehicle_angular_velocity", sample(msgs.VEHICLE_ANGULAR_VELOCITY, timestamp=1_004_000,
                                                     timestamp_sample=1_004_000, xyz=(0.0, 0.0, 1.5)))
    assert len(out) == 1
    odo = out[0]
    assert odo.time_usec == 1_004_000
    assert odo.q == pytest.approx([half, 0.0, 0.0, half], abs=1e-6)
    assert odo.yawspeed == pytest.approx(1.5)
    # 4 ms after the position sample, at (0.5, -1.0, 0.2) m/s
    assert (odo.x, odo.y, odo.z) == pytest.approx((1.002, 1.996, -2.9992), abs=1e-5)
    # once the rates clock the state, neither attitude nor odometry makes another one
    assert tr.feed("vehicle_attitude", sample(msgs.VEHICLE_ATTITUDE, timestamp=1_005_000,
                                              timestamp_sample=1_005_000, q=(1.0, 0.0, 0.0, 0.0))) == []
    assert tr.feed("vehicle_odometry", odometry(1_006_000)) == []


def test_the_translated_odometry_is_a_state_for_the_telemetry():
    tr = Px4Translation()
    tr.feed("vehicle_status", status(4))
    (odo,) = tr.feed("vehicle_odometry", odometry(2_000_000))
    packed(odo, tr)
    telemetry = Telemetry()
    assert telemetry.update(odo)
    assert telemetry.time == pytest.approx(2.0)
    assert telemetry.state.velocity == pytest.approx([0.5, -1.0, 0.2], abs=1e-6)


def test_no_state_before_a_position():
    tr = Px4Translation()
    assert tr.feed("vehicle_attitude", sample(msgs.VEHICLE_ATTITUDE, timestamp=1, timestamp_sample=1,
                                              q=(1.0, 0.0, 0.0, 0.0))) == []
    assert tr.feed("vehicle_angular_velocity", sample(msgs.VEHICLE_ANGULAR_VELOCITY, timestamp=2,
                                                      timestamp_sample=2)) == []


@pytest.mark.parametrize("landed, maybe, state", [(True, False, mavlink2.MAV_LANDED_STATE_ON_GROUND),
                                                  (False, True, mavlink2.MAV_LANDED_STATE_ON_GROUND),
                                                  (False, False, mavlink2.MAV_LANDED_STATE_IN_AIR)])
def test_land_detector_is_the_landed_state(landed, maybe, state):
    (ext,) = Px4Translation().feed("vehicle_land_detected", sample(
        msgs.VEHICLE_LAND_DETECTED, timestamp=1, landed=landed, maybe_landed=maybe))
    assert ext.get_type() == "EXTENDED_SYS_STATE" and ext.landed_state == state


def test_command_ack_keeps_command_result_and_target():
    (ack,) = Px4Translation().feed("vehicle_command_ack", sample(
        msgs.VEHICLE_COMMAND_ACK, timestamp=1, command=400, result=msgs.VehicleCommandAck.VEHICLE_CMD_RESULT_DENIED,
        target_system=7, target_component=191))
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (
        400, mavlink2.MAV_RESULT_DENIED, 7, 191)


def test_origin_once_per_change():
    tr = Px4Translation()
    lp = sample(msgs.VEHICLE_LOCAL_POSITION, timestamp=1, xy_global=True, ref_lat=47.397742, ref_lon=8.545594,
                ref_alt=488.0, ref_timestamp=5)
    (origin,) = tr.feed("vehicle_local_position", lp)
    assert (origin.latitude, origin.longitude, origin.altitude) == (473977420, 85455940, 488000)
    assert tr.feed("vehicle_local_position", lp) == []
    no_ref = sample(msgs.VEHICLE_LOCAL_POSITION, timestamp=2, xy_global=False)
    assert Px4Translation().feed("vehicle_local_position", no_ref) == []


def test_control_mode_logged_on_change():
    tr = Px4Translation()
    cm = sample(msgs.VEHICLE_CONTROL_MODE, timestamp=3000, flag_armed=True, flag_control_offboard_enabled=True,
                flag_control_allocation_enabled=True)
    (named,) = tr.feed("vehicle_control_mode", cm)
    assert named.value == control_mode_bits(cm) == 0b1000011
    assert tr.feed("vehicle_control_mode", cm) == []


def test_failsafe_flags_become_one_statustext_per_change():
    from companion.mavlink.router import StatusTextAssembler
    tr = Px4Translation()
    flags = sample(msgs.FAILSAFE_FLAGS, timestamp=1, offboard_control_signal_lost=True, battery_warning=2,
                   gcs_connection_lost=True, mode_req_offboard_signal=1)
    texts = tr.feed("failsafe_flags", flags)
    assembler = StatusTextAssembler()
    whole = [t for t in (assembler.add(packed(m, tr)) for m in texts) if t is not None]
    assert whole == ["failsafe flags: offboard_control_signal_lost, gcs_connection_lost, battery_warning"]
    assert texts[0].severity == mavlink2.MAV_SEVERITY_WARNING
    assert tr.feed("failsafe_flags", flags) == []
    (clear,) = tr.feed("failsafe_flags", sample(msgs.FAILSAFE_FLAGS, timestamp=2))
    assert packed(clear, tr).text == "failsafe flags: none"
