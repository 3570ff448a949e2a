"""``sitl-mock``: command line of the PX4 SITL stand-in (see docs/sitl_mock.md)."""

from __future__ import annotations

import argparse
import json
import math
import signal
import socket
import sys
from pathlib import Path

from companion.config import ConfigError
from companion.console import EXIT_USAGE, Parser, name_or_file, number, run
from sitl_mock.autopilot.zenoh_io import DEFAULT_LOCATOR
from sitl_mock.physics.disturbance import MODELS, Gust
from sitl_mock.physics.vehicle import load_vehicle


def _floats(text: str, count: int) -> tuple[float, ...]:
    values = tuple(float(v) for v in text.split(","))
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ValueError
    return values


def wind_force(text: str) -> tuple[float, float, float]:
    """FX,FY,FZ [N, NED] of --wind (also sitl_mock/runs/simulate.py's)."""
    try:
        values = _floats(text, 3)
        if max(map(abs, values)) > 1000.0:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FX,FY,FZ in N (NED, each within +-1000), got {text!r}") from None
    return values


turbulence_intensity = number(0.0, 100.0)   # SIGMA [N] of --turbulence


def _blackout(text: str) -> tuple[float, float]:
    try:
        start, duration = _floats(text.replace(":", ","), 2)
        if start < 0 or duration <= 0:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:DURATION in seconds (>= 0, > 0), got {text!r}") from None
    return start, start + duration


def _mass_change(text: str) -> tuple[float, float]:
    try:
        when, mass = _floats(text.replace(":", ","), 2)
        if when < 0 or not 0.05 <= mass <= 100.0:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected TIME:KG (time >= 0 s, mass in [0.05, 100]), got {text!r}") from None
    return when, mass


def _gust(text: str) -> Gust:
    try:
        parts = text.split(":")
        if len(parts) not in (3, 4):
            raise ValueError
        start, duration = float(parts[0]), float(parts[1])
        force = _floats(parts[2], 3)
        torque = _floats(parts[3], 3) if len(parts) == 4 else (0.0, 0.0, 0.0)
        if start < 0 or duration <= 0 or not math.isfinite(start + duration):
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected START:DURATION:FX,FY,FZ[:TX,TY,TZ] (s, s, N NED, N m body), got {text!r}") from None
    return Gust(start, duration, force, torque)


def _host(text: str) -> str:
    try:
        socket.getaddrinfo(text, 0, socket.AF_INET, socket.SOCK_DGRAM)
    except (OSError, UnicodeError):
        raise argparse.ArgumentTypeError(f"unknown host {text[:80]!r} (an IPv4 address or name)") from None
    return text


def _port_file(text: str) -> Path:
    path = Path(text)
    if not text.strip() or not path.name:
        raise argparse.ArgumentTypeError(f"expected a file name, got {text!r}")
    try:
        if path.exists() and not path.is_file():
            raise argparse.ArgumentTypeError(f"{text!r} exists and is not a regular file")
        if not path.parent.is_dir():
            raise argparse.ArgumentTypeError(f"no folder {str(path.parent)!r}")
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{text[:80]!r}: {exc.strerror or exc}") from None
    return path


def _state_dir(text: str) -> Path:
    path = Path(text)
    if not text.strip() or (path.exists() and not path.is_dir()):
        raise argparse.ArgumentTypeError(f"expected a folder, got {text[:80]!r}")
    return path


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="sitl-mock", description="PX4 SITL (SIH quad) stand-in speaking MAVLink, flying the paper's "
                                              "rigid-body dynamics.")
    local_port = number(0, 65535, int)
    p.add_argument("--instance", type=number(0, 99, int), default=0,
                   help="PX4 SITL instance: ports 18570+N, 14580+N -> 14540+N, system id N+1")
    p.add_argument("--gcs-port", type=local_port, help="local UDP port of the GCS link (default 18570+N; 0 = any free)")
    p.add_argument("--gcs-remote-port", type=local_port, default=14550,
                   help="GCS link sends to this port (14550; 0 = nowhere until a client speaks)")
    p.add_argument("--onboard-port", type=local_port,
                   help="local UDP port of the onboard link (default 14580+N; 0 = any free)")
    p.add_argument("--onboard-remote-port", type=local_port,
                   help="onboard link sends to this port (default 14540+N; 0 = nowhere until a client speaks)")
    p.add_argument("--display-port", type=local_port,
                   help="local UDP port of SIH's display link (default 19450+N; 0 = any free)")
    p.add_argument("--display-remote-port", type=local_port,
                   help="the display link sends SIH's truth (HIL_STATE_QUATERNION) to this port (default 19410+N; "
                        "0 = nowhere)")
    p.add_argument("--remote-host", type=_host, default="127.0.0.1", help="host the links send to until latched")
    p.add_argument("--bind", type=_host, default="0.0.0.0", help="address the links bind to")
    p.add_argument("--vehicle", type=name_or_file, default="default",
                   help="vehicle file or preset: default (PX4's SIH quad as measured) or paper (the paper's ideal)")
    p.add_argument("--disturbance", choices=MODELS, default="paper", help="disturbance model (default paper)")
    p.add_argument("--wind", type=wind_force, default=(0.0, 0.0, 0.0), metavar="FX,FY,FZ",
                   help="constant wind force in N (NED) on top of --disturbance (k_v v_wind for SIH's drag k_v)")
    p.add_argument("--turbulence", type=turbulence_intensity, default=0.0, metavar="SIGMA",
                   help="Dryden turbulence of force intensity SIGMA in N (seeded with --seed)")
    p.add_argument("--speed", type=number(0.01, 1000.0), default=1.0, help="simulation clock / wall clock")
    p.add_argument("--lockstep", action="store_true", help="advance one period per received setpoint")
    p.add_argument("--lockstep-period", type=number(0.002, 1.0), default=0.01,
                   help="simulated seconds per lockstep period, a multiple of 0.002 (0.01)")
    p.add_argument("--lockstep-grace", type=number(0.0005, 10.0), default=0.05,
                   help="wall seconds to wait for a setpoint before advancing anyway (0.05)")
    p.add_argument("--lockstep-pipeline", action="store_true",
                   help="with --lockstep: a setpoint acts one period after the telemetry it answers (a link with "
                        "one period of latency), and the mock simulates that period while the client computes")
    p.add_argument("--lockstep-spin", type=number(0.0, 0.1), default=0.0,
                   help="wall seconds of busy polling for a setpoint before blocking (0: block at once)")
    p.add_argument("--seed", type=number(0, 2 ** 31 - 1, int), default=0, help="seed of noise, gusts, losses")
    p.add_argument("--quiet", action="store_true", help="no state-change lines on stdout")
    p.add_argument("--loss", type=number(0.0, 1.0), default=0.0, help="fraction of datagrams lost both ways")
    p.add_argument("--loss-in", type=number(0.0, 1.0), help="fraction of incoming datagrams lost")
    p.add_argument("--loss-out", type=number(0.0, 1.0), help="fraction of outgoing messages lost")
    p.add_argument("--latency", type=number(0.0, 5.0), default=0.0,
                   help="added one-way latency in simulated seconds, both directions")
    p.add_argument("--blackout", type=_blackout, action="append", default=[], metavar="START:DURATION",
                   help="send nothing during this simulated window (repeatable)")
    p.add_argument("--mass-change", type=_mass_change, action="append", default=[], metavar="TIME:KG",
                   help="set the true mass at this simulated time (repeatable)")
    p.add_argument("--gust", type=_gust, action="append", default=[], metavar="START:DUR:FX,FY,FZ[:TX,TY,TZ]",
                   help="add a (1-cos) gust (repeatable)")
    p.add_argument("--boot-checks-time", type=number(0.0, 60.0), default=3.0,
                   help="simulated seconds after boot before arming is allowed (PX4 SITL: about 3)")
    p.add_argument("--duration", type=number(0.0, 1e9), default=math.inf,
                   help="exit after this many simulated seconds")
    p.add_argument("--px4", choices=("2025-03", "2026-05"), default=None,
                   help="the PX4 build to behave as: 2025-03 (the traces of tests/data; no signing; the default) or "
                        "2026-05 (MAVLink 2 signing: SETUP_SIGNING, --signing-key; the Zenoh bridge; the default "
                        "with --zenoh)")
    p.add_argument("--zenoh", nargs="?", const=DEFAULT_LOCATOR, default=None, metavar="LOCATOR",
                   help=f"also speak Zenoh as PX4 2026-05: a client of the router at LOCATOR (default "
                        f"{DEFAULT_LOCATOR}), PX4's topics, keys and CDR payloads")
    p.add_argument("--zenoh-domain", type=number(0, 232, int), default=0,
                   help="with --zenoh: ZENOH_DOMAIN_ID, the keys' leading domain (0)")
    p.add_argument("--zenoh-angular-velocity", action="store_true",
                   help="with --zenoh: publish vehicle_angular_velocity too (PX4 does only when configured to)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="with --px4 2026-05: sign and check with this key (a key file as the companion's: 64 hex "
                        "characters, mode 0600)")
    p.add_argument("--state-dir", type=_state_dir, default=None, metavar="DIR",
                   help="PX4's working folder: the signing key in DIR/mavlink/mavlink-signing-key.bin (read at "
                        "start, written when a key is set)")
    p.add_argument("--port-file", type=_port_file, default=None, metavar="PATH",
                   help='write {"gcs": PORT, "onboard": PORT} (the bound local ports) to PATH once the links are open')
    return p


def _terminate(signum, frame):
    raise SystemExit(0)


def main(argv: list[str] | None = None) -> int:
    return run("sitl-mock", _main, argv)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    period_ticks = args.lockstep_period / 0.002
    if abs(period_ticks - round(period_ticks)) > 1e-6:
        print(f"sitl-mock: error: --lockstep-period must be a multiple of 0.002 s, got {args.lockstep_period:g}",
              file=sys.stderr)
        return 2
    if args.lockstep_pipeline and not args.lockstep:
        print("sitl-mock: error: --lockstep-pipeline needs --lockstep", file=sys.stderr)
        return 2
    if args.lockstep_pipeline and args.latency > 0.0:
        print("sitl-mock: error: --lockstep-pipeline is one period of latency already; leave out --latency",
              file=sys.stderr)
        return 2
    if args.zenoh is None and (args.zenoh_domain or args.zenoh_angular_velocity):
        print("sitl-mock: error: --zenoh-domain and --zenoh-angular-velocity need --zenoh", file=sys.stderr)
        return 2
    zenoh_errors: tuple = ()
    if args.zenoh is not None:
        from companion.zenoh.session import ZenohError, parse_endpoint
        zenoh_errors = (ZenohError,)
        if args.px4 == "2025-03":
            print("sitl-mock: error: --zenoh needs --px4 2026-05 (PX4 of 2025-03 has no Zenoh bridge)",
                  file=sys.stderr)
            return 2
        try:
            parse_endpoint("zenoh+client:" + args.zenoh)
        except ValueError as exc:
            print(f"sitl-mock: error: --zenoh {args.zenoh[:80]!r}: {exc}", file=sys.stderr)
            return 2
    args.px4 = args.px4 or ("2026-05" if args.zenoh is not None else "2025-03")
    signing_key = None
    if args.signing_key is not None:
        if args.px4 != "2026-05":
            print(f"sitl-mock: error: --signing-key needs --px4 2026-05 (PX4 of {args.px4} does not sign)",
                  file=sys.stderr)
            return 2
        from companion.mavlink.signing import read_key
        signing_key = read_key(args.signing_key)
    try:
        vehicle = load_vehicle(args.vehicle)
    except ConfigError as exc:
        print(f"sitl-mock: error: --vehicle {exc}", file=sys.stderr)
        return 2
    from sitl_mock.server import MockServer, Options

    opt = Options(instance=args.instance, gcs_port=args.gcs_port, gcs_remote_port=args.gcs_remote_port,
                  onboard_port=args.onboard_port, onboard_remote_port=args.onboard_remote_port,
                  display_port=args.display_port, display_remote_port=args.display_remote_port,
                  remote_host=args.remote_host, bind_host=args.bind, vehicle=vehicle, disturbance=args.disturbance,
                  wind=args.wind, turbulence=args.turbulence,
                  speed=args.speed, lockstep=args.lockstep, lockstep_period=args.lockstep_period,
                  lockstep_grace=args.lockstep_grace, lockstep_spin=args.lockstep_spin,
                  lockstep_pipeline=args.lockstep_pipeline, seed=args.seed, quiet=args.quiet,
                  loss_in=args.loss if args.loss_in is None else args.loss_in,
                  loss_out=args.loss if args.loss_out is None else args.loss_out, latency=args.latency,
                  blackouts=tuple(args.blackout), mass_changes=tuple(args.mass_change), gusts=tuple(args.gust),
                  boot_checks_time=args.boot_checks_time, duration=args.duration, px4=args.px4,
                  signing_key=signing_key, state_dir=args.state_dir, zenoh=args.zenoh,
                  zenoh_domain=args.zenoh_domain, zenoh_angular_velocity=args.zenoh_angular_velocity)
    try:
        server = MockServer(opt)
    except socket.gaierror as exc:
        print(f"sitl-mock: error: --bind/--remote-host: unknown host ({exc.strerror})", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"sitl-mock: error: cannot open UDP links: {exc}", file=sys.stderr)
        return 1
    except zenoh_errors as exc:
        print(f"sitl-mock: error: --zenoh {args.zenoh}: cannot open the session ({str(exc).splitlines()[0][:160]})",
              file=sys.stderr)
        return 1
    signal.signal(signal.SIGTERM, _terminate)
    if args.port_file is not None:
        try:
            tmp = args.port_file.with_name(args.port_file.name + ".tmp")
            tmp.write_text(json.dumps({link.name: link.local_port for link in server.links}))
            tmp.replace(args.port_file)
        except OSError as exc:
            server.close()
            print(f"sitl-mock: error: --port-file {args.port_file}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    if not args.quiet:
        g, o, d = server.links
        mode = (("pipelined lockstep" if args.lockstep_pipeline else "lockstep") if args.lockstep
                else f"speed {args.speed:g}")
        def remote(link):
            return f"{link.remote[0]}:{link.remote[1]}" if link.remote else "its first client"
        print(f"[sitl_mock] PX4 SITL stand-in: system {server.sysid}, vehicle {vehicle.name}, disturbance "
              f"{args.disturbance}, {mode}; GCS link udp {g.local_port} -> {remote(g)}, "
              f"onboard link udp {o.local_port} -> {remote(o)}, SIH display (truth) udp {d.local_port} -> "
              f"{remote(d) if d.remote else 'nowhere'}; PX4 {args.px4}"
              + (", signing" if server.signing_key is not None else "")
              + (f"; Zenoh client of {args.zenoh} (domain {args.zenoh_domain})" if server.zenoh else ""), flush=True)
    try:
        server.run()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        if not args.quiet:
            print(f"[sitl_mock] exit: {server.cpu_line()}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
