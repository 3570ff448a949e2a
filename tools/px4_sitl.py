"""Real PX4 SITL (SIH) for tests and measurements: start and stop instances, record SIH's ground truth.

    px4 = start_px4()                      # a fresh PX4 on a free instance; px4.connect for the companion
    with TruthRecorder(px4) as truth:      # HIL_STATE_QUATERNION from SIH's display link, stamped on receipt
        ...fly...
    px4.restart()                          # a reboot: stop and boot again in the same workdir and instance
    px4.stop()

The PX4 build is found through ``PX4_SITL`` (the path of a ``px4-sitl`` script, see
``../shared/px4-sitl/README.md``), else ``../shared/px4-sitl/px4-sitl`` beside the checkout.
Instance N uses PX4's ports (``etc/init.d-posix/px4-rc.mavlink``): onboard link 14580+N -> 14540+N
(-> 14549 for every N above 9), GCS link 18570+N -> 14550, onboard payload link 14280+N -> 14030+N,
SIH display 19450+N -> 19410+N, system id N+1. Each PX4 UDP link sends to the first address it
hears from, so ``Px4Sitl.connect`` talks first (udpout). Instances are reserved with a lock file,
so concurrent processes never pick the same one.
"""

from __future__ import annotations

import fcntl
import math
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2

from companion.flight.scheduling import set_realtime
from companion.mavlink import codec
from companion.mavlink.px4 import Mode
from companion.mocap.bridge import RENAMED
from tools import sched_guard
from tools.sched_guard import LOCK_DIR

REPO = Path(__file__).resolve().parent.parent
ENV_VAR = "PX4_SITL"
DEFAULT_SCRIPT = REPO.parent / "shared" / "px4-sitl" / "px4-sitl"
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def px4_sitl_script() -> Path | None:
    """The ``px4-sitl`` script to use, or None where no PX4 build is at hand."""
    configured = os.environ.get(ENV_VAR)
    path = Path(configured) if configured else DEFAULT_SCRIPT
    return path if path.is_file() and os.access(path, os.X_OK) else None


def missing_reason() -> str:
    """One line saying why real-PX4 work cannot run here and how to point it at a build."""
    return (f"no real PX4 SITL build: set {ENV_VAR}=/path/to/px4-sitl (the script of ../shared/px4-sitl, "
            f"looked for {os.environ.get(ENV_VAR) or DEFAULT_SCRIPT})")


# -- the builds -----------------------------------------------------------------------------------
DEFAULT_BUILD = "2025-03"
BUILDS = ("2025-03", "2026-05")
ARCHIVES = {"2025-03": "px4_sitl_sih.tar.xz", "2026-05": "px4_sitl_sih_2026-05.tar.xz"}


@dataclass(frozen=True)
class BuildTraits:
    """What differs between the PX4 builds where a client sees it (../shared/px4-sitl/README.md, "The 2026-05
    build", observed on the onboard and GCS links; docs/companion.md, "PX4 builds").

    ``offboard_loss_mode``: the mode PX4 shows once its offboard-loss failsafe has acted, with no RC and the
    default COM_OBL_RC_ACT; ``mode_acks``: COMMAND_ACKs per DO_SET_MODE; ``broadcast_commands``: whether a
    command to target system 0 is executed; ``renamed``: parameters by their 2025-03 name -> (this build's name,
    its MAV_PARAM_TYPE)."""

    name: str
    offboard_loss_mode: Mode
    mode_acks: int
    broadcast_commands: bool
    renamed: dict = field(default_factory=dict)

    def parameter(self, name: str, value, param_type: int) -> tuple[str, object, int]:
        """(name, value, type) of a 2025-03 parameter on this build (an integer type takes the value rounded)."""
        if name not in self.renamed:
            return name, value, param_type
        new, new_type = self.renamed[name]
        return new, (int(round(value)) if new_type == MAV_PARAM_TYPE_INT32 else float(value)), new_type


MAV_PARAM_TYPE_INT32 = mavlink2.MAV_PARAM_TYPE_INT32
TRAITS = {
    "2025-03": BuildTraits("2025-03", Mode.POSCTL, 1, False),
    # GNSS delays are per receiver there (SENS_GPS0_DELAY, SENS_GPS1_DELAY, INT32 ms; the SIH airframe sets both
    # to 0): companion.mocap.bridge.RENAMED.
    "2026-05": BuildTraits("2026-05", Mode.RTL, 2, True, dict(RENAMED)),
}


def build_name(build: str | None) -> str:
    """The build ``build`` names; None is the script's default (``PX4_SITL_BUILD``, else 2025-03)."""
    return build or os.environ.get("PX4_SITL_BUILD") or DEFAULT_BUILD


def traits(build: str | None) -> BuildTraits:
    return TRAITS[build_name(build)]


def build_missing(build: str) -> str | None:
    """One line saying why ``build`` cannot fly here (no script, or its archive is not beside it), else None."""
    script = px4_sitl_script()
    if script is None:
        return missing_reason()
    if not (script.parent / ARCHIVES[build]).is_file():
        return f"no PX4 build {build}: {ARCHIVES[build]} is not beside {script}"
    return None


SHARED_ONBOARD_REMOTE = 14549


def instance_ports(instance: int) -> dict[str, int]:
    """PX4's UDP ports of SITL instance ``instance`` (px4-rc.mavlink, SIH display).

    ``onboard_remote`` is where PX4 sends until it hears from someone: 14540+N, but 14549 for
    every instance above 9 (px4-rc.mavlink), so above 9 only a client that talks first gets it.
    """
    return {"onboard_local": 14580 + instance, "onboard_remote": 14540 + instance if instance <= 9 else 14549,
            "gcs_local": 18570 + instance, "payload_local": 14280 + instance, "payload_remote": 14030 + instance,
            "display_local": 19450 + instance, "display_remote": 19410 + instance}


def _ports_free(instance: int) -> bool:
    ports = instance_ports(instance)
    if instance > 9:
        del ports["onboard_remote"]   # shared by every instance above 9; nobody binds it here
    for port in ports.values():
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(("0.0.0.0", port))
        except OSError:
            return False
        finally:
            sock.close()
    return True


LOAD_BUDGET_ENV = "PX4_SITL_LOAD_BUDGET"
LOAD_BUDGET = 7          # units of load of all PX4 instances at once on this machine: one unit is a PX4 at -s 1


class LoadSlots:
    """Slots of the machine-wide PX4 load budget, held from a PX4's boot to its stop (file locks in LOCK_DIR,
    so that every process of a test session shares them).

    PX4 SITL runs its threads at SCHED_FIFO up to priority 99 when it may (as root): more instances than the
    cores can carry starve every normal process, the companions under test among them, and real-time flights
    tilt. A PX4 at ``-s N`` takes N units (rounded up); the budget is ``PX4_SITL_LOAD_BUDGET`` (default
    LOAD_BUDGET), and a PX4 waits for its units, all or none, so no two waiters hold parts of each other's.
    """

    def __init__(self, units: float, timeout: float = 1800.0):
        budget = int(os.environ.get(LOAD_BUDGET_ENV, LOAD_BUDGET))
        self.units = max(1, min(budget, math.ceil(units - 1e-9)))
        self._handles: list = []
        LOCK_DIR.mkdir(parents=True, exist_ok=True)
        deadline = time.monotonic() + timeout
        while not self._take(budget):
            if time.monotonic() > deadline:
                raise RuntimeError(f"no {self.units} of {budget} PX4 load units came free in {timeout:g} s")
            time.sleep(0.2)

    def _take(self, budget: int) -> bool:
        for slot in range(budget):
            handle = open(LOCK_DIR / f"load-{slot}.lock", "w")
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                handle.close()
                continue
            self._handles.append(handle)
            if len(self._handles) == self.units:
                return True
        self.release()
        return False

    def release(self) -> None:
        for handle in self._handles:
            handle.close()
        self._handles = []


# The companions under test and the harness's own threads (SIH's truth, the mocap feed, the GCS) run at
# SCHED_FIFO below PX4's threads (its control 99, its MAVLink 50) where PX4's do, so that no normal-priority
# process on a shared test machine delays them: on a vehicle the companion has its own processor.
COMPANION_PRIORITY = 35
HARNESS_PRIORITY = 30


def realtime_permitted(priority: int = COMPANION_PRIORITY) -> bool:
    """True if this process may run threads at SCHED_FIFO ``priority`` (root, as PX4 SITL then does, or an
    RLIMIT_RTPRIO that high)."""
    import resource
    return hasattr(os, "sched_setscheduler") and (
        os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= priority)


def companion_realtime_args() -> tuple[str, ...]:
    """The companion's ``--realtime`` for a flight under test, where permitted (else none)."""
    return ("--realtime", str(COMPANION_PRIORITY)) if realtime_permitted() else ()


def harness_thread_realtime() -> None:
    """Move the calling thread to SCHED_FIFO HARNESS_PRIORITY where permitted; else leave it as it is."""
    if realtime_permitted(HARNESS_PRIORITY):
        set_realtime(HARNESS_PRIORITY)


def reserve_instance(first: int = 20, last: int = 99):
    """(instance, lock file handle) of a free instance in [first, last]; keep the handle while it runs."""
    LOCK_DIR.mkdir(parents=True, exist_ok=True)
    for instance in range(first, last + 1):
        handle = open(LOCK_DIR / f"{instance}.lock", "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        if _ports_free(instance):
            return instance, handle
        handle.close()
    raise RuntimeError(f"no free PX4 SITL instance in [{first}, {last}]")


@dataclass
class Px4Sitl:
    """One running PX4 SITL: its instance, process id and working directory (parameters, px4.log)."""

    instance: int
    pid: int
    workdir: Path
    script: Path
    speed: float = 1.0
    model: str = "sihsim_quadx"
    _lock: object = field(default=None, repr=False)
    build: str | None = None
    zenoh_port: int | None = None       # the port of its Zenoh client's locator, once enable_zenoh has set one
    _load: LoadSlots | None = field(default=None, repr=False)
    demotions: list = field(default_factory=list)   # sched_guard.Demotion of its threads, once it has stopped
    booted: float = field(default_factory=time.time)   # unix s

    @property
    def ports(self) -> dict[str, int]:
        return instance_ports(self.instance)

    @property
    def sysid(self) -> int:
        return self.instance + 1

    @property
    def gcs_address(self) -> tuple[str, int]:
        """Where a ground station sends to reach PX4's GCS link (from any local port)."""
        return "127.0.0.1", self.ports["gcs_local"]

    @property
    def connect(self) -> str:
        """The companion's connection string for PX4's onboard link.

        udpout to PX4's port: the companion's first heartbeat makes PX4 send the link's traffic
        to the companion's socket (PX4 latches a UDP link onto the first sender), whatever
        ``onboard_remote`` is.
        """
        return f"udpout:127.0.0.1:{self.ports['onboard_local']}"

    @property
    def log_text(self) -> str:
        path = self.workdir / "px4.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def running(self) -> bool:
        """True while this instance's PX4 runs (a process that took over its pid since does not count)."""
        if not self.pid:
            return False
        try:
            cmdline = Path(f"/proc/{self.pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            return False
        return str(self.workdir).encode() in cmdline

    def stop(self) -> None:
        """Stop PX4 (SIGTERM, then SIGKILL) and release the instance; the workdir stays."""
        self._kill()
        if self._lock is not None:
            self._lock.close()
            self._lock = None
        if self._load is not None:
            self._load.release()
            self._load = None

    def _kill(self) -> None:
        """Stop this instance's PX4 if it still runs. A PX4 killed earlier (a test's SIGKILL) may have left
        its pid to another process by now: the machine recycles pids (32768), and on the busy test machine
        a stop by a stale pid once ended another worker's PX4 mid-flight."""
        if self.pid:
            self.demotions += sched_guard.events(self.pid, since=self.booted)
        if self.pid and self.running():
            try:
                subprocess.run([str(self.script), "stop", str(self.pid)], check=False, timeout=30,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            except subprocess.TimeoutExpired:
                os.kill(self.pid, signal.SIGKILL)
        self.pid = 0

    def restart(self, timeout: float = 60.0) -> None:
        """Reboot: stop PX4 and boot it again in the same workdir and instance, which stays reserved.

        PX4 reads ``parameters.bson`` of the workdir at boot, so saved parameters survive; the
        previous boot's log moves to ``px4.log.1``.
        """
        self._kill()
        log = self.workdir / "px4.log"
        if log.exists():
            log.replace(self.workdir / "px4.log.1")
        self.booted = time.time()
        self.pid = _boot(self.script, self.instance, self.workdir, self.speed, self.model, timeout, self.build)[0]


def start_px4(instance: int | None = None, workdir: Path | None = None, speed: float | None = None,
              model: str = "sihsim_quadx", script: Path | None = None, timeout: float = 60.0,
              build: str | None = None, load: float | None = None) -> Px4Sitl:
    """Boot PX4 SITL (fresh parameters unless ``workdir`` holds some) and return once it is up.

    ``build``: the PX4 build (``-b BUILD`` of the script: ``2025-03``, ``2026-05``); None is the script's default.
    ``load``: the units of ``LoadSlots`` it waits for and holds until ``stop`` (default: its speed factor).
    """
    script = script or px4_sitl_script()
    if script is None:
        raise RuntimeError(missing_reason())
    slots = LoadSlots(load if load is not None else float(speed or 1.0))
    sched_guard.ensure_running()
    lock = None
    try:
        if instance is None:
            instance, lock = reserve_instance()
        pid, work = _boot(script, instance, workdir, float(speed or 1.0), model, timeout, build)
    except RuntimeError:
        if lock is not None:
            lock.close()
        slots.release()
        raise
    return Px4Sitl(instance, pid, work, script, float(speed or 1.0), model, lock, build, _load=slots)


def _boot(script: Path, instance: int, workdir: Path | None, speed: float, model: str,
          timeout: float, build: str | None = None) -> tuple[int, Path]:
    """(pid, workdir) of a PX4 booted by ``px4-sitl start``; RuntimeError with one line if it fails."""
    cmd = [str(script), "start", "-i", str(instance), "-m", model]
    if build is not None:
        cmd += ["-b", build]
    if workdir is not None:
        cmd += ["-w", str(workdir)]
    if speed != 1.0:
        cmd += ["-s", repr(float(speed))]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"PX4 SITL instance {instance} did not boot within {timeout:g} s") from None
    if done.returncode != 0 or not done.stdout.strip():
        raise RuntimeError(f"PX4 SITL instance {instance} failed to start: "
                           f"{(done.stderr or done.stdout).strip().splitlines()[-1:] or '?'}")
    pid, work = done.stdout.split()[:2]
    return int(pid), Path(work)


def geodetic_to_ned(lat_deg, lon_deg, alt_m, lat0_deg: float, lon0_deg: float, alt0_m: float) -> np.ndarray:
    """NED position [m] of WGS-84 points relative to a geodetic origin (exact, via ECEF)."""
    def ecef(lat, lon, alt):
        lat, lon = np.radians(lat), np.radians(lon)
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        return np.stack([(n + alt) * np.cos(lat) * np.cos(lon), (n + alt) * np.cos(lat) * np.sin(lon),
                         (n * (1.0 - WGS84_E2) + alt) * np.sin(lat)], axis=-1)
    d = ecef(np.asarray(lat_deg, float), np.asarray(lon_deg, float), np.asarray(alt_m, float)) - ecef(
        lat0_deg, lon0_deg, alt0_m)
    la, lo = math.radians(lat0_deg), math.radians(lon0_deg)
    rot = np.array([[-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)],
                    [-math.sin(lo), math.cos(lo), 0.0],
                    [-math.cos(la) * math.cos(lo), -math.cos(la) * math.sin(lo), -math.sin(la)]])
    return d @ rot.T


@dataclass
class TruthTrace:
    """SIH's ground truth as arrays: wall time of receipt [unix s], NED position [m] relative to the
    first sample, NED velocity [m/s], attitude quaternion w-x-y-z (body FRD -> NED), body rates [rad/s],
    and the message's own ``time_usec`` (0 from PX4; the mock's simulation time)."""

    time: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    origin: tuple[float, float, float]
    time_usec: np.ndarray = None

    def __len__(self) -> int:
        return self.time.size


class TruthSample(NamedTuple):
    """One HIL_STATE_QUATERNION of SIH: wall time of receipt [unix s], WGS-84 latitude and longitude
    [deg] (1e-7 deg resolution: 1.1 cm north), altitude [m AMSL], NED velocity [m/s] (1 cm/s
    resolution), attitude quaternion w-x-y-z (body FRD -> NED), body rates [rad/s], and the message's
    own ``time_usec`` (0 from PX4; the mock's simulation time)."""

    time: float
    lat: float
    lon: float
    alt: float
    vn: float
    ve: float
    vd: float
    qw: float
    qx: float
    qy: float
    qz: float
    p: float
    q: float
    r: float
    time_usec: float


class _SocketWriter:
    """File-like ``write`` that sends each MAVLink packet as one datagram to ``address``."""

    def __init__(self, sock: socket.socket, address: tuple[str, int]):
        self.sock, self.address = sock, address

    def write(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.address)
        except OSError:
            pass


class TruthRecorder:
    """Records SIH's HIL_STATE_QUATERNION (``time_usec`` 0) on the display port, in a thread.

    PX4 streams it at 25 Hz. ``rate_hz`` (with a ``Px4Sitl``) asks PX4 for another rate with
    SET_MESSAGE_INTERVAL on the display link, sent from the recorder's own socket before
    anything else, which also keeps the link's traffic on that socket (PX4 latches a UDP link
    onto the first sender). ``on_sample(TruthSample)`` is called in the recorder's thread for
    every sample, as it arrives.
    """

    RATE_RETRY_S = 0.5

    def __init__(self, px4_or_port, host: str = "127.0.0.1", rate_hz: float | None = None,
                 on_sample: Callable[[TruthSample], None] | None = None):
        port = px4_or_port if isinstance(px4_or_port, int) else px4_or_port.ports["display_remote"]
        if rate_hz is not None and isinstance(px4_or_port, int):
            raise ValueError("rate_hz needs the Px4Sitl (its system id and display port), not a port number")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.port = self.sock.getsockname()[1]       # the bound port (port 0 picks a free one)
        self.sock.settimeout(0.05)
        self.on_sample = on_sample
        self.callback_errors = 0
        self.rate_hz = rate_hz
        self.rate_result: int | None = None          # MAV_RESULT of the rate request, once acked
        self._rate_acked = threading.Event()
        self._encoder = None
        if rate_hz is not None:
            writer = _SocketWriter(self.sock, ("127.0.0.1", px4_or_port.ports["display_local"]))
            self._encoder = mavlink2.MAVLink(writer, srcSystem=255, srcComponent=190)
            self._target = px4_or_port.sysid
        self._rows: list[TruthSample] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"sih-truth-{port}", daemon=True)

    def __enter__(self) -> TruthRecorder:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def __len__(self) -> int:
        return len(self._rows)

    def start(self) -> None:
        self._request_rate()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.sock.close()

    def wait_rate(self, timeout: float = 5.0) -> bool:
        """True once PX4 has accepted the ``rate_hz`` request (False on timeout or refusal)."""
        return self._rate_acked.wait(timeout) and self.rate_result == mavlink2.MAV_RESULT_ACCEPTED

    def _request_rate(self) -> None:
        if self._encoder is not None:
            self._encoder.command_long_send(self._target, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 1e6 / self.rate_hz,
                                            0, 0, 0, 0, 0)

    def _run(self) -> None:
        harness_thread_realtime()                    # stamps on receipt: no other process may delay them
        parser, decoder = codec.Parser(), codec.Decoder()
        next_request = time.monotonic() + self.RATE_RETRY_S
        while not self._stop.is_set():
            if self._encoder is not None and not self._rate_acked.is_set() and time.monotonic() > next_request:
                self._request_rate()
                next_request = time.monotonic() + self.RATE_RETRY_S
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            now = time.time()
            for msg_id, frame, header in parser.feed(data):
                msg = decoder.decode(msg_id, frame, header)
                if msg is None:
                    continue
                if msg_id == mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
                    sample = TruthSample(now, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, msg.vx * 1e-2,
                                         msg.vy * 1e-2, msg.vz * 1e-2, *msg.attitude_quaternion, msg.rollspeed,
                                         msg.pitchspeed, msg.yawspeed, msg.time_usec)
                    self._rows.append(sample)
                    if self.on_sample is not None:
                        try:
                            self.on_sample(sample)
                        except Exception:  # a consumer's fault must not stop the recording
                            self.callback_errors += 1
                elif (msg_id == mavlink2.MAVLINK_MSG_ID_COMMAND_ACK
                      and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL):
                    self.rate_result = msg.result
                    self._rate_acked.set()

    def trace(self, origin: tuple[float, float, float] | None = None) -> TruthTrace:
        """Everything recorded so far; positions relative to ``origin`` (lat, lon, alt) or the first sample."""
        rows = np.array(list(self._rows), dtype=float).reshape(-1, 15)   # a snapshot: the thread appends
        if origin is None:
            origin = tuple(rows[0, 1:4]) if len(rows) else (0.0, 0.0, 0.0)
        pos = geodetic_to_ned(rows[:, 1], rows[:, 2], rows[:, 3], *origin) if len(rows) else np.zeros((0, 3))
        return TruthTrace(rows[:, 0], pos, rows[:, 4:7], rows[:, 7:11], rows[:, 11:14], origin, rows[:, 14])


# -- setups: how PX4's estimator is fed during a flight (tools/px4_flight) -------------------------
class Setup:
    """How PX4's estimator is fed during a flight; the base class is PX4's default (GPS-grade EKF2).

    ``truth_rate_hz``: the rate to ask SIH's truth at (None: PX4's 25 Hz); ``companion_config``: the
    companion's --config for flights in the setup that name none (None: config/companion.toml)."""

    name = "gps"
    truth_rate_hz: float | None = None
    companion_config = None
    companion_args: tuple[str, ...] = ()        # more options for the companion's command line

    def prepare(self, px4: Px4Sitl) -> Px4Sitl:
        """Configure the freshly booted PX4 (parameters, reboot); returns the PX4 to fly."""
        return px4

    def start(self, px4: Px4Sitl, truth: TruthRecorder) -> None:
        """Start whatever feeds the estimator during the flight."""

    def stop(self) -> None:
        """Stop it (always called, also after a failure)."""

    def report(self) -> dict:
        """What the setup did, for the flight's record (JSON-able)."""
        return {}

    def connect(self, px4: Px4Sitl) -> str:
        """The companion's --connect for the flight."""
        return px4.connect

    def arguments(self, px4: Px4Sitl) -> tuple[str, ...]:
        """More options for the companion's command line (``companion_args`` by default)."""
        return tuple(self.companion_args)

    def cut_link(self) -> None:
        """Cut the link between PX4 and the companion (the ``cut_link`` action), where the setup can."""

    def pids(self) -> tuple[int, ...]:
        """The processes of its own that carry the flight's traffic (watched for starvation like the companion)."""
        return ()


class GpsSetup(Setup):
    """PX4 SIH as it boots: EKF2 on simulated IMU, baro, magnetometer and GPS (20-40 cm from truth)."""


# -- the Zenoh bridge of the 2026-05 build -----------------------------------------------------------
ZENOH_BUILD = "2026-05"
ZENOH_PORT_BASE = 7450
ZENOH_PUBLISHERS = ("vehicle_angular_velocity", "actuator_motors")
TORQUE_OFFBOARD_LOSS_S = 0.5     # s, COM_OF_LOSS_T for the torque level (PX4 holds the last torque that long)


def zenoh_port(instance: int) -> int:
    """The TCP port PX4 instance ``instance`` connects its Zenoh client to: 7450+N (7447, Zenoh's and PX4's
    default, stays free for an instance left at its default locator); the instances of ``reserve_instance``
    (20-99) get 7470-7549."""
    return ZENOH_PORT_BASE + instance


def px4_command(px4: Px4Sitl, module: str, *args: str, timeout: float = 10.0) -> str:
    """Run PX4 shell command ``module args`` on the running instance (its ``bin/px4-MODULE --instance N``
    client); returns what the client printed. RuntimeError with one line if it cannot run."""
    build = ["-b", px4.build] if px4.build else []
    root = subprocess.run([str(px4.script), "root", *build], capture_output=True, text=True, timeout=120,
                          check=False).stdout.strip()
    client = Path(root) / "bin" / f"px4-{module}"
    if not client.exists():
        raise RuntimeError(f"PX4 build at {root or '?'} has no shell command {module!r}")
    try:
        done = subprocess.run([str(client), "--instance", str(px4.instance), *args], capture_output=True,
                              text=True, timeout=timeout, cwd=px4.workdir, check=False)
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"PX4 command '{module} {' '.join(args)}' did not return within {timeout:g} s") from None
    return done.stdout + done.stderr


def zenoh_publications(workdir: Path) -> list[str]:
    """The uORB topics PX4's Zenoh bridge publishes by ``WORKDIR/zenoh/pub.csv`` (topic;uorb;instance[;options])."""
    path = Path(workdir) / "zenoh" / "pub.csv"
    if not path.exists():
        return []
    return [fields[1] for fields in (line.split(";") for line in path.read_text().splitlines()) if len(fields) >= 2]


def enable_zenoh(px4: Px4Sitl, port: int | None = None, publishers: tuple[str, ...] = ZENOH_PUBLISHERS) -> int:
    """Switch on PX4's Zenoh bridge on a running 2026-05 instance; returns the port it connects to.

    PX4 shell commands: ``param set ZENOH_ENABLE 1`` + ``param save`` (so a reboot in the workdir starts it),
    ``zenoh config net client tcp/127.0.0.1:PORT`` (WORKDIR/zenoh/net.txt), ``zenoh config add publisher
    /fmu/out/TOPIC TOPIC`` for each of ``publishers`` not yet in WORKDIR/zenoh/pub.csv, then ``zenoh stop`` and
    ``zenoh start``: the bridge reads its files when it starts, no reboot is needed. This build ignores the
    per-publisher options of pub.csv (the global ZENOH_PUB_* parameters apply) and lists ``zenoh config delete``d
    entries as blank lines that it then reports as parse errors, so entries are only ever added.
    """
    port = zenoh_port(px4.instance) if port is None else int(port)
    px4_command(px4, "param", "set", "ZENOH_ENABLE", "1")
    px4_command(px4, "param", "save")
    px4_command(px4, "zenoh", "config", "net", "client", f"tcp/127.0.0.1:{port}")
    for topic in publishers:
        if topic not in zenoh_publications(px4.workdir):
            px4_command(px4, "zenoh", "config", "add", "publisher", f"/fmu/out/{topic}", topic)
        if topic not in zenoh_publications(px4.workdir):
            raise RuntimeError(f"PX4 did not add uORB topic {topic!r} to its Zenoh publishers "
                               f"({px4.workdir / 'zenoh' / 'pub.csv'})")
    px4_command(px4, "zenoh", "stop")
    px4_command(px4, "zenoh", "start")
    px4.zenoh_port = port
    return port


def start_px4_zenoh(instance: int | None = None, port: int | None = None,
                    publishers: tuple[str, ...] = ZENOH_PUBLISHERS, **kwargs) -> Px4Sitl:
    """Boot a 2026-05 PX4 (``start_px4``'s arguments) with its Zenoh bridge on ``tcp/127.0.0.1:PORT``
    (``zenoh_port(instance)`` by default) publishing ``publishers`` beside its defaults. PX4 is a Zenoh client:
    it opens its session when the listener (a router ``Bus``) is there, retrying every 5 s after the bridge
    starts. A router that goes away is found again no sooner than about 15 s after it went, then within
    about 1 s of its return (measured on this build)."""
    px4 = start_px4(instance, build=ZENOH_BUILD, **kwargs)
    try:
        enable_zenoh(px4, port, publishers)
    except (RuntimeError, OSError):
        px4.stop()
        raise
    return px4


def start_zenoh_router(locator: str, timeout: float = 30.0) -> subprocess.Popen:
    """``python -m tools.zenoh_router LOCATOR`` at COMPANION_PRIORITY where permitted, once it listens (the
    setpoints of a flight through it pass its threads); RuntimeError with its output if it does not."""
    import sys

    from tools.zenoh_router import READY
    realtime = ("--realtime", str(COMPANION_PRIORITY)) if realtime_permitted() else ()
    proc = subprocess.Popen([sys.executable, "-m", "tools.zenoh_router", locator, *realtime], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    ready = threading.Event()
    said: list[str] = []

    def read():
        for line in proc.stdout:
            said.append(line.strip())
            if line.startswith(READY):
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    if not ready.wait(timeout):
        proc.kill()
        proc.wait()
        raise RuntimeError(f"the Zenoh router on {locator} did not listen within {timeout:g} s: {' '.join(said)}")
    return proc


class ZenohSetup(Setup):
    """Another setup (default: PX4 SIH as it boots, GPS-grade EKF2) with PX4's Zenoh bridge on (``enable_zenoh``
    after the base setup's ``prepare``): the companion flies through the bridge and reads PX4's actuator
    parameters over the onboard MAVLink link. ``offboard_loss`` [s] sets COM_OF_LOSS_T (None: PX4's 1 s)."""

    name = "zenoh"

    def __init__(self, base: Setup | None = None, port: int | None = None,
                 publishers: tuple[str, ...] = ZENOH_PUBLISHERS, router: bool = False,
                 offboard_loss: float | None = None):
        self.base = base if base is not None else GpsSetup()
        self.port, self.publishers = port, tuple(publishers)
        self.router = router            # a router process of the setup's own that PX4 and the companion join
        self.offboard_loss = offboard_loss
        self.router_process: subprocess.Popen | None = None
        self.name = "zenoh" if self.base.name == "gps" else f"zenoh_{self.base.name}"
        self.truth_rate_hz = self.base.truth_rate_hz
        self.companion_config = self.base.companion_config

    def prepare(self, px4: Px4Sitl) -> Px4Sitl:
        px4 = self.base.prepare(px4)
        if self.offboard_loss is not None:
            px4_command(px4, "param", "set", "COM_OF_LOSS_T", f"{self.offboard_loss:g}")
        self.port = enable_zenoh(px4, self.port, self.publishers)
        return px4

    def start(self, px4: Px4Sitl, truth: TruthRecorder) -> None:
        self.base.start(px4, truth)
        if self.router:
            self.router_process = start_zenoh_router(f"tcp/127.0.0.1:{self.port}")

    def cut_link(self) -> None:
        """Kill the setup's router: PX4 and the companion lose each other at once."""
        if self.router_process is not None and self.router_process.poll() is None:
            self.router_process.kill()
            self.router_process.wait()

    def stop(self) -> None:
        self.cut_link()
        self.base.stop()

    def pids(self) -> tuple[int, ...]:
        return (self.router_process.pid,) if self.router_process is not None else ()

    def connect(self, px4: Px4Sitl) -> str:
        return f"zenoh{'+client' if self.router else ''}:tcp/127.0.0.1:{self.port}"

    def arguments(self, px4: Px4Sitl) -> tuple[str, ...]:
        return (*self.base.arguments(px4), "--parameters", px4.connect)

    def report(self) -> dict:
        return {**self.base.report(), "zenoh_locator": f"tcp/127.0.0.1:{self.port}",
                "zenoh_publishers_added": list(self.publishers), "com_of_loss_t": self.offboard_loss}
