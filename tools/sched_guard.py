"""The real-PX4 harness's scheduling guard: PX4 threads that spin, and flight processes denied the CPU.

PX4 SITL started as root runs its threads at SCHED_FIFO (control 99, MAVLink and Zenoh 50); the companions
under test run at tools.px4_sitl.COMPANION_PRIORITY below them. Two things then go wrong on a two-core machine,
and the guard handles both:

- **A spinning PX4 thread.** The 2026-05 build's Zenoh bridge, once its peer has gone (the companion killed,
  its router killed), busy-loops in one thread at SCHED_FIFO 50: 85-92 % of a core for as long as PX4 runs.
  Two such instances take both cores from every thread below 50, the companions and the harness that would
  stop them included, and a test session hangs. The guard moves a real-time PX4 thread that never slept
  through ``SPIN_S`` (on a CPU or waiting for one, ``BUSY_SHARE`` of every sample) and ran at least
  ``SPIN_SHARE`` of a core in each to SCHED_OTHER (a ``Demotion``).
- **A flight process denied the CPU.** When PX4's instances want more than the cores (a slow machine, PX4
  booting beside flights), the companion waits on the run queue and the flight fails for a reason that is not
  the controller's. The guard reads the kernel's run-queue delay of every thread of each flight process
  (``FLIGHT_PROCESSES``: the companion, the mocap bridge, the Zenoh router) and records a ``Starvation`` when
  one waited ``STARVED_S`` or more within a sample while its process used less than half a core (so not its
  own threads kept it waiting). tools.px4_flight flies such a flight again.

It is a process of its own at SCHED_FIFO ``GUARD_PRIORITY``, above every PX4 thread but its control (a thread
in the harness would wait for the GIL of a starved one), sampling every ``PERIOD_S``. Each record is one JSON
line in ``EVENTS``; a demotion is also one line on stderr. One guard runs per machine (a lock in the harness's
lock directory); it leaves once the process that started it has ended and no PX4 runs.

    python -m tools.sched_guard [--parent PID]
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

GUARD_PRIORITY = 98
PERIOD_S = 0.5
SPIN_SHARE = 0.3         # of one core run, in every sample through SPIN_S: the thread gets a core's time
BUSY_SHARE = 0.9         # of every sample on a CPU or waiting for one: the thread never sleeps
SPIN_S = 2.0
STARVED_S = 0.25         # of run-queue delay within one sample: the companion's telemetry turns stale at 0.15-0.3 s
REALTIME_POLICIES = (1, 2)          # SCHED_FIFO, SCHED_RR
PX4_COMM = "px4"
FLIGHT_PROCESSES = ("companion.flight.cli", "companion.mocap.cli", "tools.zenoh_router")
LOCK_DIR = Path(tempfile.gettempdir()) / "px4-sitl-instances"
LOCK = LOCK_DIR / "sched-guard.lock"
EVENTS = LOCK_DIR / "sched-guard-events.jsonl"
REPO = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Demotion:
    """A PX4 thread moved to SCHED_OTHER: when [unix s], the process and thread ids, the thread's name, its
    real-time priority before, and the mean share of a core it used in the samples that convicted it."""

    time: float
    pid: int
    tid: int
    name: str
    priority: int
    share: float
    kind: str = "demotion"

    def __str__(self) -> str:
        return (f"thread {self.name!r} ({self.tid}) of PX4 {self.pid} spun at SCHED_FIFO {self.priority}, "
                f"never sleeping, {100 * self.share:.0f} % of a core for {SPIN_S:g} s: moved to SCHED_OTHER")


@dataclass(frozen=True)
class Starvation:
    """A flight process's thread that waited ``waited`` s on the run queue within ``window`` s ending at
    ``time`` [unix s], while the process ran ``ran`` s of CPU."""

    time: float
    pid: int
    tid: int
    name: str
    waited: float
    window: float
    ran: float
    kind: str = "starvation"

    def __str__(self) -> str:
        return (f"thread {self.name!r} ({self.tid}) of process {self.pid} waited {self.waited:.2f} s for a CPU "
                f"within {self.window:.2f} s")


def thread_times(pid: int) -> dict[int, tuple[str, int, int, int]]:
    """{tid: (name, CPU ticks user + system, policy, real-time priority)} of a process's threads now."""
    out = {}
    for tid in _tids(pid):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        name = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2:].split()
        # stat(5) from its 3rd field on: utime 14th, stime 15th, rt_priority 40th, policy 41st
        out[tid] = (name, int(fields[11]) + int(fields[12]), int(fields[38]), int(fields[37]))
    return out


def run_delays(pid: int) -> dict[int, tuple[str, float, float]]:
    """{tid: (name, CPU time [s], run-queue delay [s])} of a process's threads now (schedstat)."""
    out = {}
    for tid in _tids(pid):
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                ran, waited = f.read().split()[:2]
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = f.read().strip()
        except (OSError, ValueError):
            continue
        out[tid] = (name, int(ran) * 1e-9, int(waited) * 1e-9)
    return out


def _tids(pid: int) -> list[int]:
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return []


def processes() -> tuple[list[int], list[int]]:
    """(PX4 SITL pids, flight process pids) running on this machine."""
    px4, flight = [], []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/comm") as f:
                comm = f.read().strip()
            if comm == PX4_COMM:
                px4.append(int(entry))
                continue
            if comm.startswith("python"):
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    cmdline = f.read()
                if any(name.encode() in cmdline for name in FLIGHT_PROCESSES):
                    flight.append(int(entry))
        except OSError:
            continue
    return px4, flight


class SchedGuard:
    """The sampling and the verdicts, without the process around them (``check`` once per period)."""

    def __init__(self, share: float = SPIN_SHARE, busy: float = BUSY_SHARE,
                 samples: int = round(SPIN_S / PERIOD_S), starved: float = STARVED_S):
        self.share, self.busy, self.samples, self.starved = share, busy, samples, starved
        self._px4: dict[int, dict[int, tuple[str, float, float]]] = {}
        self._busy: dict[tuple[int, int], list[float]] = {}
        self._delays: dict[int, dict[int, tuple[str, float, float]]] = {}

    def check(self, px4: list[int], flight: list[int], elapsed: float) -> list[Demotion | Starvation]:
        """Sample the processes ``elapsed`` s after the last sample; demote PX4's spinners; what it found."""
        return self._spinners(px4, elapsed) + self._starved(flight, elapsed)

    def _spinners(self, pids: list[int], elapsed: float) -> list[Demotion]:
        made = []
        current = {pid: run_delays(pid) for pid in pids}
        for pid, now in current.items():
            before = self._px4.get(pid, {})
            policies = None
            for tid, (name, ran, waited) in now.items():
                key = (pid, tid)
                if tid not in before:
                    continue
                used = (ran - before[tid][1]) / elapsed
                queued = (waited - before[tid][2]) / elapsed
                if used < self.share or used + queued < self.busy:
                    self._busy.pop(key, None)
                    continue
                policies = policies if policies is not None else thread_times(pid)
                _, _, policy, priority = policies.get(tid, (name, 0, 0, 0))
                if policy not in REALTIME_POLICIES:
                    self._busy.pop(key, None)
                    continue
                window = self._busy.setdefault(key, [])
                window.append(used)
                if len(window) >= self.samples and demote(tid):
                    made.append(Demotion(time.time(), pid, tid, name, priority, sum(window) / len(window)))
                    del self._busy[key]
        self._px4 = current
        self._busy = {k: v for k, v in self._busy.items() if k[0] in current}
        return made

    def _starved(self, pids: list[int], elapsed: float) -> list[Starvation]:
        found = []
        current = {pid: run_delays(pid) for pid in pids}
        for pid, now in current.items():
            before = self._delays.get(pid)
            if before is None:
                continue
            ran = sum(cpu - before[tid][1] for tid, (_, cpu, _) in now.items() if tid in before)
            if ran >= 0.5 * elapsed:
                continue
            waits = [(waited - before[tid][2], tid, name) for tid, (name, _, waited) in now.items() if tid in before]
            if waits:
                waited, tid, name = max(waits)
                if waited >= self.starved:
                    found.append(Starvation(time.time(), pid, tid, name, waited, elapsed, ran))
        self._delays = current
        return found


def demote(tid: int) -> bool:
    try:
        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        return False
    return True


def events(pid: int | None = None, since: float = 0.0, until: float = float("inf"),
           kind: type = Demotion) -> list:
    """The records of ``kind`` (``Demotion`` or ``Starvation``) the guards of this machine made between unix
    times ``since`` and ``until``, of process ``pid`` only if given (pids are reused)."""
    try:
        lines = EVENTS.read_text().splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        try:
            fields = json.loads(line)
            event = kind(**fields) if fields.get("kind") == kind.kind else None
        except (ValueError, TypeError, AttributeError):
            continue
        if event is not None and since <= event.time <= until and (pid is None or event.pid == pid):
            out.append(event)
    return out


def ensure_running() -> None:
    """Start this machine's guard unless one runs; nothing where real-time scheduling is not permitted (PX4's
    threads are then not real-time either)."""
    if os.geteuid() != 0 or _guard_running():
        return
    subprocess.Popen([sys.executable, "-m", "tools.sched_guard", "--parent", str(os.getpid())], cwd=REPO,
                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, start_new_session=True)


def _guard_running() -> bool:
    LOCK_DIR.mkdir(parents=True, exist_ok=True)
    with open(LOCK, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(handle, fcntl.LOCK_UN)
    return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def run(parent: int | None) -> int:
    LOCK_DIR.mkdir(parents=True, exist_ok=True)
    lock = open(LOCK, "a")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return 0                                          # another guard has the machine
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(GUARD_PRIORITY))
    except OSError as exc:
        print(f"sched guard: SCHED_FIFO {GUARD_PRIORITY} refused ({exc.strerror}); not guarding", file=sys.stderr)
        return 1
    guard = SchedGuard()
    last = time.monotonic()
    while True:
        time.sleep(PERIOD_S)
        px4, flight = processes()
        if not px4 and (parent is None or not _alive(parent)):
            return 0
        now = time.monotonic()
        found = guard.check(px4, flight, now - last)
        last = now
        if found:
            with open(EVENTS, "a") as out:
                out.write("".join(json.dumps(asdict(event)) + "\n" for event in found))
            for event in found:
                if isinstance(event, Demotion):
                    print(f"sched guard: {event}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.sched_guard", description=__doc__.split("\n\n")[0])
    parser.add_argument("--parent", type=int, help="leave once this process has ended and no PX4 runs")
    args = parser.parse_args(argv)
    try:
        return run(args.parent)
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
