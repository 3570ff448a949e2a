"""Fly the companion against ``sitl_mock`` (both as subprocesses, UDP loopback or Zenoh) and read the result.

    companion-fly-mock --mission circle --mock-args "--lockstep --latency 0.02 --lockstep-period 0.02" \
        --companion-args "--rate 50"
    companion-fly-mock --connect zenoh --mission circle --mock-args "--lockstep"

Used by tests/test_companion_e2e.py and tools/bench_companion.py. Prints the
companion's output, its exit code, and the RMS/max position error after a start time.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.config import CONFIG_DIR
from companion.console import Parser, UsageError, number, run, writable_dir

PACKAGES = Path(__file__).resolve().parents[2]     # the folder that holds companion/ and sitl_mock/


def companion_config(path: Path, msmc: str = "", base: Path | None = None, flight_gains: bool = True) -> Path:
    """Write ``base`` (default config/companion.toml) to ``path`` with ``msmc`` (TOML lines) set in its [msmc].

    A key of ``msmc`` that the base's [msmc] already sets replaces that line; the others are added.
    ``flight_gains=False`` drops the base's own [msmc] and [msmc_torque] keys, so that the MSMC flies
    the paper's gains of config/controller.toml.
    """
    text = (base or CONFIG_DIR / "companion.toml").read_text()
    chunks = re.split(r"(?m)^(?=\[)", text)             # the head, then one chunk per table
    names = [re.match(r"\[([^\]]*)\]", c).group(1) if c.startswith("[") else None for c in chunks]
    if not flight_gains:
        chunks = [c if n not in ("msmc", "msmc_torque") else f"[{n}]\n" for c, n in zip(chunks, names)]
    if "msmc" not in names:
        chunks.append("[msmc]\n")
        names.append("msmc")
    i = names.index("msmc")
    table = chunks[i]
    for line in (ln.strip() for ln in msmc.splitlines() if ln.strip()):
        key = re.escape(line.split("=", 1)[0].strip())
        own = re.compile(rf"^{key}\s*=.*$", re.M)
        if own.search(table):
            table = own.sub(lambda _, line=line: line, table, count=1)
        else:
            table = table.rstrip("\n") + "\n" + line + "\n"
    chunks[i] = table if i == len(chunks) - 1 else table.rstrip("\n") + "\n\n"
    path.write_text("".join(chunks))
    return path


PROG = "companion-fly-mock"
NO_REMOTE = 0         # a mock link with this remote port sends nothing until a client has spoken to it


def start_mock_process(args, stdout, onboard_remote: int = NO_REMOTE, display_remote: int = NO_REMOTE,
                       timeout: float = 60.0):
    """``python -m sitl_mock`` on free local ports it binds itself: (process, {"gcs", "onboard", "display": port}).

    No port is picked before the process binds it, so no other process can take it in between.
    Clients send first (udpout to these ports); the mock then answers them (PX4's latching). SIH's
    truth goes to ``display_remote`` (a port the caller has bound already, e.g. a TruthRecorder's).
    """
    port_file = Path(tempfile.mkstemp(prefix="sitl_mock_ports_", suffix=".json")[1])
    port_file.unlink()
    proc = subprocess.Popen([sys.executable, "-m", "sitl_mock", "--gcs-port", "0", "--onboard-port", "0",
                             "--display-port", "0", "--gcs-remote-port", str(NO_REMOTE),
                             "--onboard-remote-port", str(onboard_remote), "--display-remote-port", str(display_remote),
                             "--port-file", str(port_file), *args],
                            cwd=PACKAGES, stdout=stdout, stderr=subprocess.STDOUT,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    deadline = time.monotonic() + timeout
    while not port_file.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            stop_process(proc)
            raise RuntimeError(f"sitl_mock did not open its links (exit {proc.returncode})")
        time.sleep(0.02)
    ports = json.loads(port_file.read_text())
    port_file.unlink()
    return proc, ports


def stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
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

    def load_control(self, out_dir: Path | None = None) -> dict:
        """control.csv's columns of the flight's log as arrays (phase_name as strings); with ``out_dir``
        the log's CSVs are written there too (log2csv)."""
        from companion.analysis.log2csv import control_table, convert
        if out_dir is not None:
            convert(self.log_path, out_dir)
        self.control = control_table(self.log_path)
        return self.control

    def tracking_mask(self, phases=("takeoff", "mission", "landing"), crawl_height: float = 1.0) -> np.ndarray:
        """Control records in ``phases`` with a mission time, without the final crawl (reference within
        ``crawl_height`` of the ground, [flight] land_crawl_height): that crawl looks for the ground
        through the estimate, and its reference goes below it on purpose."""
        c = self.control
        start = np.nonzero(np.isfinite(c["t_mission"]))[0]
        ground_z = c["pos_d_z"][start[0]] if start.size else np.nan
        crawl = (c["phase_name"] == "landing") & (c["pos_d_z"] > ground_z - crawl_height - 1e-6)
        return np.isin(c["phase_name"], phases) & np.isfinite(c["t_mission"]) & ~crawl

    def error_after(self, t_from: float, phases=("takeoff", "mission", "landing"),
                    crawl_height: float = 1.0) -> tuple[float, float]:
        """(RMS, max) of the position error norm for mission time >= t_from in ``phases``, without the
        final crawl (``tracking_mask``)."""
        c = self.control
        mask = (c["t_mission"] >= t_from) & self.tracking_mask(phases, crawl_height)
        e = c["err_norm"][mask]
        return float(np.sqrt(np.mean(e * e))), float(np.max(e))


COMPANION = (sys.executable, "-m", "companion.flight.cli")
TORQUE_LOCKSTEP_PERIOD = 0.004      # s: the torque level's 250 Hz, one mock frame per setpoint


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A local port on 127.0.0.1 that nothing holds now (TCP by default; ``socket.SOCK_DGRAM`` for UDP)."""
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _given(args, option: str) -> bool:
    return any(arg == option or arg.startswith(option + "=") for arg in args)


def _option(args, option: str) -> str | None:
    """The value of ``option`` in ``args`` (``--x v`` or ``--x=v``; the last one given), else None."""
    value = None
    for i, arg in enumerate(args):
        if arg == option and i + 1 < len(args):
            value = args[i + 1]
        elif arg.startswith(option + "="):
            value = arg.split("=", 1)[1]
    return value


def zenoh_mock_args(mock_args, companion_args, locator: str) -> list[str]:
    """The mock's options for a Zenoh flight: a client of ``locator`` publishing vehicle_angular_velocity,
    and, at the torque level (the default on Zenoh), the 250 Hz lockstep period unless one is given."""
    extra = ["--zenoh", locator]
    if "--zenoh-angular-velocity" not in mock_args:
        extra.append("--zenoh-angular-velocity")
    if (_option(companion_args, "--control") or "torque") == "torque" and not _given(mock_args, "--lockstep-period"):
        extra += ["--lockstep-period", str(TORQUE_LOCKSTEP_PERIOD)]
    return [*mock_args, *extra]


def fly(mission: str = "paper_takeoff_hover_land", mock_args: list[str] | tuple = ("--lockstep",),
        companion_args: list[str] | tuple = (), log_dir: Path | None = None, timeout: float = 240.0,
        during=None, connect: str = "udpin", program: list[str] | tuple = COMPANION) -> Flight:
    """Start the mock and the companion, wait for the companion to exit, stop the mock.

    ``during(proc_companion, ports)`` (optional) runs while the companion flies; ``ports`` has the
    companion's UDP port ("onboard", udpin only), the mock's ("mock_gcs", "mock_onboard"), the
    mock's output file ("mock_log") and its process ("mock"). ``connect``: "udpin" (the companion listens on a port it
    binds, and the mock sends there, like PX4 SITL to 14540), "udpout" (the companion sends to
    the mock's port first; needed with ``--latency`` in lockstep, whose first heartbeat waits for
    the clock to start) or "zenoh" (the companion listens as a Zenoh router on a free TCP port, "zenoh" in
    ``ports``, and the mock joins it as PX4 2026-05 does, ``zenoh_mock_args``; the torque level reads PX4's
    parameters from the mock's onboard MAVLink link, sent to a free UDP port the companion binds, unless
    ``companion_args`` give ``--parameters``). ``program``: the companion's command line before its options
    (e.g. under ``prlimit``, or a wrapper script).
    """
    log_dir = Path(log_dir or tempfile.mkdtemp(prefix="companion_logs_"))
    mock_log = tempfile.NamedTemporaryFile(prefix="mock_", suffix=".log", delete=False)
    t0 = time.monotonic()
    mock = comp = None
    head = []
    try:
        command = [*program, "--mission", mission, "--yes", "--log-dir", str(log_dir), *companion_args, "--connect"]
        if connect == "udpin":
            # The companion binds a free port and says which; the mock then sends there (as PX4 to 14540).
            # That line is operator output, which --quiet silences; the output is captured here anyway.
            listening = [arg for arg in command if arg != "--quiet"]
            comp = subprocess.Popen(listening + ["udpin:127.0.0.1:0"], cwd=PACKAGES, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
            companion_port = None
            for line in comp.stdout:
                head.append(line)
                found = re.search(r"local UDP port (\d+)", line)
                if found:
                    companion_port = int(found.group(1))
                    break
            if companion_port is not None:
                mock, ports = start_mock_process(mock_args, mock_log, onboard_remote=companion_port)
        elif connect == "zenoh":
            zenoh_port, companion_port = free_port(), None
            parameter_port = NO_REMOTE
            if not _given(companion_args, "--parameters"):
                parameter_port = free_port(socket.SOCK_DGRAM)
                command[-1:-1] = ["--parameters", f"udpin:127.0.0.1:{parameter_port}"]
            # The companion is the router: it listens before the mock, its client, starts.
            listening = [arg for arg in command if arg != "--quiet"]
            comp = subprocess.Popen(listening + [f"zenoh:tcp/127.0.0.1:{zenoh_port}"], cwd=PACKAGES,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            listens = False
            for line in comp.stdout:
                head.append(line)
                if "waiting for a PX4 heartbeat" in line:
                    listens = True
                    break
            if listens:
                mock, ports = start_mock_process(zenoh_mock_args(mock_args, companion_args,
                                                                 f"tcp/127.0.0.1:{zenoh_port}"),
                                                 mock_log, onboard_remote=parameter_port)
                ports["zenoh"] = zenoh_port
        else:
            mock, ports = start_mock_process(mock_args, mock_log)
            companion_port = None
            comp = subprocess.Popen(command + [f"udpout:127.0.0.1:{ports['onboard']}"], cwd=PACKAGES,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if during is not None and mock is not None:
            during(comp, {"onboard": companion_port, "mock_gcs": ports["gcs"], "mock_onboard": ports["onboard"],
                          "mock_log": Path(mock_log.name), "mock": mock, "zenoh": ports.get("zenoh")})
        out, err = _rest_of_output(comp, timeout)
    finally:
        wall = time.monotonic() - t0
        if comp is not None and comp.poll() is None:
            comp.kill()
            comp.wait()
        if mock is not None:
            stop_process(mock)
        mock_log.close()
    logs = sorted(log_dir.glob("*.tlog"))
    mock_output = Path(mock_log.name).read_text(errors="replace")
    Path(mock_log.name).unlink(missing_ok=True)
    return Flight(comp.returncode, "".join(head) + out, err, mock_output, logs[-1] if logs else None, wall)


def _rest_of_output(proc: subprocess.Popen, timeout: float) -> tuple[str, str]:
    """What ``proc`` writes to its stdout and stderr until it exits (killed after ``timeout`` s), read through
    the same file objects as any head already read: communicate() reads the raw pipes and would drop what the
    head's reads left in their buffers."""
    rest = {}

    def read(name, stream):
        rest[name] = stream.read()

    readers = [threading.Thread(target=read, args=item, daemon=True)
               for item in (("out", proc.stdout), ("err", proc.stderr))]
    for reader in readers:
        reader.start()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    for reader in readers:
        reader.join(10.0)
    return rest.get("out", ""), rest.get("err", "")


def check_inputs(mission: str | None = None, config: str | None = None, vehicle: str | None = None) -> None:
    """A bad mission, companion ``--config`` or mock ``--vehicle`` as one line now (exit 2), before any
    process starts and not minutes into a run."""
    from companion.config import ConfigError
    from companion.console import existing_file
    from companion.flight.qgc_plan import load_mission_or_plan as load_mission
    from companion.flight.settings import load_settings
    from sitl_mock.physics.vehicle import load_vehicle
    if mission is not None:
        load_mission(mission)
    if config is not None:
        load_settings(existing_file(config, "--config"))
    if vehicle is not None:
        try:
            load_vehicle(vehicle)
        except ConfigError as exc:
            raise UsageError(f"--vehicle {exc}") from None


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--mission", default="paper_takeoff_hover_land")
    p.add_argument("--mock-args", default="--lockstep", help="sitl-mock options, one string")
    p.add_argument("--companion-args", default="", help="companion options, one string")
    p.add_argument("--from", dest="t_from", type=number(0.0, 1e5, float, "s"), default=6.0,
                   help="error window start, mission s")
    p.add_argument("--out", default=None)
    p.add_argument("--connect", default="udpin", choices=("udpin", "udpout", "zenoh"),
                   help="udpin/udpout: MAVLink over UDP; zenoh: PX4 2026-05's Zenoh bridge (the companion the router)")
    return p


def main(argv=None) -> int:
    return run(PROG, _main, argv)


def _main(argv) -> int:
    args = build_parser().parse_args(argv)
    try:
        mock_args, companion_args = shlex.split(args.mock_args), shlex.split(args.companion_args)
    except ValueError as exc:
        raise UsageError(f"--mock-args/--companion-args: {exc}") from None
    from companion.flight import cli
    from companion.flight.qgc_plan import load_mission_or_plan as load_mission
    from sitl_mock.cli import build_parser as mock_parser
    for option in ("--connect", "--mission", "--log-dir"):        # the flight sets these itself
        if any(arg == option or arg.startswith(option + "=") for arg in companion_args):
            raise UsageError(f"--companion-args: {option} is set by {PROG} (use its own --connect udpin|udpout|zenoh, "
                             f"--mission, --out)")
    if args.out is not None:
        writable_dir(args.out, "--out")
    load_mission(args.mission)                 # bad input: one line here, before any process starts
    mock_parser().parse_args(mock_args)
    url = "zenoh:tcp/127.0.0.1:0" if args.connect == "zenoh" else "udpin:127.0.0.1:0"
    cli.build_parser().parse_args(["--connect", url, *companion_args])
    f = fly(args.mission, mock_args, companion_args, connect=args.connect)
    print(f.stdout[-3000:], f.stderr[-2000:])
    print(f"exit {f.returncode}, wall {f.wall_time:.1f} s, log {f.log_path}")
    if f.returncode != 0:
        return 1
    if f.log_path is not None:
        c = f.load_control(Path(args.out or tempfile.mkdtemp(prefix="csv_")))
        if not c or not np.any(c["t_mission"] >= args.t_from):
            return 1
        rms, mx = f.error_after(args.t_from)
        print(f"error after {args.t_from:g} s: rms {rms:.4f} m, max {mx:.4f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
