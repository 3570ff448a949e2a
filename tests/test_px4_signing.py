"""MAVLink 2 signing against real PX4 of 2026-05 (v1.18 development), which drops unsigned messages once it
has a key: ``companion-signing setup`` gives a fresh PX4 a fresh key, the companion flies every shipped
mission with ``--signing-key``, and without the key or with another one it stops at once with one line
(before the 10 s heartbeat timeout) and exit code 1.

Bounds: every mission completes and lands softly by SIH's truth (<= 0.5 m/s, the goal of the unsigned
flights); every frame the companion sent is signed, and so is every frame PX4 sent after the key."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from companion.flight.flightlog import tlog_frames
from companion.mavlink import codec
from tools import px4_sitl
from tools.flight_metrics import flight_figures, read_tlog
from tools.px4_flight import FlightSpec, fly_many

BUILD = "2026-05"
MISSIONS = ("paper_takeoff_hover_land", "circle", "figure8", "paper_stabilize")
TOUCHDOWN_MAX = 0.5        # m/s by truth
SPEED = 2.0                # PX4's speed factor of the mission flights (px4-sitl -s)
CONCURRENCY = 4            # flights at a time: PX4 runs its threads at real-time priority as root, and more
                           # instances than this beside another module's starve the companions on two cores
LOGGED_ONLY = (350, 251, 253)   # DEBUG_FLOAT_ARRAY, NAMED_VALUE_FLOAT, STATUSTEXT: the log's own records
ONE_LINE = {"none": "the vehicle signs its messages; give --signing-key",
            "other": "PX4 answers none of our signed commands: is the key the vehicle's?"}


def _missing() -> str | None:
    script = px4_sitl.px4_sitl_script()
    if script is None:
        return px4_sitl.missing_reason()
    if not (script.parent / f"px4_sitl_sih_{BUILD}.tar.xz").is_file():
        return f"no PX4 build {BUILD} beside {script} (it brings MAVLink signing)"
    return None


pytestmark = pytest.mark.skipif(_missing() is not None, reason=_missing() or "")


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    specs = [FlightSpec(m, setup="signed", build=BUILD, speed=SPEED) for m in MISSIONS]
    specs += [FlightSpec("paper_takeoff_hover_land", setup=f"signed_{kind}", build=BUILD, timeout=60.0,
                         name=f"key:{kind}") for kind in ("without_key", "other_key")]
    specs.append(FlightSpec("paper_takeoff_hover_land", setup="signed_lagging", build=BUILD, timeout=60.0,
                            companion_args=("--dry-run",), name="key:lagging"))
    done = fly_many(specs, concurrency=CONCURRENCY, log_root=tmp_path_factory.mktemp("px4_signing"))
    return {f.spec.label: f for f in done}


@pytest.mark.parametrize("mission", MISSIONS)
def test_a_signed_flight_of_every_mission_completes_and_lands_softly(flights, mission):
    f = flights[f"{mission}/msmc"]
    assert f.setup_report.get("provisioned") == 0, f.error
    assert f.returncode == 0 and "result: mission completed" in f.stdout, f.error or f.stdout[-2000:]
    figures = flight_figures(read_tlog(f.log_path), f.truth, mission, phases=("takeoff", "mission", "landing"))
    assert figures.get("touchdown_speed", math.nan) <= TOUCHDOWN_MAX, figures


@pytest.mark.parametrize("mission", MISSIONS[:1])
def test_every_frame_of_a_signed_flight_is_signed_both_ways(flights, mission):
    f = flights[f"{mission}/msmc"]
    sent = received = 0
    for stamp, msg_id, frame, _ in tlog_frames(f.log_path):
        if stamp & 1:                        # the tlog marks what we sent (and logged only) with an odd stamp
            if msg_id not in LOGGED_ONLY:
                assert codec.is_signed(frame), frame[:10].hex()
                sent += 1
        else:
            assert codec.is_signed(frame), frame[:10].hex()
            received += 1
    assert sent > 1000 and received > 1000


@pytest.mark.parametrize("kind", ("none", "other"))
def test_without_the_vehicles_key_the_companion_stops_with_one_line(flights, kind):
    f = flights["key:without_key" if kind == "none" else "key:other_key"]
    assert f.setup_report.get("provisioned") == 0, f.error
    assert f.returncode == 1, f.stdout[-2000:]
    assert ONE_LINE[kind] in f.stdout
    assert "no PX4 heartbeat" not in f.stdout           # decided on PX4's frames, not by the timeout


def test_a_companion_meets_a_px4_whose_signing_clock_lags(flights):
    """PX4's signing clock counts one per frame from the key's timestamp, so an idle PX4 lags the wall
    clock (105 s behind 105 s after its key was set, recorded), more than a new stream may. Set 120 s behind
    here: PX4 takes the companion's newer signed heartbeat and signs after it, so the companion, which
    speaks first on this link (udpout), never sees PX4's old stamps and flies as with a fresh key."""
    f = flights["key:lagging"]
    assert f.setup_report.get("provisioned") == 0, f.error
    assert f.returncode == 0 and "dry run: checks passed" in f.stdout, f.stdout[-2000:]


def test_a_signed_log_reads_with_mavlogdump_and_log2csv(flights, tmp_path):
    """The .tlog keeps PX4's signed frames as received; pymavlink (without the key) and log2csv read them."""
    log = flights["paper_takeoff_hover_land/msmc"].log_path
    dump = subprocess.run([str(Path(sys.executable).with_name("mavlogdump.py")), "--types", "ODOMETRY", str(log)],
                          capture_output=True, text=True, timeout=120)
    assert dump.returncode == 0 and dump.stdout.count("ODOMETRY") > 1000, dump.stderr[-500:]
    csv = subprocess.run([sys.executable, "-m", "companion.analysis.log2csv", str(log), "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert csv.returncode == 0, csv.stderr
    assert len((tmp_path / "ODOMETRY.csv").read_text().splitlines()) > 1000
