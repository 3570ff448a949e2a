"""Benchmark of the companion against sitl_mock (the lead folds it into tools/bench.py).

    python tools/bench_companion.py [--skip-realtime]

Prints: the end-to-end real-time factor of the paper mission in lockstep (simulated
seconds / wall seconds of the whole run, goal >= 20x), the companion's time from
telemetry arrival to setpoint sent (median, p99 over every control step, goal p99 < 1 ms),
and its CPU use while flying at 100 Hz in real time (the mock in real time).
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

from companion.console import Parser, run as run_main
from companion.tools.fly_mock import fly


def run(mock_args, companion_args, label):
    work = Path(tempfile.mkdtemp(prefix="bench_companion_"))
    f = fly("paper_takeoff_hover_land", mock_args, list(companion_args), log_dir=work / "logs")
    if f.returncode != 0:
        raise SystemExit(f"{label}: companion exit {f.returncode}\n{f.stderr}")
    c = f.load_control(work / "csv")
    sim = float(c["time"][-1])
    lat = c["latency_ms"]
    cpu = re.search(r"cpu ([\d.]+) s in ([\d.]+) s", f.stdout)
    return f, sim, lat, cpu


def c_time_span(f) -> float:
    """Simulated seconds covered by the control steps (streaming to disarm)."""
    t = f.control["time"]
    return t[-1] - t[0]


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="companion-bench-link", description=__doc__.splitlines()[0])
    p.add_argument("--skip-realtime", action="store_true", help="skip the 30 s real-time run")
    return p


def main(argv=None) -> int:
    return run_main("companion-bench-link", _main, argv)


def _main(argv) -> int:
    args = build_parser().parse_args(argv)
    f, sim, lat, cpu = run(["--lockstep"], [], "lockstep")
    print(f"lockstep paper mission: {sim:.1f} s simulated in {f.wall_time:.2f} s wall "
          f"(mock + companion start-up included) -> real-time factor {sim / f.wall_time:.1f}x")
    flight_wall = float(cpu.group(2))
    flown = float(c_time_span(f))
    print(f"  flight loop only: {flown:.1f} s simulated in {flight_wall:.2f} s wall -> {flown / flight_wall:.1f}x; "
          f"companion cpu {float(cpu.group(1)):.2f} s ({100 * float(cpu.group(1)) / flight_wall:.0f} % of the wall time)")
    print(f"telemetry-to-setpoint (lockstep, {lat.size} steps): median {np.median(lat):.3f} ms, "
          f"p99 {np.percentile(lat, 99):.3f} ms, max {np.max(lat):.3f} ms")
    if not args.skip_realtime:
        f, sim, lat, cpu = run([], ["--rate", "100"], "real time")
        print(f"real time at 100 Hz: {lat.size} steps in {sim:.1f} s; telemetry-to-setpoint median "
              f"{np.median(lat):.3f} ms, p99 {np.percentile(lat, 99):.3f} ms; companion cpu "
              f"{float(cpu.group(1)):.2f} s over {float(cpu.group(2)):.2f} s = "
              f"{100 * float(cpu.group(1)) / float(cpu.group(2)):.1f} % of one core")
    return 0


if __name__ == "__main__":
    sys.exit(main())
