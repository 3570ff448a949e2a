"""MAVLink transport of the companion: the only place that encodes MAVLink here.

``MavLink`` wraps a pymavlink connection (any connection string: udp/udpin/udpout,
tcp, serial with baud), always speaks MAVLink 2 with the common dialect, drops
packets it cannot decode, and hands every message sent and received, plus
log-only messages (controller signals, operator lines), to a tlog writer hook.
One ``send_*``/``log_*`` function per message; the ones sent at the control rate
(SET_ATTITUDE_TARGET, DEBUG_FLOAT_ARRAY) and the telemetry received at it (ODOMETRY)
go through ``companion.mavlink.codec``, the rest through pymavlink.

With a ``codec.Signing`` the link signs every frame it sends (pymavlink's and the codec's alike,
through one write path) and drops every received frame that is not correctly signed, except those
MAVLink lets through unsigned; the drops are counted by kind. The tlog keeps frames as they were
sent and received, signatures included.

Received bytes are framed by ``codec.Parser`` (per datagram on UDP, so a cut-off frame
never damages the next datagram). On UDP the link answers one peer: the address given
(udpout), or the address the autopilot's heartbeat came from (udpin, udpbcast: ``latch_peer``).
Frames from any other address are counted and handed to ``on_foreign``, never routed,
and nothing is sent back to them (pymavlink's udpin would send to every address it
ever heard from).
"""

from __future__ import annotations

import math
import os
import select
import socket
import time
from collections.abc import Callable, Iterator

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MAVLINK_DIALECT", "common")   # mavutil would load every dialect ("all") at import
from pymavlink import mavutil

from companion.mavlink import codec

mavutil.set_dialect("common")
mavlink = mavutil.mavlink

MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_COMP_ID_AUTOPILOT1 = 1
ATTITUDE_IGNORE = 128
POSITION_TARGET_USE_ALL = 0      # type_mask: position, velocity, acceleration, yaw and yaw rate all used
IDENTITY_QUATERNION = (1.0, 0.0, 0.0, 0.0)

TlogHook = Callable[[int, bytes], None]


class LinkError(RuntimeError):
    """The connection string cannot be opened."""


NETWORK_PREFIXES = ("udp:", "udpin:", "udpout:", "udpbcast:", "tcp:", "tcpin:")


def _check_device(url: str) -> None:
    """A connection string that is not a network address must name a serial device (a terminal):
    pymavlink would open any other file as a log to replay."""
    if url.startswith(NETWORK_PREFIXES):
        return
    try:
        fd = os.open(url, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except (OSError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise LinkError(f"cannot open {url[:80]!r}: {reason} (expected udpin:HOST:PORT, udpout:, "
                        f"tcp: or a serial device)") from None
    try:
        if not os.isatty(fd):
            raise LinkError(f"cannot open {url[:80]!r}: not a serial device (expected udpin:HOST:PORT, "
                            f"udpout:, tcp: or a serial device)")
    finally:
        os.close(fd)


class LogOnlyMessages:
    """Messages written to the tlog only, never transmitted: the control records, named values and the
    operator's lines. The host class has ``tlog`` (a hook or None) and ``_log_encoder`` (our identity)."""

    tlog: TlogHook | None
    _log_encoder: mavlink.MAVLink
    _log_seq = 0

    def _log(self, msg) -> None:
        if self.tlog is not None:
            msg.pack(self._log_encoder)
            self.tlog(time.time_ns() // 1000 | 1, msg.get_msgbuf())

    def log_debug_float_array(self, time_usec: int, name: str, array_id: int, data) -> None:
        """DEBUG_FLOAT_ARRAY (58 floats) into the log only."""
        if self.tlog is not None:
            enc = self._log_encoder
            self._log_seq = (self._log_seq + 1) & 0xFF
            self.tlog(time.time_ns() // 1000 | 1, codec.pack_debug_float_array(
                self._log_seq, enc.srcSystem, enc.srcComponent, time_usec, name.encode()[:10], array_id, data))

    def log_named_value_float(self, time_boot_ms: int, name: str, value: float) -> None:
        self._log(mavlink.MAVLink_named_value_float_message(time_boot_ms & 0xFFFFFFFF, name.encode()[:10], value))

    def log_statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """STATUSTEXT into the log only (operator lines), 50-character chunks."""
        raw = text.encode("utf-8", "replace")
        for i in range(0, max(len(raw), 1), 50):
            self._log(mavlink.MAVLink_statustext_message(severity, raw[i:i + 50]))


class MavLink(LogOnlyMessages):
    """A MAVLink 2 connection with a tlog hook and counters of dropped packets."""

    def __init__(self, url: str, source_system: int = 1, source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
                 baud: int = 57600, tlog: TlogHook | None = None, signing: codec.Signing | None = None):
        _check_device(url)
        try:
            self.conn = mavutil.mavlink_connection(url, baud=baud, source_system=source_system,
                                                   source_component=source_component, robust_parsing=True,
                                                   dialect="common")
        except Exception as exc:  # pymavlink raises many kinds for a bad device or address
            raise LinkError(f"cannot open {url!r}: {exc}") from None
        self.url = url
        self.mav = self.conn.mav
        self.mav.robust_parsing = True
        self._log_encoder = mavlink.MAVLink(None, source_system, source_component)
        self.tlog = tlog
        self.received = 0
        self.sent = 0
        self.send_errors = 0
        self.target_system = 1
        self.target_component = MAV_COMP_ID_AUTOPILOT1
        self.signing = signing
        self.autopilot_signed = 0             # signed frames from an autopilot (component 1), seen without a key
        self.autopilot_bad_signatures = 0     # its frames dropped for a signature not made with our key
        self._udp = isinstance(self.conn, mavutil.mavudp)
        self._udp_server = self._udp and self.conn.udp_server
        self._broadcast = self._udp and not self._udp_server and self.conn.broadcast
        self.parser = codec.Parser(stream=not self._udp)
        self.decoder = codec.Decoder()
        self.undecodable = 0
        self.foreign = 0                      # frames from an address other than the peer's (ignored)
        self.on_foreign: Callable | None = None
        self.peer: tuple[str, int] | None = None
        self._last_address: tuple[str, int] | None = None
        if self._udp and not self._udp_server:
            host, port = self.conn.destination_addr
            try:
                if not self._broadcast:               # udpbcast: the peer is whoever answers (latch_peer)
                    self.peer = (socket.gethostbyname(host), int(port))
                self.conn.port.bind(("0.0.0.0", 0))     # the port the first send would pick, known now
            except OSError as exc:
                self.conn.close()
                raise LinkError(f"cannot open {url!r}: {exc}") from None
        self._transmit = self._write_udp_server if self._udp_server else self.conn.write
        self.conn.write = self._write                    # pymavlink's own sends (heartbeat, commands) too

    # -- identity ---------------------------------------------------------------------------
    def set_source(self, system: int, component: int) -> None:
        """Our own sysid/compid (e.g. the vehicle's system id and 191)."""
        self.mav.srcSystem = system
        self.mav.srcComponent = component
        self._log_encoder.srcSystem = system
        self._log_encoder.srcComponent = component

    def set_target(self, system: int, component: int) -> None:
        self.target_system = system
        self.target_component = component

    def latch_peer(self) -> None:
        """Answer only the address the message just received came from (the autopilot's), on a UDP server
        or a broadcast link (which then sends to it alone, as pymavlink does once it has heard a reply)."""
        if (self._udp_server or self._broadcast) and self._last_address is not None:
            self.peer = self._last_address
            if self._broadcast:
                self.conn.last_address = self.peer

    @property
    def bad_packets(self) -> int:
        """Bytes, frames and messages dropped as undecodable or unsigned (``drop_counts`` by kind)."""
        return self.parser.dropped + self.undecodable + (self.signing.dropped if self.signing is not None else 0)

    @property
    def drop_counts(self) -> dict[str, int]:
        """What was dropped before routing, by kind (codec.DROP_KINDS), non-zero ones only."""
        counts = dict(self.parser.counts)
        counts[codec.UNDECODABLE] += self.undecodable
        if self.signing is not None:
            counts.update(self.signing.counts)
        return {k: v for k, v in counts.items() if v}

    @property
    def local_address(self) -> tuple[str, int] | None:
        """(host, port) this end of a UDP link is bound to, if it is one (udpin: port 0 picks a free one)."""
        sock = getattr(self.conn, "port", None)
        try:
            return sock.getsockname() if hasattr(sock, "getsockname") else None
        except OSError:
            return None

    @property
    def source(self) -> tuple[int, int]:
        return self.mav.srcSystem, self.mav.srcComponent

    # -- receive ----------------------------------------------------------------------------
    def fileno(self) -> int | None:
        fd = getattr(self.conn, "fd", None)
        if fd is None and hasattr(self.conn, "port") and hasattr(self.conn.port, "fileno"):
            fd = self.conn.port.fileno()
        return fd

    def wait(self, timeout: float) -> None:
        """Block up to ``timeout`` [s] until data may be readable."""
        fd = self.fileno()
        if fd is None:
            time.sleep(min(timeout, 0.001))
            return
        try:
            select.select([fd], [], [], max(timeout, 0.0))
        except (OSError, ValueError):
            time.sleep(min(timeout, 0.001))

    def _read(self) -> bytes | None:
        """One datagram (UDP) or what the stream has (serial, TCP); None when nothing is waiting."""
        if self._udp:
            try:
                data, address = self.conn.port.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return None
            except OSError:             # e.g. ICMP port unreachable reported on a udpout socket
                return None
            self._last_address = address
            return data
        try:
            data = self.conn.recv(4096)
        except Exception:  # pymavlink's serial and TCP transports raise their own kinds
            return None
        return bytes(data) if data else None

    def receive(self) -> Iterator:
        """Every message waiting now from the peer; undecodable input is counted and dropped."""
        while True:
            data = self._read()
            if data is None:
                return
            frames = self.parser.feed(data)
            address = self._last_address
            foreign = self._udp and self.peer is not None and address != self.peer
            if self._udp_server and self.peer is None:
                self.conn.last_address = address
            signing = self.signing
            for msg_id, frame, header in frames:
                if signing is not None:
                    verdict = signing.check(msg_id, frame, record=not foreign)   # another address moves no stream
                    if verdict is not None:
                        if verdict is codec.BAD_SIGNATURE and frame[6] == MAV_COMP_ID_AUTOPILOT1 and not foreign:
                            self.autopilot_bad_signatures += 1
                        continue
                elif frame[6 if header == codec.HEADER_V2 else 4] == MAV_COMP_ID_AUTOPILOT1 and codec.is_signed(frame):
                    self.autopilot_signed += 1
                msg = self.decoder.decode(msg_id, frame, header)
                if msg is None:
                    self.undecodable += 1
                    continue
                if foreign:
                    self.foreign += 1
                    if self.on_foreign is not None:
                        self.on_foreign(msg)
                    continue
                self.received += 1
                if self.tlog is not None:
                    self.tlog(time.time_ns() // 1000 & ~3, frame)
                yield msg

    def _write_udp_server(self, buf) -> None:
        """A udpin link sends to its peer only (before it is latched: the last address heard)."""
        address = self.peer or self.conn.last_address
        if address is None:
            return
        try:
            self.conn.port.sendto(buf, address)
        except OSError:
            self.send_errors += 1

    def _write(self, frame) -> None:
        """Every frame we send, pymavlink's and the codec's: signed if the link signs, on the wire, in the log."""
        if self.signing is not None and frame[0] == codec.MAGIC_V2:
            frame = self.signing.sign(frame)
        self._transmit(frame)
        self.sent += 1
        if self.tlog is not None:
            self.tlog(time.time_ns() // 1000 | 1, bytes(frame))

    def _send_frame(self, frame: bytes) -> None:
        """A frame packed by ``companion.mavlink.codec``."""
        self._write(frame)

    def _next_seq(self) -> int:
        seq = self.mav.seq
        self.mav.seq = (seq + 1) & 0xFF
        return seq

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:
            pass

    # -- send -------------------------------------------------------------------------------
    def send_heartbeat(self) -> None:
        """HEARTBEAT as an onboard controller (type 18, autopilot INVALID, active)."""
        self.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                0, 0, mavlink.MAV_STATE_ACTIVE)

    def send_body_rates(self, time_boot_ms: int, roll_rate: float, pitch_rate: float, yaw_rate: float,
                        thrust: float) -> bool:
        """SET_ATTITUDE_TARGET, type_mask 128: body rates [rad/s, FRD] and normalised thrust [0, 1].

        A setpoint with a non-finite rate or a thrust outside [0, 1] is never sent: returns False.
        """
        if not (math.isfinite(roll_rate) and math.isfinite(pitch_rate) and math.isfinite(yaw_rate)
                and 0.0 <= thrust <= 1.0):
            return False
        mav = self.mav
        self._send_frame(codec.pack_set_attitude_target(
            self._next_seq(), mav.srcSystem, mav.srcComponent, time_boot_ms & 0xFFFFFFFF, self.target_system,
            self.target_component, ATTITUDE_IGNORE, IDENTITY_QUATERNION, roll_rate, pitch_rate, yaw_rate, thrust))
        return True

    def send_position_target(self, time_boot_ms: int, position, velocity, acceleration, yaw: float,
                             yaw_rate: float) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED, LOCAL_NED, type_mask 0: position [m], velocity [m/s] and
        acceleration [m/s^2] in NED, yaw [rad] and yaw rate [rad/s]; PX4's own position control flies it.

        A target with a non-finite value is never sent: returns False.
        """
        values = (*position, *velocity, *acceleration, yaw, yaw_rate)
        if not all(math.isfinite(float(v)) for v in values):
            return False
        self.mav.set_position_target_local_ned_send(
            time_boot_ms & 0xFFFFFFFF, self.target_system, self.target_component, mavlink.MAV_FRAME_LOCAL_NED,
            POSITION_TARGET_USE_ALL, *(float(v) for v in values))
        return True

    def send_command_long(self, command: int, params: tuple, confirmation: int = 0) -> None:
        """COMMAND_LONG to the autopilot; ``params`` are up to seven floats."""
        p = tuple(float(v) for v in params) + (0.0,) * (7 - len(params))
        self.mav.command_long_send(self.target_system, self.target_component, command, confirmation, *p)

    def send_command_ack(self, command: int, result: int, target_system: int, target_component: int) -> None:
        self.mav.command_ack_send(command, result, 0, 0, target_system, target_component)

    def send_timesync(self, tc1: int, ts1: int) -> None:
        """TIMESYNC: a request (tc1 = 0, ts1 = our ns) or a reply (tc1 = our ns, ts1 echoed)."""
        self.mav.timesync_send(tc1, ts1)

    def send_odometry(self, time_usec: int, frame_id: int, child_frame_id: int, x: float, y: float, z: float,
                      q, vx: float, vy: float, vz: float, rollspeed: float, pitchspeed: float, yawspeed: float,
                      pose_covariance, velocity_covariance, reset_counter: int, estimator_type: int,
                      quality: int) -> None:
        """ODOMETRY (331) with the fields of ``companion.mocap.bridge.odometry_fields``."""
        self.mav.odometry_send(time_usec, frame_id, child_frame_id, x, y, z, q, vx, vy, vz, rollspeed, pitchspeed,
                               yawspeed, pose_covariance, velocity_covariance, reset_counter, estimator_type,
                               quality)

    def send_param_set(self, name: str, raw_value: float, param_type: int) -> None:
        """PARAM_SET to the autopilot; ``raw_value`` is already in the wire encoding (see px4_params)."""
        self.mav.param_set_send(self.target_system, self.target_component, name.encode()[:16], raw_value,
                                param_type)

    def send_param_request_read(self, name: str) -> None:
        """PARAM_REQUEST_READ by name (index -1)."""
        self.mav.param_request_read_send(self.target_system, self.target_component, name.encode()[:16], -1)
