"""Test helpers: start ``sitl_mock`` as a subprocess on free UDP ports and talk to it with pymavlink.

    mock = start_mock("--lockstep", "--disturbance", "none")
    client = mock.connect()              # onboard link, pymavlink as system 1 / component 191
    hb = client.wait_heartbeat()
    ack = client.command(400, 1)         # arm -> COMMAND_ACK
    mock.stop()

or the ``mock_factory`` fixture, which stops every mock it started.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from pymavlink import mavutil

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tools"))

from fly_mock import free_udp_ports  # noqa: E402,F401  (one home for the port picker)
OFFBOARD, POSCTL, HOLD, LAND, RTL, TAKEOFF = 393216, 196608, 50593792, 100925440, 84148224, 33816576
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4


def px4_main_mode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


class Client:
    """A pymavlink connection to one mock link plus small conveniences."""

    def __init__(self, conn, target_system: int):
        self.conn = conn
        self.mav = conn.mav
        self.target_system = target_system
        self.latest: dict[str, object] = {}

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

    def set_interval(self, msg_id: int, rate_hz: float):
        return self.command(511, msg_id, 1e6 / rate_hz if rate_hz > 0 else -1)

    def set_mode(self, custom_mode: int, base_mode: int = 1):
        main, sub = px4_main_mode(custom_mode)
        return self.command(176, base_mode, main, sub)

    def rates(self, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0, thrust: float = 0.0,
              type_mask: int = 128):
        """SET_ATTITUDE_TARGET with body rates [rad/s] and normalised thrust."""
        self.mav.set_attitude_target_send(0, self.target_system, 1, type_mask, [1.0, 0.0, 0.0, 0.0],
                                          roll, pitch, yaw, thrust)

    def close(self):
        self.conn.close()


@dataclass
class MockHandle:
    """A running mock: ``onboard_port``/``gcs_port`` are where a client listens (udpin)."""

    proc: subprocess.Popen
    onboard_port: int
    gcs_port: int
    mock_onboard_port: int
    mock_gcs_port: int
    sysid: int
    log_path: Path
    display_port: int = 0
    clients: list = field(default_factory=list)

    def connect(self, link: str = "onboard", source_system: int = 1, source_component: int = 191) -> Client:
        port = self.onboard_port if link == "onboard" else self.gcs_port
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=source_system,
                                          source_component=source_component, dialect="common")
        client = Client(conn, self.sysid)
        self.clients.append(client)
        return client

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> int:
        for c in self.clients:
            c.close()
        self.clients.clear()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def start_mock(*args: str, instance: int = 0) -> MockHandle:
    """Start ``python -m sitl_mock`` on free ports with extra CLI ``args``."""
    gcs_remote, ob_remote, gcs_local, ob_local, display_remote, display_local = free_udp_ports(6)
    fd, log = tempfile.mkstemp(prefix="sitl_mock_", suffix=".log")
    cmd = [sys.executable, "-m", "sitl_mock", "--instance", str(instance), "--gcs-port", str(gcs_local),
           "--gcs-remote-port", str(gcs_remote), "--onboard-port", str(ob_local),
           "--onboard-remote-port", str(ob_remote), "--display-port", str(display_local),
           "--display-remote-port", str(display_remote), *args]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=fd, stderr=subprocess.STDOUT, env=env)
    os.close(fd)
    return MockHandle(proc, ob_remote, gcs_remote, ob_local, gcs_local, instance + 1, Path(log), display_remote)


@pytest.fixture
def mock_factory():
    """``mock_factory(*cli_args) -> MockHandle``; every mock is stopped after the test."""
    handles = []

    def factory(*args: str, instance: int = 0) -> MockHandle:
        handle = start_mock(*args, instance=instance)
        handles.append(handle)
        return handle

    yield factory
    for h in handles:
        h.stop()
        h.log_path.unlink(missing_ok=True)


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
