"""Real PX4 SITL fed through a NatNet stream: SIH's truth -> NatNet server -> mocap-bridge (motioncapture) -> EKF2.

One flight, shared by the tests below: a fresh PX4 with the EKF2 parameters of config/mocap.toml (written,
autosaved, PX4 restarted in its workdir, read back: tools/px4_mocap.configure_ekf2), SIH's truth (100 Hz)
converted from NED into the mocap's z-up world with the inverse of config/mocap.toml's [frames] rotation
(``Frames.to_mocap``: zup_yforward, flu) and streamed by tools/natnet_server.py (multicast on loopback),
``mocap-bridge run --source optitrack://...`` as a subprocess reading it through libmotioncapture and sending
ODOMETRY to PX4's SIH display link, and the companion (MSMC) flying paper_takeoff_hover_land.

The bound on truth vs estimate is that of tests/test_px4_mocap.py, 5 cm + sqrt(3) x the reported pose
standard deviation (docs/mocap.md measured 1.6-2.9 cm in that setup): the NatNet path adds float32 rounding
(below 1 um at these distances) and one loopback hop to the bridge (well under 1 ms, < 1.5 mm at the
mission's speeds) to the same 100 Hz stream with the same 5 mm / 0.5 deg noise.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from companion.mavlink.params import ParamClient
from companion.mocap.bridge import Frames, Pose, ekf2_parameters, reported_std
from tools import px4_mocap, px4_sitl
from tools.flight_metrics import flight_figures, read_tlog
from tools.px4_flight import FlightSpec, fly_clean
from tools.px4_mocap import MocapSession, MocapSetup
from tools.px4_sitl import geodetic_to_ned

try:
    import motioncapture  # noqa: F401
    MISSING = None
except ImportError as exc:
    MISSING = f"motioncapture is not installable here ({exc}): no NatNet flight"

pytestmark = [pytest.mark.skipif(px4_sitl.px4_sitl_script() is None, reason=px4_sitl.missing_reason()),
              pytest.mark.skipif(MISSING is not None, reason=MISSING or "")]

GOAL_ESTIMATE_M = 0.05
FLYING = ("takeoff", "mission", "landing")
SPEED = 2.0                  # PX4's speed factor (px4-sitl -s), the companion's --speed
BODY = "drone"


def _parameters(cfg, px4):
    """The EKF2 parameters as MocapSetup.prepare wrote them (under the names of PX4's build where
    tools/px4_mocap knows them per build)."""
    per_build = getattr(px4_mocap, "build_parameters", None)
    return per_build(cfg, px4) if per_build is not None else ekf2_parameters(cfg)


class _LatestTruth:
    """What MocapSession.wait_ekf reads of a bridge: the newest pose (here SIH's truth in NED) and a summary."""

    def __init__(self):
        self.last_pose: Pose | None = None

    def summary(self) -> str:
        return "NatNet stream through mocap-bridge"

    def stop(self) -> None:
        pass


class NatNetSetup(MocapSetup):
    """MocapSetup's parameters and reboot (inherited ``prepare``), with the poses going SIH truth -> NatNet
    server -> ``mocap-bridge run --source optitrack://`` (a subprocess) -> PX4's display link."""

    name = "natnet"

    def __init__(self):
        super().__init__()
        self.frames = Frames.from_settings(self.cfg.frames)
        self.server = None
        self.proc: subprocess.Popen | None = None
        self.lines: list[tuple[float, str]] = []
        self._reader: threading.Thread | None = None
        self._frame = 0
        self._t0: float | None = None

    def on_truth(self, sample) -> None:
        session = self.session
        if session.origin is None:
            session.origin, self._t0 = (sample.lat, sample.lon, sample.alt), sample.time
        ned = geodetic_to_ned(sample.lat, sample.lon, sample.alt, *session.origin)
        pose = Pose(sample.time, ned, np.array((sample.qw, sample.qx, sample.qy, sample.qz)))
        p, q = self.frames.to_mocap(pose)                   # NED truth into the mocap's z-up world
        self.server.send(self._frame, {BODY: (p, q, True)}, sample.time - self._t0)
        self._frame += 1
        session.bridge.last_pose = pose

    def start(self, px4, truth) -> None:
        from tools.natnet_server import NatNetServer
        session = MocapSession(px4, self.cfg, _parameters(self.cfg, px4), truth, self._monitor, self._rebooted)
        session.bridge = _LatestTruth()
        self.session = session
        if not truth.wait_rate(5.0):
            raise RuntimeError(f"PX4 did not accept the truth rate on the display link (result {truth.rate_result})")
        self.server = NatNetServer({BODY: 1}, command_port=0, data_port=0)
        self.server.start()
        truth.on_sample = self.on_truth
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "companion.mocap.cli", "run", "--connect",
             f"udpout:127.0.0.1:{px4.ports['display_local']}", "--sysid", str(px4.sysid), "--source",
             f"optitrack://127.0.0.1:{self.server.command_port}?interface_ip=127.0.0.1", "--body", BODY,
             *px4_sitl.companion_realtime_args()],
            cwd=px4_sitl.REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"))

        def read():
            px4_sitl.harness_thread_realtime()
            for line in self.proc.stdout:
                self.lines.append((time.time(), line))

        self._reader = threading.Thread(target=read, daemon=True)
        self._reader.start()
        deadline = time.monotonic() + 60.0
        while not any("tracked: forwarding" in line for _, line in self.lines):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("mocap-bridge did not forward the NatNet stream: "
                                   + "".join(line for _, line in self.lines)[-1000:])
            time.sleep(0.05)
        session.wait_ekf(30.0)

    def pids(self) -> tuple[int, ...]:
        return (self.proc.pid,) if self.proc is not None else ()

    def stop(self) -> None:
        session = self.session
        if session is not None:
            session.truth.on_sample = None
        code = None
        if self.proc is not None:
            self.proc.send_signal(signal.SIGINT)
            try:
                code = self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                code = self.proc.wait()
            self._reader.join(2.0)
        if session is not None:
            out = "".join(line for _, line in self.lines)
            self._report = {"rebooted": session.rebooted, "bridge_exit": code, "bridge_output": out[-3000:],
                            "frames_sent": self.server.frames_sent if self.server else 0,
                            "parameters_after": sorted(ParamClient(session.monitor).verify(session.params)),
                            "ekf_offset_m": session.ekf_offset_m, "position_std_m": reported_std(self.cfg)[0]}
            session.close(stop_truth=False)
        elif self._monitor is not None:
            self._monitor.close()
        if self.server is not None:
            self.server.stop()


@pytest.fixture(scope="module")
def natnet_flight(tmp_path_factory):
    """(the flight, its figures per flying phase) of the MSMC on PX4 fed through the NatNet stream."""
    flight = fly_clean(FlightSpec("paper_takeoff_hover_land", "msmc", setup="natnet", speed=SPEED),
                       tmp_path_factory.mktemp("natnet_flight"), setup_factory=NatNetSetup)
    figures = {}
    if flight.log_path is not None and flight.truth is not None:
        log = read_tlog(flight.log_path)
        figures = {phase: flight_figures(log, flight.truth, flight.spec.mission, phases=(phase,))
                   for phase in FLYING}
    return flight, figures


def test_flight_completes_on_the_natnet_stream(natnet_flight):
    flight, _ = natnet_flight
    report = flight.setup_report
    assert flight.returncode == 0, flight.error + flight.stdout[-2000:] + flight.stderr[-1000:] + str(report)
    assert report["rebooted"] and report["parameters_after"] == [], report
    out = report["bridge_output"]
    assert report["bridge_exit"] == 0 and report["frames_sent"] > 1000, report
    stopped = [line for line in out.splitlines() if line.startswith("stopped:")]
    assert stopped and "rejected 0" in stopped[-1], out
    # A stall of SIH's truth (a loaded machine) for lost_after_s is reported as a loss; it is not asserted.
    print(stopped[-1].strip())


def test_estimate_is_mocap_grade_through_natnet(natnet_flight):
    flight, figures = natnet_flight
    bound = GOAL_ESTIMATE_M + math.sqrt(3.0) * flight.setup_report["position_std_m"]
    for phase in FLYING:
        f = figures[phase]
        assert f.get("window") is not None, (phase, f)
        print(f"{phase}: truth vs estimate {100 * f['truth_vs_est']:.2f} cm RMS, truth vs reference "
              f"{100 * f['truth_vs_ref']:.2f} cm (bound {100 * bound:.2f} cm)")
        assert f["truth_vs_est"] <= bound, (phase, f["truth_vs_est"], bound)
