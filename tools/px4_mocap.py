"""The indoor (mocap-grade) setup on real PX4 SITL: EKF2 on external vision, fed with SIH's truth.

    px4 = start_px4()
    with mocap_setup(px4, noise=(0.005, 0.5), delay=0.0) as mocap:   # EKF2 params, reboot, bridge
        flight = fly_companion(px4, "circle", "msmc", log_dir)         # the companion on px4.connect
        truth = mocap.truth.trace(mocap.origin)                        # SIH's truth in the mocap frame
    print(flight_metrics(flight.log_path, truth)["mission"])
    px4.stop()

    python tools/px4_mocap.py --mission circle --controller cascade [--config OVERLAY] [--noise 0.005 0.5]

``mocap_setup`` writes ``[ekf2]`` of config/mocap.toml with PARAM_SET on PX4's onboard payload
link (14280+N -> 14030+N, which nothing else here uses), waits for PX4's autosave of ``parameters.bson``,
reboots PX4 in its workdir (``Px4Sitl.restart``), reads every parameter back, then forwards
SIH's truth (HIL_STATE_QUATERNION, raised to 100 Hz) as ODOMETRY to PX4's SIH display link
(19450+N). That link has no MAVLink forwarding, so the poses do not flood the companion's
onboard link, and no TIMESYNC, so PX4 stamps them on receipt. The truth recorder talks to the
display link first, so the link's traffic stays on the recorder's socket. It returns once
EKF2's local position agrees with the poses.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent

from pymavlink import mavutil  # noqa: E402

from companion.flight import Phase  # noqa: E402
from companion.flightlog import CONTROL_ARRAY_ID, CONTROL_ARRAY_NAME, CONTROL_INDEX  # noqa: E402
from companion.link import MavLink  # noqa: E402
from companion.mocap import (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, MocapBridge, MocapConfig, Pose,  # noqa: E402
                             ekf2_parameters, load_mocap_config, wait_for_autopilot, with_bridge)
from companion.px4_params import ParamClient, ParamValue  # noqa: E402
from companion.tools.px4_sitl import Px4Sitl, TruthRecorder, TruthSample, geodetic_to_ned, start_px4  # noqa: E402

GCS_SYSID, GCS_COMPID = 255, 190
MSG_LOCAL_POSITION_NED = 32
MAV_CMD_SET_MESSAGE_INTERVAL = 511
TRUTH_RATE_HZ = 100.0
AUTOSAVE_TIMEOUT_S = 5.0
EKF_AGREEMENT_M = 0.05


def open_payload_link(px4: Px4Sitl, timeout: float = 10.0) -> MavLink:
    """A MavLink on PX4's onboard payload link, aimed at the autopilot, once PX4's heartbeat is heard.

    It binds the port PX4 sends that link to (14030+N), so PX4's latch onto its first sender
    always lands on the same port, and the link can be opened again.
    """
    link = MavLink(f"udpin:127.0.0.1:{px4.ports['payload_remote']}", GCS_SYSID, GCS_COMPID)
    link.set_target(px4.sysid, 1)
    if wait_for_autopilot(link, timeout, period=0.5) is None:
        link.close()
        raise RuntimeError(f"no PX4 heartbeat on the payload link (port {px4.ports['payload_local']}) "
                           f"within {timeout:g} s")
    return link


def _wait_autosave(path: Path, before: int | None, timeout: float = AUTOSAVE_TIMEOUT_S) -> None:
    """Until ``path``'s mtime differs from ``before`` and has been still for 0.3 s (PX4 saves within 2 s)."""
    deadline = time.monotonic() + timeout
    seen, since = None, 0.0
    while time.monotonic() < deadline:
        mtime = path.stat().st_mtime_ns if path.exists() else None
        if mtime is not None and mtime != before:
            if mtime != seen:
                seen, since = mtime, time.monotonic()
            elif time.monotonic() - since >= 0.3:
                return
        time.sleep(0.05)
    raise RuntimeError(f"PX4 did not save its parameters to {path} within {timeout:g} s")


def configure_ekf2(px4: Px4Sitl, params: dict[str, ParamValue]) -> tuple[MavLink, bool]:
    """Write ``params``, wait for the autosave, reboot PX4 in its workdir, verify by reading back.

    Returns the payload link (still open, for the session's monitoring) and whether PX4 was
    rebooted (not when every value was in place already). Raises RuntimeError naming the
    parameters that do not read back as written.
    """
    link = open_payload_link(px4)
    try:
        client = ParamClient(link)
        changed = client.verify(params)
        if not changed:
            return link, False
        bson = px4.workdir / "parameters.bson"
        before = bson.stat().st_mtime_ns if bson.exists() else None
        client.write({name: params[name] for name in changed})
        _wait_autosave(bson, before)
    except BaseException:
        link.close()
        raise
    link.close()
    px4.restart()
    link = open_payload_link(px4)
    try:
        wrong = ParamClient(link).verify(params)
    except BaseException:
        link.close()
        raise
    if wrong:
        link.close()
        raise RuntimeError("after the reboot PX4 reads back " + ", ".join(
            f"{name} = {got.value:g} (wrote {want.value:g})" for name, (want, got) in wrong.items()))
    return link, True


@dataclass
class MocapSession:
    """A running setup: SIH's truth recorder, the bridge and its link, the mocap frame's origin."""

    px4: Px4Sitl
    cfg: MocapConfig
    params: dict[str, ParamValue]
    truth: TruthRecorder
    monitor: MavLink
    rebooted: bool = False
    bridge: MocapBridge | None = None
    link: MavLink | None = None
    origin: tuple[float, float, float] | None = None
    ekf_offset_m: float = math.nan

    def on_truth(self, sample: TruthSample) -> None:
        """SIH truth -> Pose in the mocap frame (NED, origin at the first sample) -> the bridge."""
        if self.origin is None:
            self.origin = (sample.lat, sample.lon, sample.alt)
        ned = geodetic_to_ned(sample.lat, sample.lon, sample.alt, *self.origin)
        self.bridge.on_pose(Pose(sample.time, ned, np.array((sample.qw, sample.qx, sample.qy, sample.qz))))

    def wait_ekf(self, timeout: float = 20.0) -> float:
        """Until EKF2's LOCAL_POSITION_NED agrees with the poses sent within 5 cm, 5 times running.

        Returns the last offset [m]; RuntimeError if EKF2 does not take the poses in ``timeout`` s.
        """
        link = self.monitor
        link.send_command_long(MAV_CMD_SET_MESSAGE_INTERVAL, (MSG_LOCAL_POSITION_NED, 1e5))
        deadline = time.monotonic() + timeout
        agree, offset = 0, math.nan
        while time.monotonic() < deadline:
            link.wait(0.05)
            for msg in link.receive():
                if msg.get_type() != "LOCAL_POSITION_NED" or self.bridge.last_pose is None:
                    continue
                est = np.array((msg.x, msg.y, msg.z))
                offset = float(np.linalg.norm(est - self.bridge.last_pose.position))
                agree = agree + 1 if offset < EKF_AGREEMENT_M else 0
                if agree >= 5:
                    self.ekf_offset_m = offset
                    return offset
        raise RuntimeError(f"EKF2 did not take the external pose within {timeout:g} s (offset {offset:.3f} m; "
                           f"bridge: {self.bridge.summary()})")

    def close(self) -> None:
        if self.bridge is not None:
            self.bridge.stop()
        self.truth.stop()
        for link in (self.link, self.monitor):
            if link is not None:
                link.close()


@contextmanager
def mocap_setup(px4: Px4Sitl, noise: tuple[float, float] | None = None, delay: float | None = None,
                rate: float | None = None, config: str | Path | None = None, wait: bool = True):
    """The indoor setup on ``px4`` for the duration of the block (see the module docstring).

    ``noise`` = (position [m], attitude [deg]) standard deviations, ``delay`` [s] and ``rate``
    [Hz] override ``[bridge]`` of ``config`` (default config/mocap.toml); EKF2_EV_DELAY follows
    the delay. Yields a ``MocapSession``; the bridge and the recorder stop when the block ends,
    PX4 keeps running with the new parameters.
    """
    cfg = load_mocap_config(config)
    changes = {}
    if noise is not None:
        changes.update(position_noise_m=float(noise[0]), attitude_noise_deg=float(noise[1]))
    if delay is not None:
        changes["delay_s"] = float(delay)
    if rate is not None:
        changes["rate_hz"] = float(rate)
    cfg = with_bridge(cfg, **changes)
    params = ekf2_parameters(cfg)
    monitor, rebooted = configure_ekf2(px4, params)
    try:
        truth = TruthRecorder(px4, rate_hz=min(max(TRUTH_RATE_HZ, cfg.bridge.rate_hz), 250.0))
    except BaseException:
        monitor.close()
        raise
    session = MocapSession(px4, cfg, params, truth, monitor, rebooted)
    try:
        truth.start()
        if not truth.wait_rate(5.0):
            raise RuntimeError(f"PX4 did not accept the truth rate on the display link (result {truth.rate_result})")
        session.link = MavLink(f"udpout:127.0.0.1:{px4.ports['display_local']}", px4.sysid,
                               MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
        session.bridge = MocapBridge(session.link.send_odometry, cfg)
        session.bridge.start()
        truth.on_sample = session.on_truth
        if wait:
            session.wait_ekf()
        yield session
    finally:
        session.close()


# -- one companion flight and its figures ---------------------------------------------------------
@dataclass
class CompanionRun:
    returncode: int
    stdout: str
    stderr: str
    log_path: Path | None
    wall_time: float


def fly_companion(px4: Px4Sitl, mission: str, controller: str = "msmc", log_dir: Path | None = None,
                  config: str | Path | None = None, extra_args=(), timeout: float = 120.0) -> CompanionRun:
    """Run ``companion`` on PX4's onboard link until it exits."""
    log_dir = Path(log_dir or tempfile.mkdtemp(prefix="px4_mocap_logs_"))
    cmd = [sys.executable, "-m", "companion.cli", "--connect", px4.connect, "--mission", mission, "--yes",
           "--controller", controller, "--log-dir", str(log_dir), *extra_args]
    if config is not None:
        cmd += ["--config", str(config)]
    t0 = time.monotonic()
    try:
        done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
        code, out, err = done.returncode, done.stdout, done.stderr
    except subprocess.TimeoutExpired as exc:
        code, out, err = -1, exc.stdout or "", f"companion did not finish within {timeout:g} s"
        out = out.decode(errors="replace") if isinstance(out, bytes) else out
    logs = sorted(log_dir.glob("*.tlog"))
    return CompanionRun(code, out, err, logs[-1] if logs else None, time.monotonic() - t0)


def control_records(log: Path) -> dict[str, np.ndarray]:
    """The companion's control records: wall time of logging [unix s], phase code, mission time [s],
    estimate ``pos``, reference ``pos_d`` [m, NED] and measured body rates ``omega`` [rad/s]."""
    mlog = mavutil.mavlink_connection(str(log), dialect="common", robust_parsing=True)
    rows = []
    while True:
        msg = mlog.recv_msg()
        if msg is None:
            break
        if (msg.get_type() == "DEBUG_FLOAT_ARRAY" and msg.name == CONTROL_ARRAY_NAME
                and msg.array_id == CONTROL_ARRAY_ID):
            rows.append((msg._timestamp, *msg.data))
    a = np.array(rows, dtype=float).reshape(-1, 59)
    data = a[:, 1:]
    return {"wall": a[:, 0], "phase": data[:, CONTROL_INDEX["phase"]][:, 0],
            "t_mission": data[:, CONTROL_INDEX["t_mission"]][:, 0], "pos": data[:, CONTROL_INDEX["pos"]],
            "pos_d": data[:, CONTROL_INDEX["pos_d"]], "omega": data[:, CONTROL_INDEX["omega"]]}


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(v * v, axis=1)))) if len(v) else math.nan


def spectral_peak(x: np.ndarray, t: np.ndarray) -> float:
    """Frequency [Hz] of the largest peak of ``x``'s spectrum above 0.5 Hz (resampled evenly)."""
    if len(x) < 64:
        return math.nan
    grid = np.linspace(t[0], t[-1], len(t))
    y = np.interp(grid, t, x)
    y = (y - y.mean()) * np.hanning(len(y))
    power = np.abs(np.fft.rfft(y)) ** 2
    freq = np.fft.rfftfreq(len(y), (grid[-1] - grid[0]) / (len(grid) - 1))
    band = freq > 0.5
    return float(freq[band][np.argmax(power[band])]) if band.any() else math.nan


def phase_metrics(rec: dict, truth, phases: tuple[str, ...]) -> dict[str, float]:
    """Errors in ``phases`` (names of companion.flight.PHASES), truth and estimate kept apart [m, rad/s]:
    est_vs_ref (the companion's own view), truth_vs_ref, truth_vs_est (the EKF's error), per-axis
    truth_vs_est, roll/pitch rate RMS and their spectral peaks."""
    mask = np.isin(rec["phase"], [Phase(p).code for p in phases]) & np.isfinite(rec["pos_d"][:, 0])
    wall = rec["wall"][mask]
    inside = (wall >= truth.time[0]) & (wall <= truth.time[-1])
    wall = wall[inside]
    pos, pos_d = rec["pos"][mask][inside], rec["pos_d"][mask][inside]
    omega = rec["omega"][mask][inside]
    if len(wall) == 0:
        return {"samples": 0}
    true_pos = np.stack([np.interp(wall, truth.time, truth.position[:, i]) for i in range(3)], axis=1)
    tve = true_pos - pos
    return {"samples": int(len(wall)), "duration_s": float(wall[-1] - wall[0]),
            "est_vs_ref": _rms(pos - pos_d), "truth_vs_ref": _rms(true_pos - pos_d), "truth_vs_est": _rms(tve),
            "truth_vs_est_max": float(np.max(np.linalg.norm(tve, axis=1))),
            "truth_vs_est_axes": [float(np.sqrt(np.mean(tve[:, i] ** 2))) for i in range(3)],
            "truth_vs_ref_max": float(np.max(np.linalg.norm(true_pos - pos_d, axis=1))),
            "roll_rate_rms": float(np.sqrt(np.mean(omega[:, 0] ** 2))),
            "pitch_rate_rms": float(np.sqrt(np.mean(omega[:, 1] ** 2))),
            "roll_rate_peak_hz": spectral_peak(omega[:, 0], wall)}


def flight_metrics(log: Path, truth) -> dict[str, dict]:
    """``phase_metrics`` of a companion log against SIH's truth: per phase and for the whole flight."""
    rec = control_records(log)
    out = {p: phase_metrics(rec, truth, (p,)) for p in ("takeoff", "mission", "landing")}
    out["flight"] = phase_metrics(rec, truth, ("takeoff", "mission", "landing"))
    return out


def _format(name: str, m: dict) -> str:
    if not m.get("samples"):
        return f"{name:<9} no samples"
    return (f"{name:<9} {m['duration_s']:5.1f} s  est-ref {100 * m['est_vs_ref']:6.2f} cm  truth-ref "
            f"{100 * m['truth_vs_ref']:6.2f} cm  truth-est {100 * m['truth_vs_est']:5.2f} cm "
            f"(max {100 * m['truth_vs_est_max']:4.1f})  rate rms {m['roll_rate_rms']:.2f}/{m['pitch_rate_rms']:.2f} "
            f"rad/s, peak {m['roll_rate_peak_hz']:.1f} Hz")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Fly the companion on real PX4 SITL in the mocap-grade setup")
    p.add_argument("--mission", default="paper_takeoff_hover_land")
    p.add_argument("--controller", default="msmc", choices=("msmc", "cascade", "geometric"))
    p.add_argument("--config", default=None, help="companion --config overlay (e.g. [msmc] delta = 0.25)")
    p.add_argument("--mocap-config", default=None, help="mocap TOML (default config/mocap.toml)")
    p.add_argument("--noise", type=float, nargs=2, default=None, metavar=("POS_M", "ATT_DEG"))
    p.add_argument("--delay", type=float, default=None, help="bridge delay, s")
    p.add_argument("--rate", type=float, default=None, help="bridge rate, Hz")
    p.add_argument("--log-dir", default=None)
    p.add_argument("--json", default=None, metavar="FILE", help="write the figures as JSON")
    args = p.parse_args(argv)
    t0 = time.monotonic()
    px4 = start_px4()
    try:
        with mocap_setup(px4, args.noise, args.delay, args.rate, args.mocap_config) as mocap:
            print(f"PX4 instance {px4.instance} rebooted in the indoor setup after {time.monotonic() - t0:.1f} s; "
                  f"EKF2 within {100 * mocap.ekf_offset_m:.1f} cm of the poses")
            run = fly_companion(px4, args.mission, args.controller, args.log_dir, args.config)
            truth = mocap.truth.trace(mocap.origin)
            bridge = mocap.bridge.summary()
    finally:
        px4.stop()
    print(run.stdout[-1500:], run.stderr[-800:])
    print(f"companion exit {run.returncode}, log {run.log_path}; {bridge}; wall {time.monotonic() - t0:.1f} s")
    if run.log_path is None:
        return 1
    metrics = flight_metrics(run.log_path, truth)
    for name, m in metrics.items():
        print(_format(name, m))
    if args.json:
        Path(args.json).write_text(json.dumps({"mission": args.mission, "controller": args.controller,
                                               "config": args.config, "exit": run.returncode, "bridge": bridge,
                                               "log": str(run.log_path), "phases": metrics}, indent=1))
    return 0 if run.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
