"""Test helpers: start ``sitl_mock`` as a subprocess on free UDP ports and talk to it with pymavlink.

    mock = start_mock("--lockstep", "--disturbance", "none")
    client = mock.connect()              # onboard link, pymavlink as system 1 / component 191
    hb = client.wait_heartbeat()
    ack = client.command(400, 1)         # arm -> COMMAND_ACK
    mock.stop()

or the ``mock_factory`` fixture of conftest.py, which stops every mock it started.
"""

from __future__ import annotations

import math
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20.common import MAV_RESULT_ACCEPTED as ACCEPTED  # noqa: F401  (re-exported to the tests)
from pymavlink.dialects.v20.common import MAV_RESULT_DENIED as DENIED  # noqa: F401
from pymavlink.dialects.v20.common import MAV_RESULT_FAILED as FAILED  # noqa: F401
from pymavlink.dialects.v20.common import MAV_RESULT_TEMPORARILY_REJECTED as TEMPORARILY_REJECTED  # noqa: F401
from pymavlink.dialects.v20.common import MAV_RESULT_UNSUPPORTED as UNSUPPORTED  # noqa: F401

from companion.mavlink.px4 import Mode
from companion.mavlink.px4 import split_custom_mode as px4_main_mode  # noqa: F401
from sitl_mock.runs.fly_mock import start_mock_process, stop_process  # noqa: F401  (one home for starting the mock)

REPO = Path(__file__).resolve().parent.parent

OFFBOARD, POSCTL, HOLD, LAND, RTL, TAKEOFF = (m.custom_mode for m in (Mode.OFFBOARD, Mode.POSCTL, Mode.HOLD,
                                                                      Mode.LAND, Mode.RTL, Mode.TAKEOFF))


class Client:
    """A pymavlink connection to one mock link plus small conveniences."""

    def __init__(self, conn, target_system: int):
        self.conn = conn
        self.mav = conn.mav
        self.target_system = target_system
        self.latest: dict[str, object] = {}
        self.texts: list[str] = []              # every STATUSTEXT received

    def recv(self, types=None, timeout: float = 5.0, condition=None):
        """Next message of ``types`` (str or list) satisfying ``condition(msg)``, or None on timeout."""
        if isinstance(types, str):
            types = [types]
        end = time.monotonic() + timeout
        while True:
            remaining = end - time.monotonic()
            if remaining <= 0:
                return None
            msg = self.conn.recv_match(blocking=True, timeout=min(remaining, 0.5))
            if msg is None:
                continue
            kind = msg.get_type()
            if kind == "BAD_DATA":
                continue
            self.latest[kind] = msg
            if kind == "STATUSTEXT":
                self.texts.append(msg.text)
            if (types is None or kind in types) and (condition is None or condition(msg)):
                return msg

    def wait_heartbeat(self, timeout: float = 20.0, condition=None):
        return self.recv("HEARTBEAT", timeout,
                         lambda m: m.get_srcComponent() == 1 and (condition is None or condition(m)))

    def command(self, command: int, *params: float, target_system: int | None = None,
                target_component: int = 1, timeout: float = 5.0):
        """COMMAND_LONG; returns its COMMAND_ACK (None if none came)."""
        p = list(params) + [0.0] * (7 - len(params))
        ts = self.target_system if target_system is None else target_system
        self.mav.command_long_send(ts, target_component, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout, lambda m: m.command == command)

    def silent_before(self, send_probe, probe_reply: str, is_reply, watch: str) -> list:
        """Messages of type ``watch`` that arrive before the answer to a probe sent right after a request.

        The mock handles datagrams from one socket in order and answers in order, so a reply to
        the request would arrive before the probe's: an empty list proves there was none,
        with no wall-clock wait.
        """
        send_probe()
        seen = []
        while True:
            msg = self.recv([probe_reply, watch], 5.0)
            assert msg is not None, f"no answer to the probe ({probe_reply})"
            if msg.get_type() == probe_reply and is_reply(msg):
                return seen
            if msg.get_type() == watch:
                seen.append(msg)

    def unanswered_command(self, command: int, *params: float, target_system: int | None = None,
                           target_component: int = 1) -> list:
        """COMMAND_LONG, then an unknown command as probe; the acks for ``command`` before the probe's."""
        p = list(params) + [0.0] * (7 - len(params))
        ts = self.target_system if target_system is None else target_system
        self.mav.command_long_send(ts, target_component, command, 0, *p)
        probe = 31998
        acks = self.silent_before(lambda: self.mav.command_long_send(self.target_system, 1, probe, 0, *[0.0] * 7),
                                  "COMMAND_ACK", lambda m: m.command == probe, "COMMAND_ACK")
        return [a for a in acks if a.command == command]

    def set_interval(self, msg_id: int, rate_hz: float):
        return self.command(511, msg_id, 1e6 / rate_hz if rate_hz > 0 else -1)

    def set_mode(self, custom_mode: int, base_mode: int = 1):
        main, sub = px4_main_mode(custom_mode)
        return self.command(176, base_mode, main, sub)

    def rates(self, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0, thrust: float = 0.0,
              type_mask: int = 128, time_boot_ms: int = 0):
        """SET_ATTITUDE_TARGET with body rates [rad/s] and normalised thrust (stamped ``time_boot_ms``)."""
        self.mav.set_attitude_target_send(time_boot_ms, self.target_system, 1, type_mask, [1.0, 0.0, 0.0, 0.0],
                                          roll, pitch, yaw, thrust)

    def close(self):
        self.conn.close()


@dataclass
class MockHandle:
    """A running mock on the local ports it bound itself; clients send to them first (udpout)."""

    proc: subprocess.Popen
    mock_onboard_port: int
    mock_gcs_port: int
    sysid: int
    log_path: Path
    clients: list = field(default_factory=list)

    def connect(self, link: str = "onboard", source_system: int = 1, source_component: int = 191) -> Client:
        """A client of ``link``; its first HEARTBEAT makes the mock answer it (PX4's latching)."""
        port = self.mock_onboard_port if link == "onboard" else self.mock_gcs_port
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=source_system,
                                          source_component=source_component, dialect="common")
        conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER if link == "onboard"
                                else mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        client = Client(conn, self.sysid)
        self.clients.append(client)
        return client

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> int:
        for c in self.clients:
            c.close()
        self.clients.clear()
        stop_process(self.proc)
        return self.proc.returncode


def start_mock(*args: str, instance: int = 0) -> MockHandle:
    """Start ``python -m sitl_mock`` with extra CLI ``args`` on local ports it picks and reports."""
    fd, log = tempfile.mkstemp(prefix="sitl_mock_", suffix=".log")
    try:
        proc, ports = start_mock_process(["--instance", str(instance), *args], fd)
    finally:
        os.close(fd)
    return MockHandle(proc, ports["onboard"], ports["gcs"], instance + 1, Path(log))


class LockstepPilot:
    """Drives a ``--lockstep`` mock: each ``step`` waits for the next frame message and answers it.

    ``frame`` is the message id the mock sends once per period (set with SET_MESSAGE_INTERVAL).
    """

    def __init__(self, client: Client, frame: str = "ODOMETRY", period: float = 0.01):
        self.client = client
        self.frame = frame
        self.period = period
        self.frame_msg = None

    def start(self, frame_id: int = 331):
        self.client.wait_heartbeat()
        ack = self.client.set_interval(frame_id, 1.0 / self.period)
        assert ack is not None and ack.result == ACCEPTED
        return self.next_frame()

    def next_frame(self, timeout: float = 10.0):
        self.frame_msg = self.client.recv(self.frame, timeout)
        assert self.frame_msg is not None, f"no {self.frame} within {timeout} s"
        return self.frame_msg

    def sim_time(self) -> float:
        m = self.frame_msg
        return m.time_usec * 1e-6 if hasattr(m, "time_usec") else m.time_boot_ms * 1e-3

    def step(self, send_setpoint) -> object:
        """Send one setpoint (``send_setpoint()``) for the current period; return the next frame."""
        send_setpoint()
        return self.next_frame()

    def fly(self, seconds: float, send_setpoint, on_frame=None):
        """Answer frames for ``seconds`` of simulation time; ``on_frame(msg)`` sees each frame."""
        end = self.sim_time() + seconds - 1e-9
        while self.sim_time() < end:
            msg = self.step(send_setpoint)
            if on_frame is not None:
                on_frame(msg)
        return self.frame_msg


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def tlog_records(path) -> list:
    """(unix time [s], sent or logged by us, message) of every record of a companion's .tlog (read with
    companion.mavlink.codec; log2csv's test and test_reliability's mavlogdump.py read logs with pymavlink)."""
    from companion.flight.flightlog import tlog_frames
    from companion.mavlink import codec
    decoder = codec.Decoder()
    out = []
    for stamp, msg_id, frame, header in tlog_frames(path):
        m = decoder.decode(msg_id, frame, header)
        if m is not None:
            out.append((stamp * 1e-6, m.get_srcComponent() != 1, m))
    return out


def our_texts(records) -> list:
    """(unix time, text) of the companion's own STATUSTEXT lines in ``tlog_records``."""
    return [(t, m.text if isinstance(m.text, str) else m.text.decode()) for t, ours, m in records
            if ours and m.get_type() == "STATUSTEXT"]


def wait_line(proc, pattern: str, lines: list):
    """Read ``proc``'s stdout (kept in ``lines``) until a line matches ``pattern``: the match, or None at EOF."""
    import re
    for line in proc.stdout:
        lines.append(line)
        found = re.search(pattern, line)
        if found:
            return found
    return None


STAMP_SLACK = 0.005   # s: a tlog record is stamped when written, after the receipt the companion times from


def autopilot_lost_timing(records) -> tuple[float, float]:
    """From a .tlog of a flight whose autopilot died: (seconds from its last heartbeat to the companion's
    "no autopilot heartbeat" verdict, how many setpoints were sent after the stale-telemetry verdict)."""
    last_heartbeat = max(t for t, ours, m in records if not ours and m.get_type() == "HEARTBEAT")
    texts = our_texts(records)
    stopped = next(t for t, text in texts if "no fresh telemetry" in text)
    verdict = next(t for t, text in texts if "no autopilot heartbeat" in text)
    late = sum(1 for t, ours, m in records if ours and m.get_type() == "SET_ATTITUDE_TARGET" and t > stopped)
    return verdict - last_heartbeat, late


def wait_until(predicate, timeout: float, what: str, interval: float = 0.01):
    """Poll ``predicate()`` every ``interval`` seconds until it returns something true, and return that;
    AssertionError naming ``what`` if it has not within ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= end:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(interval)


def kill_and_watch(proc, log_path, text: str, timeout: float = 10.0) -> bool:
    """SIGKILL ``proc`` (a companion), then wait up to ``timeout`` s for ``text`` in the mock's log at
    ``log_path`` (the mock running on alone into its fallback); True if it appeared."""
    proc.kill()
    proc.wait()
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if text in log_path.read_text(errors="replace"):
            return True
        time.sleep(0.05)
    return False
