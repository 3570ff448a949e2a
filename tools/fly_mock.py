"""Fly the companion against ``sitl_mock`` (both as subprocesses, UDP loopback) and read the result.

    python tools/fly_mock.py --mission circle --mock-args "--lockstep --latency 0.02 --lockstep-period 0.02" \
        --companion-args "--rate 50"

Used by tests/test_companion_e2e.py and tools/bench_companion.py. Prints the
companion's output, its exit code, and the RMS/max position error after a start time.
"""

from __future__ import annotations

import argparse
import shlex
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tools"))
sys.path.insert(0, str(REPO))


def free_udp_ports(count: int) -> list[int]:
    """``count`` distinct UDP ports on loopback that were free a moment ago."""
    socks, ports = [], []
    for _ in range(count):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def start_sitl_mock(mock_args, stdout=None) -> tuple[subprocess.Popen, dict[str, int]]:
    """``python -m sitl_mock`` on free loopback ports; (process, ports): "gcs", "onboard", "display" are
    where a client listens, "mock_gcs", "mock_onboard" where the mock listens."""
    gcs_remote, ob_remote, gcs_local, ob_local, display_remote, display_local = free_udp_ports(6)
    proc = subprocess.Popen([sys.executable, "-m", "sitl_mock", "--gcs-port", str(gcs_local),
                             "--gcs-remote-port", str(gcs_remote), "--onboard-port", str(ob_local),
                             "--onboard-remote-port", str(ob_remote), "--display-port", str(display_local),
                             "--display-remote-port", str(display_remote), *mock_args],
                            cwd=REPO, stdout=stdout, stderr=subprocess.STDOUT if stdout is not None else None)
    return proc, {"gcs": gcs_remote, "onboard": ob_remote, "display": display_remote, "mock_gcs": gcs_local,
                  "mock_onboard": ob_local}


def stop_process(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL after 5 s."""
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@dataclass
class Flight:
    """The outcome of one companion run against the mock."""

    returncode: int
    stdout: str
    stderr: str
    mock_output: str
    log_path: Path | None
    wall_time: float
    control: dict | None = None

    def load_control(self, out_dir: Path) -> dict:
        """control.csv of the flight's log as arrays by column (phase_name as strings)."""
        import csv
        from log2csv import convert
        convert(self.log_path, out_dir)
        rows = list(csv.DictReader((out_dir / "control.csv").open()))
        cols = {}
        if not rows:
            return cols
        for key in rows[0]:
            if key == "phase_name":
                cols[key] = np.array([r[key] for r in rows])
            else:
                cols[key] = np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])
        self.control = cols
        return cols

    def error_after(self, t_from: float, phases=("takeoff", "mission", "landing")) -> tuple[float, float]:
        """(RMS, max) of the position error norm for mission time >= t_from in ``phases``."""
        c = self.control
        mask = (c["t_mission"] >= t_from) & np.isin(c["phase_name"], phases)
        e = c["err_norm"][mask]
        return float(np.sqrt(np.mean(e * e))), float(np.max(e))


def fly(mission: str = "paper_takeoff_hover_land", mock_args: list[str] | tuple = ("--lockstep",),
        companion_args: list[str] | tuple = (), log_dir: Path | None = None, timeout: float = 240.0,
        during=None, connect: str = "udpin") -> Flight:
    """Start the mock and the companion, wait for the companion to exit, stop the mock.

    ``during(proc_companion, ports)`` (optional) runs while the companion flies. ``connect``:
    "udpin" (listen where the mock sends, like PX4 SITL's 14540) or "udpout" (send to the
    mock's port first; needed with ``--latency`` in lockstep, whose first heartbeat waits for
    the clock to start).
    """
    log_dir = Path(log_dir or tempfile.mkdtemp(prefix="companion_logs_"))
    mock_log = tempfile.NamedTemporaryFile(prefix="mock_", suffix=".log", delete=False)
    mock, ports = start_sitl_mock(mock_args, stdout=mock_log)
    ob_remote, ob_local = ports["onboard"], ports["mock_onboard"]
    t0 = time.monotonic()
    try:
        comp = subprocess.Popen([sys.executable, "-m", "companion.cli", "--connect",
                                 f"udpin:127.0.0.1:{ob_remote}" if connect == "udpin" else f"udpout:127.0.0.1:{ob_local}", "--mission", mission, "--yes",
                                 "--log-dir", str(log_dir), *companion_args],
                                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if during is not None:
            during(comp, {**ports, "mock_log": Path(mock_log.name)})
        try:
            out, err = comp.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            comp.kill()
            out, err = comp.communicate()
    finally:
        wall = time.monotonic() - t0
        stop_process(mock)
        mock_log.close()
    logs = sorted(log_dir.glob("*.tlog"))
    mock_output = Path(mock_log.name).read_text(errors="replace")
    Path(mock_log.name).unlink(missing_ok=True)
    return Flight(comp.returncode, out, err, mock_output, logs[-1] if logs else None, wall)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mission", default="paper_takeoff_hover_land")
    p.add_argument("--mock-args", default="--lockstep")
    p.add_argument("--companion-args", default="")
    p.add_argument("--from", dest="t_from", type=float, default=6.0, help="error window start, mission s")
    p.add_argument("--out", default=None)
    p.add_argument("--connect", default="udpin", choices=("udpin", "udpout"))
    args = p.parse_args(argv)
    f = fly(args.mission, shlex.split(args.mock_args), shlex.split(args.companion_args), connect=args.connect)
    print(f.stdout[-3000:], f.stderr[-2000:])
    print(f"exit {f.returncode}, wall {f.wall_time:.1f} s, log {f.log_path}")
    if f.log_path is not None:
        c = f.load_control(Path(args.out or tempfile.mkdtemp(prefix="csv_")))
        if not c or not np.any(c["t_mission"] >= args.t_from):
            return 1
        rms, mx = f.error_after(args.t_from)
        print(f"error after {args.t_from:g} s: rms {rms:.4f} m, max {mx:.4f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
