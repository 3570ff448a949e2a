"""Benchmark of the companion against sitl_mock: end-to-end lockstep speed, CPU and telemetry-to-setpoint latency.

    python -m tools.bench_companion [--repeat 5] [--skip-realtime] [--signing]

Prints, as the median and the range over ``--repeat`` runs, in serial and in pipelined lockstep
(``--lockstep-pipeline``: each setpoint acts one period later, and the two processes work at once):
- the end-to-end real-time factor of the paper mission in lockstep (simulated seconds / wall
  seconds of the whole run, process start-up included; goal >= 20x) and of the flight loop
  alone (goal >= 40x);
- the CPU seconds both processes spent per simulated second, start-up included and for the flight
  alone: the work, which the machine's load does not change much (the wall figures it does);
- the companion's time from telemetry arrival to setpoint sent (median, p99 over every control
  step, goal p99 < 1 ms), and its CPU use while flying at 100 Hz in real time (the mock in real time).
``--signing``: every figure twice, without and with MAVLink 2 signing (a fresh key for the companion's
``--signing-key`` and the mock's, as PX4 of 2026-05: ``--px4 2026-05 --signing-key``; the runs without
it then fly ``--px4 2026-05`` too, so that the key is the only difference), and at the end the
real-time factors and latencies side by side, and the microseconds to sign a setpoint and check a
signed telemetry frame in-process.
The load average and the time of a pure-Python reference loop (10^7 additions) before the runs are printed
too (and after them): on a shared machine the wall and CPU figures scale with them.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.console import Parser, number
from companion.console import run as run_main
from sitl_mock.runs.fly_mock import fly


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run(mock_args, companion_args, label, mission="paper_takeoff_hover_land"):
    """One flight: (flight, its control columns, figures)."""
    work = Path(tempfile.mkdtemp(prefix="bench_companion_"))
    cpu0 = _children_cpu()
    f = fly(mission, mock_args, list(companion_args), log_dir=work / "logs")
    cpu = _children_cpu() - cpu0
    if f.returncode != 0:
        raise SystemExit(f"{label}: companion exit {f.returncode}\n{f.stdout[-2000:]}\n{f.stderr}")
    c = f.load_control()
    found = re.search(r"cpu ([\d.]+) s in ([\d.]+) s", f.stdout)
    sim = float(c["time"][-1])
    flown = float(c["time"][-1] - c["time"][0])
    flight_cpu, flight_wall = float(found.group(1)), float(found.group(2))
    mock = re.search(r"exit: simulated ([\d.]+) s; cpu ([\d.]+) s after start-up", f.mock_output)
    figures = {"mock_cpu_per_sim_s": float(mock.group(2)) / float(mock.group(1)) if mock else float("nan"),
               "rtf_total": sim / f.wall_time, "rtf_flight": flown / flight_wall,
               "cpu_per_sim_s_total": cpu / sim, "companion_cpu_per_sim_s_flight": flight_cpu / flown,
               "startup_wall": f.wall_time - flight_wall, "sim": sim, "wall": f.wall_time}
    return f, c, figures


def spread(values) -> str:
    v = np.asarray(values, dtype=float)
    return f"{np.median(v):.2f} (range {v.min():.2f}-{v.max():.2f})"


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m tools.bench_companion", description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=number(1, 100, int), default=3, help="lockstep runs (default 3)")
    p.add_argument("--skip-realtime", action="store_true", help="skip the 30 s real-time run")
    p.add_argument("--signing", action="store_true", help="every run without and with MAVLink 2 signing")
    return p


def main(argv=None) -> int:
    return run_main("python -m tools.bench_companion", _main, argv)


def signing_cost(n: int = 20000) -> dict[str, float]:
    """Microseconds per frame of signing a SET_ATTITUDE_TARGET (the setpoint) and checking a signed ODOMETRY
    (the telemetry), in this process: what signing adds to the companion's telemetry-to-setpoint path."""
    import secrets
    import time

    from companion.mavlink import codec
    key = secrets.token_bytes(codec.KEY_LENGTH)
    ours, theirs = codec.Signing(key, 7), codec.Signing(key, 1, follow_clock=False, floor=codec.signing_timestamp(
        time.time()))
    setpoint = codec.pack_set_attitude_target(0, 1, 191, 0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, 0.5)
    odometry = codec.pack_odometry(0, 1, 1, 0, 1, 1, 0.0, 0.0, -1.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0, 0.0,
                                   0.0, [0.0] * 21, [0.0] * 21, 0, 1, 100)
    signed = [theirs.sign(odometry) for _ in range(n)]
    t0 = time.perf_counter()
    for _ in range(n):
        ours.sign(setpoint)
    t1 = time.perf_counter()
    for frame in signed:
        ours.check(331, frame)
    t2 = time.perf_counter()
    assert ours.accepted == n, ours.counts
    return {"sign_us": (t1 - t0) / n * 1e6, "check_us": (t2 - t1) / n * 1e6}


def loadavg() -> str:
    return (f"{' '.join(f'{v:.2f}' for v in os.getloadavg())} on {os.cpu_count()} cores; reference loop "
            f"{reference_loop_s():.2f} s")


def reference_loop_s(n: int = 10_000_000) -> float:
    """Seconds this interpreter takes for ``n`` additions in a loop: the machine's speed at the moment."""
    t0 = time.perf_counter()
    total = 0
    for i in range(n):
        total += i
    return time.perf_counter() - t0


def _main(argv) -> int:
    args = build_parser().parse_args(argv)
    print(f"load average before: {loadavg()}")
    variants = [("", [], [])]
    if args.signing:
        from companion.mavlink.signing import write_new_key
        key = write_new_key(Path(tempfile.mkdtemp(prefix="bench_signing_")) / "signing.key")
        variants = [(", unsigned", ["--px4", "2026-05"], []),
                    (", signed", ["--px4", "2026-05", "--signing-key", str(key)], ["--signing-key", str(key)])]
    table = []
    for suffix, mock_extra, companion_extra in variants:
        for mode, mock_args in (("lockstep", ["--lockstep"]),
                                ("pipelined lockstep", ["--lockstep", "--lockstep-pipeline"])):
            runs = [run([*mock_args, *mock_extra], companion_extra, mode + suffix) for _ in range(max(1, args.repeat))]
            table.append((mode + suffix, *show_lockstep(mode + suffix, runs)))
        if not args.skip_realtime:
            f, c, _ = run(mock_extra, ["--rate", "100", *companion_extra], "real time" + suffix)
            lat = c["latency_ms"]
            found = re.search(r"cpu ([\d.]+) s in ([\d.]+) s", f.stdout)
            print(f"real time at 100 Hz{suffix}: {lat.size} steps; telemetry-to-setpoint median "
                  f"{np.median(lat):.3f} ms, p99 {np.percentile(lat, 99):.3f} ms; companion cpu "
                  f"{float(found.group(1)):.2f} s over {float(found.group(2)):.2f} s = "
                  f"{100 * float(found.group(1)) / float(found.group(2)):.1f} % of one core")
            table.append((f"real time at 100 Hz{suffix}", None, None, float(np.median(lat)),
                          float(np.percentile(lat, 99))))
    if args.signing:
        print("side by side (real-time factors: medians over the runs; latency: telemetry to setpoint):")
        print(f"  {'run':34s} {'RTF total':>10s} {'RTF flight':>10s} {'median ms':>10s} {'p99 ms':>8s}")
        for label, total, flight, median, p99 in table:
            factors = "".join(f"{'-' if v is None else f'{v:.2f}':>11s}" for v in (total, flight))
            print(f"  {label:34s}{factors} {median:10.3f} {p99:8.3f}")
    if args.signing:
        cost = signing_cost()
        print(f"signing in this process: sign a setpoint {cost['sign_us']:.2f} us, check a telemetry frame "
              f"{cost['check_us']:.2f} us")
    print(f"load average after: {loadavg()}")
    return 0


def show_lockstep(mode: str, runs: list) -> tuple[float, float, float, float]:
    """Print a mode's figures; (median real-time factor in all, of the flight loop, latency median, p99 [ms])."""
    fig = {k: [r[2][k] for r in runs] for k in runs[0][2]}
    sim = fig["sim"][0]
    print(f"{mode} paper mission, {len(runs)} runs, {sim:.1f} s simulated:")
    print(f"  real-time factor including start-up: {spread(fig['rtf_total'])} x (wall {spread(fig['wall'])} s, "
          f"of it before the flight {spread(fig['startup_wall'])} s)")
    print(f"  real-time factor of the flight loop: {spread(fig['rtf_flight'])} x")
    print(f"  CPU of both processes per simulated second, start-up included: "
          f"{spread(1e3 * np.array(fig['cpu_per_sim_s_total']))} ms; the companion's in flight: "
          f"{spread(1e3 * np.array(fig['companion_cpu_per_sim_s_flight']))} ms, the mock's after its start-up: "
          f"{spread(1e3 * np.array(fig['mock_cpu_per_sim_s']))} ms")
    lat = np.concatenate([r[1]["latency_ms"] for r in runs])
    print(f"  telemetry-to-setpoint ({lat.size} steps): median {np.median(lat):.3f} ms, "
          f"p99 {np.percentile(lat, 99):.3f} ms, max {np.max(lat):.3f} ms")
    return (float(np.median(fig["rtf_total"])), float(np.median(fig["rtf_flight"])), float(np.median(lat)),
            float(np.percentile(lat, 99)))


if __name__ == "__main__":
    sys.exit(main())
