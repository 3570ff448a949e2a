"""``companion``: fly PX4 in OFFBOARD with the MSMC over MAVLink (see docs/companion.md).

Exit codes: 0 mission completed, 1 aborted safely, 2 bad usage or configuration.
"""

from __future__ import annotations

import argparse
import dataclasses
import socket
import sys

from companion.console import EXIT_USAGE, Parser, baud_rate, name_or_file, number, run, writable_dir
from companion.flight.scheduling import REALTIME_PRIORITIES

_rate = number(1.0, 250.0, float, "Hz")
_id = number(1, 255, int)
_repeat = number(1, 100_000, int, "missions")
_speed = number(0.1, 10.0, float)
_realtime = number(*REALTIME_PRIORITIES, int)


def _latency(text: str) -> str:
    if text in ("auto", "off"):
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected auto, off or seconds in [0, 0.5], got {text!r}") from None
    if not 0.0 <= value <= 0.5:
        raise argparse.ArgumentTypeError(f"expected auto, off or seconds in [0, 0.5], got {text!r}")
    return text


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (e.g. 127.0.0.1:9870), got {text!r}")
    try:
        socket.getaddrinfo(host, int(port), socket.AF_INET, socket.SOCK_DGRAM)
    except (OSError, UnicodeError):
        raise argparse.ArgumentTypeError(f"unknown host {host!r} (an IPv4 address or name)") from None
    return host, int(port)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="companion", description="Fly a PX4 multicopter in OFFBOARD with the adaptive "
                "multiple-sliding-mode MRP controller: body rates + thrust over MAVLink, or torque + thrust "
                "through PX4's Zenoh bridge.")
    p.add_argument("--connect", required=True, metavar="URL",
                   help="pymavlink connection string: udp:HOST:PORT (listen), udpin:, udpout:, tcp:HOST:PORT, "
                        "or a serial device (/dev/ttyACM0, with --baud); or PX4's Zenoh bridge: "
                        "zenoh:tcp/HOST:PORT (listen there as a router; PX4 is a client of tcp/127.0.0.1:7447) "
                        "or zenoh+client:tcp/HOST:PORT (join that router)")
    p.add_argument("--control", default=None, choices=("torque", "rates"),
                   help="the setpoint level: torque = the MSMC's torque and thrust to PX4's control allocator "
                        "(Zenoh only, the default there); rates = body rates and thrust to PX4's rate controller "
                        "(the default on MAVLink)")
    p.add_argument("--parameters", default=None, metavar="URL",
                   help="MAVLink connection the torque level reads PX4's actuator parameters (CA_*, SIH_*) over at "
                        "start; default [zenoh] parameters of the config (udpin:0.0.0.0:14540)")
    p.add_argument("--baud", type=baud_rate, default=57600, help="serial baud rate (default 57600)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing: sign every frame with this key (64 hex characters, mode 0600) and "
                        "drop every frame not signed with it (companion-signing new-key/setup)")
    p.add_argument("--mission", type=name_or_file, default="paper_takeoff_hover_land", metavar="FILE",
                   help="mission TOML file or name in config/missions, or a QGroundControl .plan (default: the paper's "
                        "take-off, hover, landing)")
    p.add_argument("--config", type=name_or_file, default=None, metavar="FILE",
                   help="companion TOML (thrust model, limits, geofence, ...; optional [msmc] overrides of "
                        "config/controller.toml); default config/companion.toml")
    p.add_argument("--rate", type=_rate, default=None, metavar="HZ",
                   help="control rate, 1..250 Hz (default 100 for body rates, 250 for torque)")
    p.add_argument("--log-dir", default="logs", metavar="DIR", help="where the .tlog goes (default logs/)")
    p.add_argument("--sysid", type=_id, default=None, help="our system id (default: the vehicle's)")
    p.add_argument("--compid", type=_id, default=191, help="our component id (default 191, onboard computer)")
    p.add_argument("--dry-run", action="store_true", help="connect, check and report; send no control")
    p.add_argument("--yes", action="store_true", help="skip the confirmation prompt")
    p.add_argument("--live-udp", type=_host_port, default=None, metavar="HOST:PORT",
                   help="stream control signals as JSON datagrams (PlotJuggler UDP server, port 9870)")
    p.add_argument("--controller", default="msmc", choices=("msmc", "cascade", "geometric", "px4_position"),
                   help="flight controller (default msmc, the paper's; cascade and geometric are baselines; "
                        "px4_position hands the reference to PX4's own position control)")
    p.add_argument("--latency-compensation", type=_latency, default=None, metavar="auto|off|SECONDS",
                   help="predict the state over the link latency (default: [link] of the config)")
    p.add_argument("--repeat", type=_repeat, default=1, metavar="N",
                   help="fly the mission N times, landing and disarming between them; each mission starts "
                        "from the configured estimates (default 1)")
    p.add_argument("--speed", type=_speed, default=1.0, metavar="N",
                   help="the autopilot's clock runs N times the wall clock (a simulator's speed factor, px4-sitl -s "
                        "N): the watchdogs for a silent link (telemetry stale, heartbeat lost) and our heartbeat "
                        "period are divided by N; control runs on the autopilot's time anyway (default 1)")
    p.add_argument("--realtime", type=_realtime, default=None, metavar="PRIORITY",
                   help="run at SCHED_FIFO PRIORITY (1-98; root or CAP_SYS_NICE), so that no other process on the "
                        "computer delays the control loop (default: normal priority)")
    p.add_argument("--quiet", action="store_true", help="no operator output on stdout")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"),
                   help="least severe lines shown and written (default info)")
    p.add_argument("--log-file", action="store_true",
                   help="also write the lines, with date and level, to LOG_DIR/<stamp>.log beside the .tlog")
    return p


def main(argv: list[str] | None = None) -> int:
    return run("companion", _main, argv)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    zenoh = args.connect.startswith(("zenoh:", "zenoh+client:"))
    control = args.control or ("torque" if zenoh else "rates")
    if control == "torque" and not zenoh:
        parser.error("--control torque needs PX4's Zenoh bridge (--connect zenoh:tcp/HOST:PORT): over MAVLink PX4 "
                     "takes body rates")
    if zenoh and args.signing_key is not None:
        parser.error("--signing-key signs MAVLink; a Zenoh link has no MAVLink frames to sign")
    if control == "torque" and args.controller == "px4_position":
        parser.error("--controller px4_position hands the reference to PX4's position control: use --control rates")
    rate = args.rate if args.rate is not None else (250.0 if control == "torque" else 100.0)
    try:
        from companion.flight.app import Companion, Options
        from companion.flight.controllers import companion_controller
        from companion.flight.flightlog import LogError
        from companion.flight.qgc_plan import load_mission_or_plan as load_mission
        from companion.flight.settings import DEFAULT_PATH, load_settings
        from companion.mavlink.link import LinkError
    except ImportError as exc:  # a broken installation, e.g. numba missing
        print(f"companion: error: cannot import the companion ({exc}); see README.md, section Installing",
              file=sys.stderr)
        return EXIT_USAGE
    cfg, gains = load_settings(args.config, control=control)
    mission = load_mission(args.mission)
    if args.latency_compensation is not None:
        mode = args.latency_compensation
        link = (dataclasses.replace(cfg.link, latency_compensation=mode) if mode in ("auto", "off") else
                dataclasses.replace(cfg.link, latency_compensation="fixed", latency_s=float(mode)))
        cfg = dataclasses.replace(cfg, link=link)
    if args.speed != 1.0:                            # the wall-clock watchdogs, in the autopilot's seconds
        cfg = dataclasses.replace(
            cfg, telemetry=dataclasses.replace(cfg.telemetry, stale_timeout=cfg.telemetry.stale_timeout / args.speed),
            link=dataclasses.replace(cfg.link, heartbeat_lost=cfg.link.heartbeat_lost / args.speed))
    controller = companion_controller(args.controller, gains)
    if args.signing_key is not None:
        from companion.mavlink.signing import read_key
        read_key(args.signing_key)                   # a bad key file: one line, before anything else
    log_dir = writable_dir(args.log_dir, "--log-dir")
    options = Options(connect=args.connect, controller=args.controller, rate=rate, log_dir=log_dir,
                      sysid=args.sysid, compid=args.compid, baud=args.baud, dry_run=args.dry_run, yes=args.yes,
                      live_udp=args.live_udp, quiet=args.quiet, log_level=args.log_level, log_file=args.log_file,
                      repeat=args.repeat, signing_key=args.signing_key, speed=args.speed, control=control,
                      parameters=args.parameters, realtime=args.realtime,
                      config_file=str(args.config) if args.config else f"{DEFAULT_PATH} (default)")
    try:
        return Companion(options, cfg, controller, mission).run()
    except LinkError as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except LogError as exc:
        print(f"companion: error: --log-dir: {exc}; refusing to fly without a log", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
