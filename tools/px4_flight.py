"""Fly the companion against a fresh real PX4 SITL (SIH), with SIH's ground truth recorded beside its log.

    flight = fly_px4(FlightSpec("circle", controller="cascade"))      # PX4 is always stopped
    flights = fly_many([FlightSpec("circle"), FlightSpec("figure8")], concurrency=6)

Each flight boots its own PX4 (``tools/px4_sitl.start_px4``, a free instance), records SIH's truth
(``TruthRecorder``) and runs ``companion`` as a subprocess on PX4's onboard link. ``speed``
is PX4's speed factor (``px4-sitl -s``; the companion flies with ``--speed`` the same): the spec's
durations (``action_delay``, ``tail``) are PX4's seconds, waited on the wall clock divided by it. ``action``
disturbs the flight once the companion prints ``phase: mission`` (plus ``action_delay`` s):
"sigint", "sigkill" or "gcs_posctl" (a ground station on PX4's GCS link switches to Position).
A ``Gcs`` on PX4's GCS link records PX4's heartbeats whenever ``gcs`` is set (always for actions).

Setups (``setup=``) say how PX4's estimator is fed: "gps" is PX4's default GPS-grade EKF2.
Another setup (e.g. a mocap-grade one: external-vision ODOMETRY to EKF2) is a ``Setup`` subclass
registered in ``SETUPS``: ``prepare`` may set parameters and reboot PX4 in its workdir, ``start``
runs what feeds the estimator during the flight (it may listen to SIH's truth through
``TruthRecorder.on_sample``), ``stop`` ends it.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent

from tools import sched_guard  # noqa: E402
from tools.px4_mocap import MocapSetup  # noqa: E402
from tools.px4_sitl import (  # noqa: E402
    TORQUE_OFFBOARD_LOSS_S,
    GpsSetup,
    Px4Sitl,
    Setup,
    TruthRecorder,
    TruthTrace,
    ZenohSetup,
    companion_realtime_args,
    harness_thread_realtime,
    start_px4,
)

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

ACTIONS = ("sigint", "sigkill", "gcs_posctl", "cut_link")
POSCTL_MAIN_MODE = 3
KILL_WAIT_S = 30.0        # for a companion to go after SIGKILL (a starved process only dies once it runs)
MSG_HEARTBEAT = 0


class SignedSetup(GpsSetup):
    """PX4's default estimator on a vehicle that signs: a fresh key, set with ``companion-signing setup``
    before the flight (PX4 of 2026 and later). The companion flies with that key (``companion_key``
    "vehicle"), with none ("none") or with another one ("other"). ``lag_s`` sets PX4's signing clock that far
    behind the wall clock, as an idle PX4's is (its clock counts frames, not time)."""

    name = "signed"

    def __init__(self, companion_key: str = "vehicle", lag_s: float = 0.0):
        if companion_key not in ("vehicle", "none", "other"):
            raise ValueError(f"companion_key must be vehicle, none or other, got {companion_key!r}")
        self.companion_key = companion_key
        self.lag_s = lag_s
        self.key_path: Path | None = None
        self.companion_args: tuple[str, ...] = ()
        self.provisioned: int | None = None

    def prepare(self, px4: Px4Sitl) -> Px4Sitl:
        from companion.mavlink.signing import provision, write_new_key
        self.key_path = write_new_key(px4.workdir / "companion-signing.key")
        # Through PX4's GCS link: its onboard UDP link answers only the first address it heard, which must
        # be the companion's. PX4 keeps one key for all its links.
        from companion.mavlink.codec import signing_timestamp
        initial = signing_timestamp(time.time() - self.lag_s) if self.lag_s else None
        self.provisioned = provision(f"udpout:{px4.gcs_address[0]}:{px4.gcs_address[1]}", str(self.key_path),
                                     initial_timestamp=initial)
        if self.provisioned != 0:
            raise RuntimeError("companion-signing setup failed on a fresh PX4")
        if self.companion_key == "vehicle":
            self.companion_args = ("--signing-key", str(self.key_path))
        elif self.companion_key == "other":
            self.companion_args = ("--signing-key", str(write_new_key(px4.workdir / "other.key")))
        return px4

    def report(self) -> dict:
        return {"key": str(self.key_path), "provisioned": self.provisioned, "companion_key": self.companion_key}


SETUPS = {"gps": GpsSetup, "mocap": MocapSetup, "signed": SignedSetup,
          "signed_without_key": lambda: SignedSetup("none"), "signed_other_key": lambda: SignedSetup("other"),
          "signed_lagging": lambda: SignedSetup("vehicle", lag_s=120.0),
          "zenoh": ZenohSetup, "zenoh_mocap": lambda: ZenohSetup(MocapSetup()),
          "zenoh_router": lambda: ZenohSetup(router=True, offboard_loss=TORQUE_OFFBOARD_LOSS_S),
          "zenoh_short_loss": lambda: ZenohSetup(offboard_loss=TORQUE_OFFBOARD_LOSS_S)}


def make_setup(name: str) -> Setup:
    if name in SETUPS:
        return SETUPS[name]()
    raise ValueError(f"setup must be one of {', '.join(SETUPS)}, got {name!r}")


# -- a ground station on PX4's GCS link -----------------------------------------------------------
class Gcs:
    """A ground station on PX4's GCS link (from an ephemeral port): heartbeats at 1 Hz, records PX4's
    heartbeats as (wall time [unix s], base_mode, custom_mode), sends mode changes. With ``sticks`` it
    streams MANUAL_CONTROL with centred sticks at 10 Hz, as QGroundControl with a joystick does: PX4
    offers Position to an operator only with a manual control input (SITL has COM_RC_IN_MODE 1)."""

    def __init__(self, px4: Px4Sitl, sysid: int = 255, compid: int = 190, sticks: bool = False, speed: float = 1.0):
        self.px4 = px4
        self.address = px4.gcs_address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.mav = mavlink2.MAVLink(None, sysid, compid)
        self.mav.robust_parsing = True
        self.heartbeats: list[tuple[float, int, int]] = []
        self.sticks = sticks
        self.period = 1.0 / speed                # 1 Hz and 10 Hz in PX4's time (its speed factor)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"gcs-{px4.instance}", daemon=True)
        self._thread.start()

    def _send(self, msg) -> None:
        try:
            self.sock.sendto(msg.pack(self.mav), self.address)
        except OSError:
            pass

    def _run(self) -> None:
        harness_thread_realtime()
        next_hb = next_sticks = 0.0
        while not self._stop.is_set():
            now = time.time()
            if now >= next_hb:
                self._send(self.mav.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                                     mavlink2.MAV_STATE_ACTIVE))
                next_hb = now + self.period
            if self.sticks and now >= next_sticks:
                # x, y, r centred (0), throttle z centred (500 of 0..1000: hold altitude in Position).
                self._send(self.mav.manual_control_encode(self.px4.sysid, 0, 0, 500, 0, 0))
                next_sticks = now + 0.1 * self.period
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            # Only heartbeats are decoded: PX4's GCS link streams ~400 messages/s.
            if len(data) < 12 or data[0] != 0xFD or int.from_bytes(data[7:10], "little") != MSG_HEARTBEAT:
                continue
            for msg in self.mav.parse_buffer(data) or ():
                if msg.get_msgId() == MSG_HEARTBEAT and msg.get_srcComponent() == 1:
                    self.heartbeats.append((time.time(), msg.base_mode, msg.custom_mode))

    def set_mode(self, main: int, sub: int = 0) -> None:
        """DO_SET_MODE (custom main/sub mode) to PX4, as QGroundControl sends it."""
        self._send(self.mav.command_long_encode(self.px4.sysid, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0,
                                                mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0))

    def first_in_mode(self, main: int, after: float = 0.0) -> float | None:
        """Wall time of the first heartbeat after ``after`` showing PX4 main mode ``main``."""
        for t, _, custom in self.heartbeats:
            if t >= after and (custom >> 16) & 0xFF == main:
                return t
        return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


# -- one flight --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FlightSpec:
    """One companion flight on a fresh PX4: mission, flyer (``--controller``), setup, extras."""

    mission: str
    controller: str = "msmc"
    setup: str = "gps"
    companion_args: tuple[str, ...] = ()
    action: str | None = None          # one of ACTIONS, once "phase: mission" is printed
    action_delay: float = 3.0          # s after "phase: mission"
    tail: float = 2.0                  # s PX4 runs on after the companion ended (PX4's own reaction)
    gcs: bool = False
    timeout: float = 240.0
    name: str = ""
    build: str | None = None           # the PX4 build (px4-sitl -b); None: the script's default
    speed: float = 1.0                 # PX4's speed factor (px4-sitl -s) and the companion's --speed

    @property
    def label(self) -> str:
        return self.name or f"{self.mission}/{self.controller}" + (f"/{self.action}" if self.action else "")

    @property
    def load(self) -> float:
        """Units of the machine's PX4 load budget (``tools.px4_sitl.LoadSlots``): PX4's speed factor, twice that
        through the Zenoh bridge, where the companion runs at 250 Hz (12 % of a core in real time, about what
        PX4 and its bridge take)."""
        return 2.0 * self.speed if self.setup.startswith("zenoh") else self.speed

    @property
    def companion_speed(self) -> tuple[str, ...]:
        return ("--speed", f"{self.speed:g}") if self.speed != 1.0 else ()


@dataclass
class Px4Flight:
    """What one flight left: the companion's exit code, output and log, SIH's truth, PX4's log."""

    spec: FlightSpec
    returncode: int | None
    stdout: str
    stderr: str
    log_path: Path | None
    truth: TruthTrace | None
    px4_log: str
    instance: int
    wall_time: float
    lines: list[tuple[float, str]] = field(default_factory=list)   # (wall time [unix s], stdout line)
    action_time: float | None = None     # wall time [unix s] the action was taken
    exit_time: float | None = None       # wall time [unix s] the companion ended
    gcs_heartbeats: list = field(default_factory=list)
    setup_report: dict = field(default_factory=dict)
    error: str = ""
    reflown: str = ""                    # why this is a second flight of its spec (``simulator_fault``)
    px4_demotions: list[str] = field(default_factory=list)   # PX4 threads the guard moved (tools.sched_guard)
    starved: list[str] = field(default_factory=list)   # the companion's waits for a CPU in flight (tools.sched_guard)

    def line_time(self, needle: str) -> float | None:
        """Wall time of the first stdout line containing ``needle``."""
        return next((t for t, line in self.lines if needle in line), None)


def _companion_command(spec: FlightSpec, px4: Px4Sitl, log_dir: Path, setup: Setup) -> list[str]:
    config = [] if "--config" in spec.companion_args or setup.companion_config is None else \
        ["--config", str(setup.companion_config)]
    return [sys.executable, "-m", "companion.flight.cli", "--connect", setup.connect(px4), "--yes", "--mission",
            spec.mission, "--controller", spec.controller, "--log-dir", str(log_dir), *spec.companion_speed, *config,
            *companion_realtime_args(), *setup.arguments(px4), *spec.companion_args]


def fly_px4(spec: FlightSpec, log_dir: Path | None = None, keep_px4_workdir: bool = False,
            setup: Setup | None = None) -> Px4Flight:
    """Fly ``spec`` on a fresh PX4 and return the outcome; PX4, truth and helpers are always stopped.
    ``setup`` replaces the one ``spec.setup`` names (e.g. one configured otherwise)."""
    if spec.action is not None and spec.action not in ACTIONS:
        raise ValueError(f"action must be one of {', '.join(ACTIONS)}, got {spec.action!r}")
    log_dir = Path(log_dir or tempfile.mkdtemp(prefix="px4_flight_"))
    log_dir.mkdir(parents=True, exist_ok=True)
    setup = setup or make_setup(spec.setup)
    t0 = time.monotonic()
    px4 = truth = gcs = proc = None
    flight = Px4Flight(spec, None, "", "", None, None, "", -1, 0.0)
    try:
        px4 = start_px4(build=spec.build, speed=spec.speed, load=spec.load)
        flight.instance = px4.instance
        px4 = setup.prepare(px4)
        truth = TruthRecorder(px4, rate_hz=setup.truth_rate_hz)
        truth.start()
        setup.start(px4, truth)
        if spec.gcs or spec.action is not None:
            gcs = Gcs(px4, sticks=spec.action == "gcs_posctl", speed=spec.speed)
        proc = subprocess.Popen(_companion_command(spec, px4, log_dir, setup), cwd=REPO, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        reader = threading.Thread(target=_read_lines, args=(proc, flight, gcs, setup), daemon=True)
        reader.start()
        try:
            proc.wait(timeout=spec.timeout)
        except subprocess.TimeoutExpired:
            flight.error = f"companion did not finish within {spec.timeout:g} s"
            proc.kill()
            proc.wait(KILL_WAIT_S)
        flight.exit_time = time.time()
        reader.join(5.0)
        flight.starved = _starvations(flight, [proc.pid, *setup.pids()])
        flight.returncode = proc.returncode
        flight.stderr = proc.stderr.read() if proc.stderr else ""
        time.sleep(spec.tail / spec.speed)
    except Exception as exc:  # the outcome records it; PX4 is stopped below
        flight.error = flight.error or f"{type(exc).__name__}: {exc}"
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            try:
                proc.wait(KILL_WAIT_S)
            except subprocess.TimeoutExpired:
                flight.error = flight.error or f"companion still running {KILL_WAIT_S:g} s after SIGKILL"
        if gcs is not None:
            gcs.close()
            flight.gcs_heartbeats = list(gcs.heartbeats)
        setup.stop()
        flight.setup_report = setup.report()
        if truth is not None:
            truth.stop()
            flight.truth = truth.trace() if len(truth) else None
        if px4 is not None:
            px4.stop()
            flight.px4_log = px4.log_text
            flight.px4_demotions = [str(d) for d in px4.demotions]
            if not keep_px4_workdir:
                shutil.rmtree(px4.workdir, ignore_errors=True)
    flight.stdout = "".join(line for _, line in flight.lines)
    logs = sorted(log_dir.glob("*.tlog"))
    flight.log_path = logs[-1] if logs else None
    flight.wall_time = time.monotonic() - t0
    _save(flight, log_dir)
    return flight


def load_flight(log_dir: str | Path) -> Px4Flight:
    """A flight saved by ``fly_px4`` (its directory): spec, exit code, output, log, truth, PX4's log."""
    log_dir = Path(log_dir)
    meta = json.loads((log_dir / "flight.json").read_text())
    spec = FlightSpec(meta["mission"], meta["controller"], meta["setup"], action=meta["action"],
                      build=meta.get("build"), speed=meta.get("speed", 1.0))
    lines = []
    for raw in (log_dir / "companion.out").read_text().splitlines(keepends=True):
        stamp, _, text = raw.partition(" ")
        try:
            lines.append((float(stamp), text))
        except ValueError:
            break
    truth = load_truth(log_dir / "truth.npz") if (log_dir / "truth.npz").exists() else None
    flight = Px4Flight(spec, meta["returncode"], "".join(t for _, t in lines), "",
                       log_dir / meta["log"] if meta["log"] else None, truth, (log_dir / "px4.log").read_text(),
                       meta["instance"], meta["wall_time"], lines, meta["action_time"], meta["exit_time"],
                       error=meta["error"], reflown=meta.get("reflown", ""),
                       px4_demotions=meta.get("px4_demotions", []), starved=meta.get("starved", []))
    return flight


def _save(flight: Px4Flight, log_dir: Path) -> None:
    """Keep what the flight left beside its .tlog: the companion's output, PX4's log, SIH's truth."""
    (log_dir / "companion.out").write_text("".join(f"{t:.6f} {line}" for t, line in flight.lines) + flight.stderr)
    (log_dir / "px4.log").write_text(flight.px4_log)
    spec = flight.spec
    (log_dir / "flight.json").write_text(json.dumps({
        "mission": spec.mission, "controller": spec.controller, "setup": spec.setup, "action": spec.action,
        "build": spec.build, "speed": spec.speed,
        "returncode": flight.returncode, "error": flight.error, "instance": flight.instance,
        "action_time": flight.action_time, "exit_time": flight.exit_time, "wall_time": flight.wall_time,
        "setup_report": flight.setup_report, "log": flight.log_path.name if flight.log_path else None,
        "reflown": flight.reflown, "px4_demotions": flight.px4_demotions, "starved": flight.starved}, indent=1))
    if flight.truth is not None:
        tr = flight.truth
        np.savez(log_dir / "truth.npz", time=tr.time, position=tr.position, velocity=tr.velocity, q=tr.q,
                 omega=tr.omega, origin=np.array(tr.origin))


def load_truth(path: str | Path) -> TruthTrace:
    """A ``truth.npz`` written beside a flight's log."""
    d = np.load(path)
    return TruthTrace(d["time"], d["position"], d["velocity"], d["q"], d["omega"], tuple(d["origin"]))


def _read_lines(proc, flight: Px4Flight, gcs: Gcs | None, setup: Setup) -> None:
    """Collect the companion's stdout with wall stamps and take the spec's action when due."""
    spec = flight.spec
    timer = None
    harness_thread_realtime()                        # the lines' stamps time the spec's action
    for line in proc.stdout:
        flight.lines.append((time.time(), line))
        if spec.action is not None and timer is None and "phase: mission" in line:
            timer = threading.Timer(spec.action_delay / spec.speed, _act, args=(proc, flight, gcs, setup))
            timer.daemon = True
            timer.start()
    if timer is not None:
        timer.cancel()


def _act(proc, flight: Px4Flight, gcs: Gcs | None, setup: Setup) -> None:
    if proc.poll() is not None:
        return
    flight.action_time = time.time()
    action = flight.spec.action
    if action == "sigint":
        proc.send_signal(signal.SIGINT)
    elif action == "sigkill":
        proc.send_signal(signal.SIGKILL)
    elif action == "gcs_posctl" and gcs is not None:
        gcs.set_mode(POSCTL_MAIN_MODE)
    elif action == "cut_link":
        setup.cut_link()


SIMULATOR_FAULTS = ("No valid data from Baro", "No valid data from Compass")


def simulator_fault(flight: Px4Flight) -> str | None:
    """PX4's line saying that SITL's own simulated sensors stopped once the vehicle was armed, or None.

    SIH's baro and magnetometer simulation (with the battery's) fell silent in about 1 of 50 flights under
    load, on both builds and over both links; EKF2 then loses its height and heading and the vehicle goes where
    the estimate drifts. The companion has no part in it: it talks to PX4 only through MAVLink or Zenoh.
    """
    log = flight.px4_log
    armed = log.find("Armed by external command")
    if armed < 0:
        return None
    return next((line.strip() for line in log[armed:].splitlines() if any(f in line for f in SIMULATOR_FAULTS)),
                None)


def _starvations(flight: Px4Flight, pids: list[int]) -> list[str]:
    """The guard's records of ``pids`` waiting for a CPU from the companion's streaming to its end (or the
    spec's action, whose own consequences are the test's)."""
    start = flight.line_time("phase: streaming")
    if start is None:
        return []
    end = flight.action_time or flight.exit_time or time.time()
    return [str(e) for pid in pids for e in sched_guard.events(pid, since=start, until=end,
                                                                  kind=sched_guard.Starvation)]


PX4_STALL_S = 0.3         # PX4's clock losing this much against real time between two of its SYSTEM_TIME


def px4_stall(flight: Px4Flight) -> str | None:
    """PX4 SITL's own clock stopping in flight, or None: between two SYSTEM_TIME of the companion's log (PX4
    sends them twice a second, stamped with the host's clock and its own), from the companion's streaming to
    its end or the spec's action, PX4's time lost ``PX4_STALL_S`` or more against the host's at its speed
    factor. Lockstep SITL then catches up by running its physics faster than real time, the companion
    cannot follow, and nothing of it is the companion's: PX4 runs above it and waits for nothing of it."""
    start = flight.line_time("phase: streaming")
    if start is None or flight.log_path is None or not Path(flight.log_path).exists():
        return None
    end = flight.action_time or flight.exit_time or float("inf")
    log = mavutil.mavlink_connection(str(flight.log_path), dialect="common", robust_parsing=True)
    last = None
    while (msg := log.recv_match(type="SYSTEM_TIME")) is not None:
        if not start <= msg._timestamp <= end:
            continue
        now = (msg.time_unix_usec * 1e-6, msg.time_boot_ms * 1e-3)
        if last is not None:
            wall = now[0] - last[0]
            lost = wall - (now[1] - last[1]) / flight.spec.speed
            if lost >= PX4_STALL_S:
                return f"PX4's clock lost {lost:.2f} s against the host's within {wall:.2f} s (SYSTEM_TIME)"
        last = now
    return None


SETPOINT_GAP_S = 0.1       # the companion's control steps no further apart than this: it streamed
OFFBOARD_LOSS_WINDOW_S = 1.5   # s before PX4's offboard_control_signal_lost that the companion must have streamed


def setpoints_dropped(flight: Px4Flight) -> str | None:
    """PX4 reporting its offboard signal lost although the companion streamed, or None: the companion printed
    PX4's failsafe flag offboard_control_signal_lost (a Zenoh flight's failsafe_flags) while its log holds a
    control step at least every ``SETPOINT_GAP_S`` through the ``OFFBOARD_LOSS_WINDOW_S`` before, longer than
    PX4's COM_OF_LOSS_T (1 s). PX4 2026-05's Zenoh bridge under load stops taking the setpoints so, for about
    a second; a companion that stopped sending leaves the gap. Flights whose spec cuts the signal are not
    asked."""
    if flight.spec.action is not None or flight.log_path is None or not Path(flight.log_path).exists():
        return None
    lost = next((t for t, line in flight.lines if "failsafe flags:" in line
                 and "offboard_control_signal_lost" in line), None)
    if lost is None:
        return None
    log = mavutil.mavlink_connection(str(flight.log_path), dialect="common", robust_parsing=True)
    last = lost - OFFBOARD_LOSS_WINDOW_S
    gap = 0.0
    while (msg := log.recv_match(type="DEBUG_FLOAT_ARRAY")) is not None:
        if msg._timestamp < last:
            continue
        if msg._timestamp > lost:
            break
        gap, last = max(gap, msg._timestamp - last), msg._timestamp
    gap = max(gap, lost - last)
    if gap >= SETPOINT_GAP_S:
        return None
    return (f"PX4 lost the offboard signal while the companion stepped at least every {1e3 * gap:.0f} ms "
            f"through the {OFFBOARD_LOSS_WINDOW_S:g} s before")


def environment_fault(flight: Px4Flight) -> str | None:
    """Why a flight tells nothing of the companion, or None: PX4 SITL's sensors stopped
    (``simulator_fault``), the machine kept the companion from the CPU in flight (``Px4Flight.starved``),
    PX4's own clock stopped (``px4_stall``), or PX4 dropped setpoints sent on time (``setpoints_dropped``)."""
    fault = simulator_fault(flight)
    if fault is not None:
        return f"PX4 SITL's sensors stopped: {fault}"
    if flight.starved:
        return f"the companion was starved: {flight.starved[0]}"
    stall = px4_stall(flight)
    if stall is not None:
        return f"PX4 stalled: {stall}"
    dropped = setpoints_dropped(flight)
    if dropped is not None:
        return dropped
    return None


REFLIGHTS = 2              # at most, of one spec after environment faults


def fly_clean(spec: FlightSpec, log_dir: Path, setup_factory: Callable[[], Setup] | None = None) -> Px4Flight:
    """``fly_px4`` (with a new ``setup_factory()`` each time, if given), and again after an
    ``environment_fault``, up to ``REFLIGHTS`` times: each faulted flight's directory stays, with ``_fault``
    (``_fault2``, ...) appended, and the last flight carries the faults in ``reflown``."""
    faults: list[str] = []
    while True:
        flight = fly_px4(spec, log_dir, setup=setup_factory() if setup_factory else None)
        if faults:
            flight.reflown = "; ".join(f"flight {i}: {fault}" for i, fault in enumerate(faults, 1))
            _save(flight, log_dir)
        fault = environment_fault(flight)
        if fault is None or len(faults) == REFLIGHTS:
            return flight
        faults.append(fault)
        log_dir.rename(log_dir.with_name(log_dir.name + "_fault" + (str(len(faults)) if len(faults) > 1 else "")))


def fly_many(specs: list[FlightSpec], concurrency: int = 6, stagger: float = 1.0,
             log_root: Path | None = None) -> list[Px4Flight]:
    """Fly every spec (``fly_clean``), ``concurrency`` at a time (PX4 runs in real time), starts ``stagger``
    s apart."""
    log_root = Path(log_root or tempfile.mkdtemp(prefix="px4_flights_"))
    lock = threading.Lock()
    next_start = [time.monotonic()]

    def run(indexed):
        i, spec = indexed
        with lock:
            wait = next_start[0] - time.monotonic()
            next_start[0] = max(next_start[0], time.monotonic()) + stagger
        if wait > 0:
            time.sleep(wait)
        return fly_clean(spec, log_root / f"{i:02d}_{spec.label.replace('/', '_')}")

    with ThreadPoolExecutor(max_workers=max(1, concurrency)) as pool:
        return list(pool.map(run, enumerate(specs)))
