"""companion.flight.cli: bad usage exits 2 with one line on stderr, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("args,needle", [
    (["--connect", "udp:127.0.0.1:14550", "--rate", "500"], "--rate"),
    (["--rate", "50"], "--connect"),
    (["--connect", "udp:127.0.0.1:14550", "--sysid", "0"], "--sysid"),
    (["--connect", "udp:127.0.0.1:14550", "--realtime", "99"], "--realtime"),
    (["--connect", "udp:127.0.0.1:14550", "--realtime", "high"], "--realtime"),
    (["--connect", "udp:127.0.0.1:14550", "--live-udp", "nohost"], "--live-udp"),
    (["--connect", "udp:127.0.0.1:14550", "--mission", "no_such_mission"], "shipped missions are circle, figure8"),
    (["--connect", "udp:127.0.0.1:14550", "--config", "/nonexistent/c.toml"], "no such file"),
])
def test_cli_bad_usage_exit_2_one_line(args, needle):
    proc = subprocess.run([sys.executable, "-m", "companion.flight.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in proc.stderr
