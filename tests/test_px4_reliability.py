"""Real PX4 SITL (SIH) killed mid-flight, and the restart against a vehicle still in the air.

The companion killed mid-flight, PX4's offboard-loss failsafe and the log that reads are
tests/test_px4_sitl.py's; here is what comes after and around them:
- PX4 killed mid-flight: the companion stops streaming at the stale-telemetry verdict, decides the
  autopilot is gone heartbeat_lost after its last heartbeat (not earlier, and not much later: three
  1 Hz ticks of margin), writes its summary and exits 1;
- the companion killed mid-flight, PX4 in its failsafe (COM_OBL_RC_ACT = 5, Hold: a vehicle in the
  air in a defined state; PX4's default Position descends without RC), then the same command again
  on the same port: without --yes it refuses and sends nothing but heartbeats; with --yes it takes
  the vehicle over (hold, then land there), and by SIH's truth the vehicle ends at rest on the
  ground, disarmed, close to where it was taken over (GPS-grade: within 1 m).
Both flights fly at PX4's speed factor SPEED, the companion with ``--speed`` the same, so its watchdogs
for a silent link run on the wall clock divided by it (a killed PX4 stops its clock: the verdict is the
companion's own). Both flights run at once, each on a fresh PX4 of its own, on each PX4 build (tests/conftest.py's
``px4_build``), flown with the cascade (these test the sequence and PX4's reactions, not a controller).
Without a PX4 build they skip with one line.
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mavlink_helpers import STAMP_SLACK, autopilot_lost_timing, tlog_records, wait_line, wait_until

from sitl_mock.runs.fly_mock import COMPANION
from tools import px4_sitl

REPO = Path(__file__).resolve().parent.parent

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

pytestmark = pytest.mark.skipif(px4_sitl.px4_sitl_script() is None, reason=px4_sitl.missing_reason())

SPEED = 2.0                   # PX4's speed factor (px4-sitl -s) and the companion's --speed
HEARTBEAT_LOST = 3.0          # config/companion.toml [link], PX4's seconds: HEARTBEAT_LOST / SPEED on the wall clock
VERDICT_MARGIN = 3.0
GPS_GRADE_M = 1.0
FAILSAFE = "Failsafe activated"   # PX4's log line when it takes a failsafe action



def _start(args, log_dir: Path):
    return subprocess.Popen([*COMPANION, "--controller", "cascade", "--speed", f"{SPEED:g}", "--log-dir", str(log_dir),
                             *px4_sitl.companion_realtime_args(), *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)



def _set_param_int(px4, name: str, value: int, timeout: float = 10.0) -> None:
    """PARAM_SET of an INT32 parameter from a ground station's port (bytes of the int in the float, facts 5)."""
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{px4.ports['gcs_local']}", source_system=255,
                                     source_component=190, dialect="common")
    try:
        wire = struct.unpack("<f", struct.pack("<i", value))[0]
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            gcs.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            gcs.mav.param_set_send(px4.sysid, 1, name.encode(), wire, mavlink2.MAV_PARAM_TYPE_INT32)
            reply = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
            if reply is not None and reply.param_id == name and struct.unpack(
                    "<i", struct.pack("<f", reply.param_value))[0] == value:
                return
        raise AssertionError(f"PX4 did not take {name} = {value}")
    finally:
        gcs.close()


def _px4_killed(work: Path, build: str) -> dict:
    px4 = px4_sitl.start_px4(build=build, speed=SPEED)
    out = {}
    try:
        comp = _start(["--connect", f"udpout:127.0.0.1:{px4.ports['onboard_local']}", "--yes"], work / "logs")
        lines: list = []
        if wait_line(comp, r"phase: mission", lines) is None:
            comp.kill()
            out["error"] = "".join(lines) + comp.stderr.read()
            return out
        time.sleep(2.0 / SPEED)                                    # deliberate: 2 s of the mission first
        os.kill(px4.pid, signal.SIGKILL)
        out["killed_at"] = time.time()
        try:
            rest, err = comp.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            comp.kill()
            rest, err = comp.communicate()
            out["hung"] = True
        out.update(returncode=comp.returncode, stdout="".join(lines) + rest, stderr=err,
                   log=next((work / "logs").glob("*.tlog")))
    finally:
        px4.stop()
    return out


def _restart_in_the_air(work: Path, build: str) -> dict:
    px4 = px4_sitl.start_px4(build=build, speed=SPEED)
    out = {}
    try:
        _set_param_int(px4, "COM_OBL_RC_ACT", 5)                   # offboard loss -> Hold
        with px4_sitl.TruthRecorder(px4) as truth:
            first = _start(["--connect", f"udpout:127.0.0.1:{px4.ports['onboard_local']}", "--yes"], work / "first")
            lines: list = []
            found = wait_line(first, r"local UDP port (\d+)", lines)
            if found is None:
                out["error"] = "".join(lines) + first.stderr.read()
                return out
            port = int(found.group(1))
            if wait_line(first, r"phase: mission", lines) is None:
                first.kill()
                out["error"] = "".join(lines) + first.stderr.read()
                return out
            time.sleep(2.0 / SPEED)                                # deliberate: 2 s of the mission first
            failsafes = px4.log_text.count(FAILSAFE)
            first.kill()
            first.wait()
            # PX4 takes its offboard-loss failsafe (Hold) COM_OF_LOSS_T = 1 s after the last setpoint.
            wait_until(lambda: px4.log_text.count(FAILSAFE) > failsafes, 15.0, "PX4's offboard-loss failsafe",
                       interval=0.1)
            again = ["--connect", f"udpin:127.0.0.1:{port}"]       # PX4 answers the port it latched onto
            refused = _start(again, work / "refused")
            stdout, stderr = refused.communicate(timeout=60)
            out["refused"] = (refused.returncode, stdout, stderr)
            took = _start(again + ["--yes"], work / "took")
            stdout, stderr = took.communicate(timeout=180)
            out["took"] = (took.returncode, stdout, stderr)
            time.sleep(1.0)                                        # deliberate: 1 s of truth at rest after the exit
        out["truth"] = truth.trace()
        out["logs"] = {name: next((work / name).glob("*.tlog")) for name in ("first", "refused", "took")}
        out["px4_log"] = px4.log_text
    finally:
        px4.stop()
    return out


@pytest.fixture(scope="module")
def flights(px4_build, tmp_path_factory):
    """Both flights at once, each on a fresh PX4 of the build (always stopped)."""
    root = tmp_path_factory.mktemp(f"px4_reliability_{px4_build}")
    results = {}
    jobs = {"px4_killed": _px4_killed, "restart": _restart_in_the_air}
    def run(name, job):
        try:
            results[name] = job(root / name, px4_build)
        except Exception as exc:  # reported by the test that reads this flight
            results[name] = {"error": f"{type(exc).__name__}: {exc}"}

    threads = [threading.Thread(target=run, args=item) for item in jobs.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join(400)
    return results


def test_px4_killed_mid_flight_companion_stops_and_exits(flights):
    r = flights["px4_killed"]
    assert "error" not in r, r.get("error")
    assert not r.get("hung") and r["returncode"] == 1, r["stdout"][-3000:] + r["stderr"]
    assert "no fresh telemetry" in r["stdout"] and "no autopilot heartbeat" in r["stdout"], r["stdout"][-3000:]
    assert "summary:" in r["stdout"] and "Traceback" not in r["stderr"]
    delay, late_setpoints = autopilot_lost_timing(tlog_records(r["log"]))
    assert (HEARTBEAT_LOST / SPEED - STAMP_SLACK <= delay <= (HEARTBEAT_LOST + VERDICT_MARGIN) / SPEED), delay
    assert late_setpoints == 0


def test_restart_against_px4_in_the_air_refuses_without_yes(flights):
    r = flights["restart"]
    assert "error" not in r, r.get("error")
    code, out, err = r["refused"]
    assert code == 1 and "not taking it over without --yes" in out, out + err
    sent = {m.get_type() for _, ours, m in tlog_records(r["logs"]["refused"]) if ours}
    assert sent <= {"HEARTBEAT", "STATUSTEXT"}, sent


def test_restart_against_px4_in_the_air_takes_over_and_lands_with_yes(flights):
    r = flights["restart"]
    assert "error" not in r, r.get("error")
    code, out, err = r["took"]
    assert code == 0, out[-4000:] + err + r["px4_log"][-2000:]
    assert "phase: streaming (taking over" in out and "phase: disarmed" in out
    records = tlog_records(r["logs"]["took"])
    setpoints = [(t, m) for t, ours, m in records if ours and m.get_type() == "SET_ATTITUDE_TARGET"]
    assert setpoints[0][1].thrust > 0.3, "the first setpoint to a flying vehicle must carry it"
    heartbeats = [m for _, ours, m in records if not ours and m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    assert heartbeats[0].base_mode & 128 and not heartbeats[-1].base_mode & 128    # armed at the start, not at the end
    truth = r["truth"]
    t_start, t_end = setpoints[0][0], records[-1][0]
    at_start = truth.time <= t_start
    after = truth.time >= t_end - 0.5
    assert at_start.any() and after.any()
    ground = float(np.max(truth.position[:, 2]))               # NED: the lowest point of the flight
    start_pos = truth.position[at_start][-1]
    assert ground - start_pos[2] > 1.0, "the vehicle was not in the air at the take-over"
    end_pos = truth.position[after]
    assert np.all(ground - end_pos[:, 2] < 0.1) and np.all(np.linalg.norm(truth.velocity[after], axis=1) < 0.1)
    assert np.linalg.norm((end_pos[-1] - start_pos)[:2]) < GPS_GRADE_M
