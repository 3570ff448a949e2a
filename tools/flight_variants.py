#!/usr/bin/env python3
"""The companion's flight configuration with [msmc] changes, on the mock or on real PX4 SIH, side by side.

    python tools/flight_variants.py --peer mock --missions circle --wind 3,0,0 --turbulence 1 \
        --variant flight= --variant dhat="disturbance_estimation = true"
    python tools/flight_variants.py --peer px4 --missions paper_takeoff_hover_land,circle --repeat 2 ...

Each variant is config/companion.toml (or --config) with the given [msmc] lines set, replacing
the file's own keys. The mock flies in lockstep (``--vehicle``, default sih: drag, motor lag,
noise); real PX4 flies in real time on a fresh instance (tools/px4_sitl.py). Reported per
flight, over the mission phase: the companion's estimate against the reference (RMS, max), the
body-rate RMS by the estimate (roll, pitch) and d_hat, kv_hat at the end. One JSON line per
flight, then a table.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from fly_mock import Flight, fly  # noqa: E402
from sitl_mock.cli import turbulence_intensity, wind_force  # noqa: E402


def variant_config(path: Path, lines: str, base: Path | None = None) -> Path:
    """``base`` (config/companion.toml) with the [msmc] keys of ``lines`` set, replacing the file's own."""
    text = (base or ROOT / "config" / "companion.toml").read_text()
    header = "\n[msmc]\n"
    head, msmc = (text.split(header, 1) if header in text else (text, ""))
    for line in (ln.strip() for ln in lines.splitlines() if ln.strip()):
        key = line.split("=", 1)[0].strip()
        pattern = rf"^{re.escape(key)}\s*=.*$"
        msmc = re.sub(pattern, line, msmc, flags=re.M) if re.search(pattern, msmc, re.M) else msmc + line + "\n"
    path.write_text(head + header + msmc)
    return path


def flight_figures(flight: Flight, out: Path) -> dict:
    """Mission-phase figures of one flight's log."""
    c = flight.load_control(out)
    m = (c["phase_name"] == "mission") & np.isfinite(c["err_norm"])
    if not m.any():
        return {"status": f"companion exit {flight.returncode}, no mission phase"}
    err = c["err_norm"][m]
    return {"status": "ok" if flight.returncode == 0 else f"companion exit {flight.returncode}",
            "rms_cm": round(100 * float(np.sqrt(np.mean(err ** 2))), 2), "max_cm": round(100 * float(err.max()), 2),
            "rate_rms": [round(float(np.sqrt(np.mean(c[f"omega_{a}"][m] ** 2))), 3) for a in "xy"],
            "d_hat": [round(float(c[f"d_hat_{a}"][m][-1]), 2) for a in "xyz"] if "d_hat_x" in c else None,
            "kv_hat": round(float(c["kv_hat"][m][-1]), 3) if "kv_hat" in c else None}


def fly_mock_variant(mission: str, config: Path, args, work: Path) -> Flight:
    mock_args = ["--lockstep", "--vehicle", args.vehicle, "--seed", str(args.seed), "--disturbance", args.disturbance,
                 "--wind", ",".join(repr(v) for v in args.wind), "--turbulence", repr(args.turbulence)]
    return fly(mission, mock_args, ["--config", str(config)], log_dir=work / "logs")


def fly_px4_variant(mission: str, config: Path, args, work: Path) -> Flight:
    from px4_sitl import start_px4

    px4 = start_px4()
    try:
        time.sleep(3.0)                      # PX4 refuses to arm for about 3 s after boot
        proc = subprocess.run([sys.executable, "-m", "companion.cli", "--connect",
                               f"udpout:127.0.0.1:{px4.ports['onboard_local']}", "--yes", "--mission", mission,
                               "--config", str(config), "--log-dir", str(work / "logs")],
                              capture_output=True, text=True, timeout=600, cwd=ROOT)
    finally:
        px4.stop()
    logs = sorted((work / "logs").glob("*.tlog"))
    return Flight(proc.returncode, proc.stdout, proc.stderr, "", logs[-1] if logs else None, 0.0)


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--peer", choices=("mock", "px4"), default="mock")
    p.add_argument("--missions", default="circle", help="comma-separated mission names")
    p.add_argument("--variant", action="append", default=[], metavar="NAME=LINES",
                   help="a variant: [msmc] lines separated by ';' (repeatable; default: the file as it is)")
    p.add_argument("--config", type=Path, default=None, help="companion file to start from (config/companion.toml)")
    p.add_argument("--repeat", type=int, default=1, help="flights per mission and variant")
    p.add_argument("--vehicle", default="sih", help="mock vehicle (default sih)")
    p.add_argument("--disturbance", default="none", help="mock disturbance model (default none)")
    p.add_argument("--wind", type=wind_force, default=(0.0, 0.0, 0.0), metavar="FX,FY,FZ", help="mock wind force, N")
    p.add_argument("--turbulence", type=turbulence_intensity, default=0.0, metavar="SIGMA", help="mock turbulence, N")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    variants = {}
    for text in args.variant or ["flight="]:
        name, sep, lines = text.partition("=")
        if not sep or not name:
            p.error(f"--variant: expected NAME=LINES, got {text!r}")
        variants[name] = lines.replace(";", "\n")
    args.variants = variants
    if args.repeat < 1:
        p.error("--repeat must be at least 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    rows = []
    for mission in (m for m in args.missions.split(",") if m):
        for k in range(args.repeat):
            for name, lines in args.variants.items():
                work = Path(tempfile.mkdtemp(prefix="flight_variants_"))
                config = variant_config(work / "companion.toml", lines, args.config)
                flight = (fly_px4_variant if args.peer == "px4" else fly_mock_variant)(mission, config, args, work)
                row = {"mission": mission, "variant": name, "run": k + 1,
                       **(flight_figures(flight, work / "csv") if flight.log_path else
                          {"status": f"companion exit {flight.returncode}, no log"})}
                rows.append(row)
                print(json.dumps(row), flush=True)
    print("\n| mission | variant | run | status | estimate vs reference RMS / max [cm] | rate RMS roll / pitch [rad/s] "
          "| d_hat end [N] | kv_hat end |\n|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["status"] != "ok" and "rms_cm" not in r:
            print(f"| {r['mission']} | {r['variant']} | {r['run']} | {r['status']} | - | - | - | - |")
            continue
        print(f"| {r['mission']} | {r['variant']} | {r['run']} | {r['status']} | {r['rms_cm']:.1f} / {r['max_cm']:.1f} "
              f"| {r['rate_rms'][0]:.3f} / {r['rate_rms'][1]:.3f} | {r['d_hat']} | {r['kv_hat']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
