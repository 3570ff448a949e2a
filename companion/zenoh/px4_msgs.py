"""The px4_msgs types the companion exchanges with PX4's Zenoh bridge (PX4 main 9c1b46fab3, 2026-05).

Field lists and type hashes are facts of PX4's ``msg/`` and generated code at that commit, written here
as data; ``companion.zenoh.msg_check`` holds them to a PX4 tree. Each ``MessageType`` encodes and decodes
its CDR payload (``companion.zenoh.cdr``) and names its Zenoh key, e.g.
``0/fmu/out/vehicle_odometry/px4_msgs::msg::dds_::VehicleOdometry_/RIHS01_<hash>``. Units and frames
are PX4's: SI, NED world, FRD body, quaternions w-x-y-z, normalised thrust and torque setpoints.
PX4 stamps inbound messages on receipt (``timestamp`` is overwritten) and drops an inbound payload
longer than its uORB struct plus 4 bytes.

The constant classes (``VehicleStatus.NAVIGATION_STATE_OFFBOARD``, ...) hold the .msg constants the
flight uses, under their .msg names.
"""

from __future__ import annotations

from companion.zenoh.cdr import CdrLayout, Field

DIRECTIONS = ("in", "out")
"""``out``: published by PX4; ``in``: subscribed by PX4."""


class MessageType:
    """One px4_msgs type on one PX4 topic: layout, RIHS01 type hash and Zenoh keys."""

    def __init__(self, name: str, topic: str, type_hash: str, fields):
        if len(type_hash) != 64 or any(c not in "0123456789abcdef" for c in type_hash):
            raise ValueError(f"{name}: type hash {type_hash!r} is not 64 lower-case hex digits")
        self.name = name
        self.topic = topic
        self.type_hash = type_hash
        self.layout = CdrLayout(name, fields)
        self.fields: tuple[Field, ...] = self.layout.fields
        self.size = self.layout.size
        """Field bytes after the 4-byte header (what PX4 reads; it may send more)."""
        self.payload_size = self.layout.payload_size
        """Header + fields: the exact length of an encoded payload."""
        self.tuple_type = self.layout.tuple_type
        self.decode = self.layout.decode
        """CDR payload (bytes after the fields ignored) -> NamedTuple; CdrError if short or not CDR_LE."""
        self.encode = self.layout.encode
        """Fields as keywords (missing = zero) -> CDR payload with header; CdrError on a bad value."""

    def key(self, direction: str, domain: int = 0, topic: str | None = None) -> str:
        """Zenoh key of this type on ``topic`` (default its own), ``direction`` 'in' or 'out', ROS domain."""
        if direction not in DIRECTIONS:
            raise ValueError(f"{self.name}: direction {direction!r}, expected 'in' or 'out'")
        if not isinstance(domain, int) or domain < 0:
            raise ValueError(f"{self.name}: domain {domain!r}, expected an integer >= 0")
        return (f"{domain}/fmu/{direction}/{topic or self.topic}/"
                f"px4_msgs::msg::dds_::{self.name}_/RIHS01_{self.type_hash}")

    def __repr__(self) -> str:
        return f"MessageType({self.name}, {self.topic!r}, {self.size} bytes)"


def _vec(name: str, n: int = 3, type_: str = "float32") -> tuple[str, str, int]:
    return (name, type_, n)


_TS = ("timestamp", "uint64")
_TS_SAMPLE = ("timestamp_sample", "uint64")

# -- message types ------------------------------------------------------------------------------------------
VEHICLE_ODOMETRY = MessageType(
    "VehicleOdometry", "vehicle_odometry", "4295b96ad312084aa35c84bdcec65ba2f57eb4f6a293d57d52d95acbe99ff817", [
        _TS, _TS_SAMPLE, ("pose_frame", "uint8"), _vec("position"), _vec("q", 4), ("velocity_frame", "uint8"),
        _vec("velocity"), _vec("angular_velocity"), _vec("position_variance"), _vec("orientation_variance"),
        _vec("velocity_variance"), ("reset_counter", "uint8"), ("quality", "int8")])

VEHICLE_ATTITUDE = MessageType(
    "VehicleAttitude", "vehicle_attitude", "9af74ac6c01335f3a8612e3579d4eaa89a9d81550d933ed057f5d6252dc7e50c", [
        _TS, _TS_SAMPLE, _vec("q", 4), _vec("delta_q_reset", 4), ("quat_reset_counter", "uint8")])

SENSOR_COMBINED = MessageType(
    "SensorCombined", "sensor_combined", "e8bb561edb3106315085519255a844e4420677c58bb5dece8f7e3005f9e91d4c", [
        _TS, _vec("gyro_rad"), ("gyro_integral_dt", "uint32"), ("accelerometer_timestamp_relative", "int32"),
        _vec("accelerometer_m_s2"), ("accelerometer_integral_dt", "uint32"), ("accelerometer_clipping", "uint8"),
        ("gyro_clipping", "uint8"), ("accel_calibration_count", "uint8"), ("gyro_calibration_count", "uint8")])

VEHICLE_ANGULAR_VELOCITY = MessageType(
    "VehicleAngularVelocity", "vehicle_angular_velocity",
    "a9085b1ed1b428c4e7a6c7f5564f3c0b026de1c5791c3362dd1982092a7699da", [
        _TS, _TS_SAMPLE, _vec("xyz"), _vec("xyz_derivative")])

VEHICLE_STATUS = MessageType(
    "VehicleStatus", "vehicle_status", "573d6f1a6c3fafbced3ec730dc37f16e96ff0596b64cc651515b31b4b3507c6f", [
        _TS, ("armed_time", "uint64"), ("takeoff_time", "uint64"), ("arming_state", "uint8"),
        ("latest_arming_reason", "uint8"), ("latest_disarming_reason", "uint8"), ("nav_state_timestamp", "uint64"),
        ("nav_state_user_intention", "uint8"), ("nav_state", "uint8"), ("executor_in_charge", "uint8"),
        ("nav_state_display", "uint8"), ("accepts_offboard_setpoints", "bool"), ("valid_nav_states_mask", "uint32"),
        ("can_set_nav_states_mask", "uint32"), ("hil_state", "uint8"), ("vehicle_type", "uint8"),
        ("failsafe", "bool"), ("failsafe_and_user_took_over", "bool"), ("failsafe_defer_state", "uint8"),
        ("gcs_connection_lost", "bool"), ("gcs_connection_lost_counter", "uint8"),
        ("high_latency_data_link_lost", "bool"), ("is_vtol", "bool"), ("is_vtol_tailsitter", "bool"),
        ("in_transition_mode", "bool"), ("in_transition_to_fw", "bool"), ("system_type", "uint8"),
        ("system_id", "uint8"), ("component_id", "uint8"), ("safety_button_available", "bool"),
        ("safety_off", "bool"), ("power_input_valid", "bool"), ("usb_connected", "bool"),
        ("open_drone_id_system_present", "bool"), ("open_drone_id_system_healthy", "bool"),
        ("parachute_system_present", "bool"), ("parachute_system_healthy", "bool"),
        ("traffic_avoidance_system_present", "bool"), ("rc_calibration_in_progress", "bool"),
        ("calibration_enabled", "bool"), ("pre_flight_checks_pass", "bool")])

VEHICLE_LAND_DETECTED = MessageType(
    "VehicleLandDetected", "vehicle_land_detected",
    "ced22fc1699e2a3746a1fa86aa4b5463b42f5b9c97e7913063365a04d8324901", [
        _TS, *((name, "bool") for name in (
            "freefall", "ground_contact", "maybe_landed", "landed", "in_ground_effect", "in_descend",
            "has_low_throttle", "vertical_movement", "horizontal_movement", "rotational_movement",
            "close_to_ground_or_skipped_check", "at_rest"))])

VEHICLE_COMMAND = MessageType(
    "VehicleCommand", "vehicle_command", "1f0ab537807e2e20e04826633ea2c52e5431bea8eb0187152ff23bd07f1dd30b", [
        _TS, ("param1", "float32"), ("param2", "float32"), ("param3", "float32"), ("param4", "float32"),
        ("param5", "float64"), ("param6", "float64"), ("param7", "float32"), ("command", "uint32"),
        ("target_system", "uint8"), ("target_component", "uint8"), ("source_system", "uint8"),
        ("source_component", "uint16"), ("confirmation", "uint8"), ("from_external", "bool")])

VEHICLE_COMMAND_ACK = MessageType(
    "VehicleCommandAck", "vehicle_command_ack", "36038d69f9db90980fb8fe154f27f22dffed0c35e530b32413cf0456aa8a29e2", [
        _TS, ("command", "uint32"), ("result", "uint8"), ("result_param1", "uint8"), ("result_param2", "int32"),
        ("target_system", "uint8"), ("target_component", "uint16"), ("from_external", "bool")])

VEHICLE_CONTROL_MODE = MessageType(
    "VehicleControlMode", "vehicle_control_mode", "edb7e835846bc77720fa87a0fb0a150051d02f0a5fad41168031a73a49ba527c", [
        _TS, *((f"flag_{name}", "bool") for name in (
            "armed", "multicopter_position_control_enabled", "control_manual_enabled", "control_auto_enabled",
            "control_offboard_enabled", "control_position_enabled", "control_velocity_enabled",
            "control_altitude_enabled", "control_climb_rate_enabled", "control_acceleration_enabled",
            "control_attitude_enabled", "control_rates_enabled", "control_allocation_enabled",
            "control_termination_enabled")), ("source_id", "uint8")])

OFFBOARD_CONTROL_MODE = MessageType(
    "OffboardControlMode", "offboard_control_mode",
    "e87463f252f320d2f197d1feadd643b8645e5ef53a2b158dccfdf11372e00f9f", [
        _TS, *((name, "bool") for name in (
            "position", "velocity", "acceleration", "attitude", "body_rate", "thrust_and_torque", "direct_actuator"))])

VEHICLE_THRUST_SETPOINT = MessageType(
    "VehicleThrustSetpoint", "vehicle_thrust_setpoint",
    "5b8b4a61e95ed82423c5fc0f84ecf29f9826a133865b9ffffa1be73977bff738", [_TS, _TS_SAMPLE, _vec("xyz")])

VEHICLE_TORQUE_SETPOINT = MessageType(
    "VehicleTorqueSetpoint", "vehicle_torque_setpoint",
    "d7b656099f58e33581992e4935818baf4ae9d7b0b2d28e03e9a67a21c8e1cb0e", [_TS, _TS_SAMPLE, _vec("xyz")])

VEHICLE_RATES_SETPOINT = MessageType(
    "VehicleRatesSetpoint", "vehicle_rates_setpoint",
    "dd5600094f522966ef850e22847b52fa6addb66795b4631c69a2ce0a8efe4063", [
        _TS, ("roll", "float32"), ("pitch", "float32"), ("yaw", "float32"), _vec("thrust_body"),
        ("reset_integral", "bool")])

VEHICLE_LOCAL_POSITION = MessageType(
    "VehicleLocalPosition", "vehicle_local_position",
    "690ad535169297241c696494adbd98bbdc45566645026fe7963513a29a1bf144", [
        _TS, _TS_SAMPLE, ("xy_valid", "bool"), ("z_valid", "bool"), ("v_xy_valid", "bool"), ("v_z_valid", "bool"),
        ("x", "float32"), ("y", "float32"), ("z", "float32"), _vec("delta_xy", 2), ("xy_reset_counter", "uint8"),
        ("delta_z", "float32"), ("z_reset_counter", "uint8"), ("vx", "float32"), ("vy", "float32"),
        ("vz", "float32"), ("z_deriv", "float32"), _vec("delta_vxy", 2), ("vxy_reset_counter", "uint8"),
        ("delta_vz", "float32"), ("vz_reset_counter", "uint8"), ("ax", "float32"), ("ay", "float32"),
        ("az", "float32"), ("heading", "float32"), ("heading_var", "float32"), ("unaided_heading", "float32"),
        ("delta_heading", "float32"), ("heading_reset_counter", "uint8"), ("heading_good_for_control", "bool"),
        ("tilt_var", "float32"), ("xy_global", "bool"), ("z_global", "bool"), ("ref_timestamp", "uint64"),
        ("ref_lat", "float64"), ("ref_lon", "float64"), ("ref_alt", "float32"), ("dist_bottom_valid", "bool"),
        ("dist_bottom", "float32"), ("dist_bottom_var", "float32"), ("delta_dist_bottom", "float32"),
        ("dist_bottom_reset_counter", "uint8"), ("dist_bottom_sensor_bitfield", "uint8"), ("eph", "float32"),
        ("epv", "float32"), ("evh", "float32"), ("evv", "float32"), ("dead_reckoning", "bool"),
        ("vxy_max", "float32"), ("vz_max", "float32"), ("hagl_min", "float32"), ("hagl_max_z", "float32"),
        ("hagl_max_xy", "float32")])

TRAJECTORY_SETPOINT = MessageType(
    "TrajectorySetpoint", "trajectory_setpoint", "9a7deb0cb7db5e52b441169a284b90188c4efdf06b302d55cb1db33ca0358c1a", [
        _TS, _vec("position"), _vec("velocity"), _vec("acceleration"), _vec("jerk"), ("yaw", "float32"),
        ("yawspeed", "float32")])

ACTUATOR_MOTORS = MessageType(
    "ActuatorMotors", "actuator_motors", "78573ab1d26b08f3f494a16476cc896af5f8dceb64f6f723b4a2533ff2fbd321", [
        _TS, _TS_SAMPLE, ("reversible_flags", "uint16"), _vec("control", 12)])

TIMESYNC_STATUS = MessageType(
    "TimesyncStatus", "timesync_status", "e41cb05a033818ad8025bcc7b2a06ab536cb2f93f9d1f31362c2f9bcc641f161", [
        _TS, ("source_protocol", "uint8"), ("remote_timestamp", "uint64"), ("observed_offset", "int64"),
        ("estimated_offset", "int64"), ("round_trip_time", "uint32")])

FAILSAFE_FLAGS = MessageType(
    "FailsafeFlags", "failsafe_flags", "533ff98b5a3b0bb7bf8f134ad9e8751bd9b0bceec7d15c9e39bb702f1ae51537", [
        _TS, *((f"mode_req_{name}", "uint32") for name in (
            "angular_velocity", "attitude", "local_alt", "local_position", "local_position_relaxed",
            "global_position", "global_position_relaxed", "mission", "offboard_signal", "home_position",
            "wind_and_flight_time_compliance", "prevent_arming", "manual_control", "other")),
        *((name, "bool") for name in (
            "angular_velocity_invalid", "attitude_invalid", "local_altitude_invalid", "local_position_invalid",
            "local_position_invalid_relaxed", "local_velocity_invalid", "global_position_invalid",
            "global_position_invalid_relaxed", "auto_mission_missing", "offboard_control_signal_lost",
            "home_position_invalid", "manual_control_signal_lost", "gcs_connection_lost")),
        ("battery_warning", "uint8"),
        *((name, "bool") for name in (
            "battery_low_remaining_time", "battery_unhealthy", "fd_critical_failure", "fd_esc_arming_failure",
            "fd_imbalanced_prop", "fd_motor_failure", "fd_alt_loss", "geofence_breached", "mission_failure",
            "vtol_fixed_wing_system_failure", "wind_limit_exceeded", "flight_time_limit_exceeded",
            "position_accuracy_low", "navigator_failure", "parachute_unhealthy", "remote_id_unhealthy",
            "gnss_lost"))])

ALL = (VEHICLE_ODOMETRY, VEHICLE_ATTITUDE, SENSOR_COMBINED, VEHICLE_ANGULAR_VELOCITY, VEHICLE_STATUS,
       VEHICLE_LAND_DETECTED, VEHICLE_COMMAND, VEHICLE_COMMAND_ACK, VEHICLE_CONTROL_MODE, OFFBOARD_CONTROL_MODE,
       VEHICLE_THRUST_SETPOINT, VEHICLE_TORQUE_SETPOINT, VEHICLE_RATES_SETPOINT, VEHICLE_LOCAL_POSITION,
       TRAJECTORY_SETPOINT, ACTUATOR_MOTORS, TIMESYNC_STATUS, FAILSAFE_FLAGS)
BY_TOPIC: dict[str, MessageType] = {m.topic: m for m in ALL}
"""Each type by its own uORB topic (``vehicle_odometry`` -> VEHICLE_ODOMETRY)."""
BY_NAME: dict[str, MessageType] = {m.name: m for m in ALL}
"""Each type by its px4_msgs name (``VehicleOdometry`` -> VEHICLE_ODOMETRY)."""


# -- constants of the .msg files, under their .msg names ----------------------------------------------------
class VehicleOdometry:
    POSE_FRAME_UNKNOWN = 0
    POSE_FRAME_NED = 1
    POSE_FRAME_FRD = 2
    VELOCITY_FRAME_UNKNOWN = 0
    VELOCITY_FRAME_NED = 1
    VELOCITY_FRAME_FRD = 2
    VELOCITY_FRAME_BODY_FRD = 3


class SensorCombined:
    RELATIVE_TIMESTAMP_INVALID = 2147483647
    CLIPPING_X = 1
    CLIPPING_Y = 2
    CLIPPING_Z = 4


class VehicleStatus:
    ARMING_STATE_DISARMED = 1
    ARMING_STATE_ARMED = 2
    NAVIGATION_STATE_MANUAL = 0
    NAVIGATION_STATE_ALTCTL = 1
    NAVIGATION_STATE_POSCTL = 2
    NAVIGATION_STATE_AUTO_MISSION = 3
    NAVIGATION_STATE_AUTO_LOITER = 4
    NAVIGATION_STATE_AUTO_RTL = 5
    NAVIGATION_STATE_POSITION_SLOW = 6
    NAVIGATION_STATE_ALTITUDE_CRUISE = 8
    NAVIGATION_STATE_ACRO = 10
    NAVIGATION_STATE_DESCEND = 12
    NAVIGATION_STATE_TERMINATION = 13
    NAVIGATION_STATE_OFFBOARD = 14
    NAVIGATION_STATE_STAB = 15
    NAVIGATION_STATE_AUTO_TAKEOFF = 17
    NAVIGATION_STATE_AUTO_LAND = 18
    NAVIGATION_STATE_AUTO_FOLLOW_TARGET = 19
    NAVIGATION_STATE_AUTO_PRECLAND = 20
    NAVIGATION_STATE_ORBIT = 21
    NAVIGATION_STATE_AUTO_VTOL_TAKEOFF = 22
    FAILSAFE_DEFER_STATE_DISABLED = 0
    FAILSAFE_DEFER_STATE_ENABLED = 1
    FAILSAFE_DEFER_STATE_WOULD_FAILSAFE = 2


class VehicleCommand:
    VEHICLE_CMD_NAV_RETURN_TO_LAUNCH = 20
    VEHICLE_CMD_NAV_LAND = 21
    VEHICLE_CMD_NAV_TAKEOFF = 22
    VEHICLE_CMD_DO_SET_MODE = 176
    VEHICLE_CMD_DO_FLIGHTTERMINATION = 185
    VEHICLE_CMD_COMPONENT_ARM_DISARM = 400
    VEHICLE_CMD_SET_NAV_STATE = 100001
    ARMING_ACTION_DISARM = 0
    ARMING_ACTION_ARM = 1


class VehicleCommandAck:
    VEHICLE_CMD_RESULT_ACCEPTED = 0
    VEHICLE_CMD_RESULT_TEMPORARILY_REJECTED = 1
    VEHICLE_CMD_RESULT_DENIED = 2
    VEHICLE_CMD_RESULT_UNSUPPORTED = 3
    VEHICLE_CMD_RESULT_FAILED = 4
    VEHICLE_CMD_RESULT_IN_PROGRESS = 5
    VEHICLE_CMD_RESULT_CANCELLED = 6
    VEHICLE_CMD_RESULT_COMMAND_LONG_ONLY = 7
    VEHICLE_CMD_RESULT_COMMAND_INT_ONLY = 8
    VEHICLE_CMD_RESULT_UNSUPPORTED_MAV_FRAME = 9


class ActuatorMotors:
    NUM_CONTROLS = 12


_CONSTANT_CLASSES = {cls.__name__: cls for cls in (
    VehicleOdometry, SensorCombined, VehicleStatus, VehicleCommand, VehicleCommandAck, ActuatorMotors)}


def constants_of(name: str) -> dict[str, int]:
    """The .msg constants held here for message ``name`` (empty for a message without a constant class)."""
    cls = _CONSTANT_CLASSES.get(name)
    return {k: v for k, v in vars(cls).items() if k.isupper()} if cls else {}
