"""``mocap-bridge``: the indoor setup on a companion computer (docs/mocap.md).

    mocap-bridge params --connect URL [--config FILE] [--reboot]   write [ekf2] of config/mocap.toml
    mocap-bridge params --connect URL --check                       read them back, exit 1 if any differs
    mocap-bridge run --connect URL --source udp-json://HOST:PORT     forward poses to PX4 as ODOMETRY
    mocap-bridge run --connect URL --source optitrack://HOST --body NAME   (vicon://, qualisys://, vrpn://)

URL is a pymavlink connection string to a PX4 MAVLink link of the bridge's own (not the
companion's: PX4 sends a UDP link's traffic to its first sender only, and a link whose TIMESYNC
has converged would read ODOMETRY's time_usec in the companion's clock). The pose source is
``UdpPoseSource``'s JSON datagrams from a lab's adapter, or a mocap system through the
``motioncapture`` package (``companion/mocap/sources.py``).

Exit codes: 0 done (or interrupted while running), 1 failed (no vehicle, parameters differ, no
answer from the mocap system), 2 bad usage or configuration, or motioncapture not installable
here (one line on stderr).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time

from companion.console import baud_rate, number
from companion.flight.scheduling import REALTIME_PRIORITIES, set_realtime

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
AUTOSAVE_WAIT_S = 2.5


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        print(f"mocap-bridge: error: {message} (see mocap-bridge --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _source(text: str):
    from companion.mocap.sources import SourceError, parse_source
    try:
        return parse_source(text)
    except SourceError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _sysid(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 255:
        raise argparse.ArgumentTypeError(f"expected a whole number in [1, 255], got {text!r}")
    return int(text)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="mocap-bridge", description="Feed an external pose (motion capture) to PX4's EKF2 as "
                "external vision, and set EKF2 up for it.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, text in (("params", "write (or --check) the EKF2 parameters of the indoor setup"),
                       ("run", "forward poses to PX4 as ODOMETRY until interrupted")):
        s = sub.add_parser(name, help=text, description=text)
        s.add_argument("--connect", required=True, metavar="URL", help="pymavlink connection string of the "
                       "bridge's own PX4 link: /dev/ttyUSB1, or udpin:HOST:PORT on the port PX4 sends that "
                       "link to (PX4 answers only a UDP link's first sender)")
        s.add_argument("--baud", type=baud_rate, default=921600, help="serial baud rate (default 921600)")
        s.add_argument("--config", default=None, metavar="FILE", help="mocap TOML (default config/mocap.toml)")
        s.add_argument("--sysid", type=_sysid, default=None, help="the vehicle's system id (default: from its "
                       "heartbeat)")
    params = sub.choices["params"]
    params.add_argument("--check", action="store_true", help="only read back and compare")
    params.add_argument("--reboot", action="store_true", help="reboot the autopilot after the autosave "
                        "(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)")
    run = sub.choices["run"]
    run.add_argument("--source", type=_source, required=True, metavar="URL",
                     help="udp-json://HOST:PORT (JSON datagrams {\"t\": s, \"position\": [n, e, d], \"q\": [w, x, y, "
                     "z]}; udp:HOST:PORT is the same), or a mocap system through motioncapture: "
                     "optitrack://HOST[:1510], vicon://HOST, qualisys://HOST, vrpn://HOST (with --body; frames "
                     "from [frames] of the config)")
    run.add_argument("--body", default=None, metavar="NAME", help="the rigid body to forward (mocap sources)")
    run.add_argument("--frame", default="ned", choices=("ned", "enu"),
                     help="udp-json datagrams' frames: ned (NED / FRD body, default) or enu (z-up / FLU body)")
    run.add_argument("--realtime", type=number(*REALTIME_PRIORITIES, int), default=None, metavar="PRIORITY",
                     help="run at SCHED_FIFO PRIORITY (1-98; root or CAP_SYS_NICE), so that no other process on "
                          "the computer delays the poses (default: normal priority)")
    run.add_argument("--quiet", action="store_true")
    return p


def _reboot(link, timeout: float = 2.0) -> int | None:
    """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (autopilot reboot); the MAV_RESULT of its ack, None without one."""
    link.send_command_long(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, (1.0,))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        link.wait(0.05)
        for msg in link.receive():
            if msg.get_type() == "COMMAND_ACK" and msg.command == MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
                return msg.result
    return None


def _params(args, cfg) -> int:
    from companion.mavlink.link import MavLink
    from companion.mavlink.params import ParamClient, ParamError
    from companion.mocap.bridge import ekf2_parameters, for_vehicle, wait_for_autopilot

    link = MavLink(args.connect, 255, 190, args.baud)
    try:
        sysid = args.sysid or wait_for_autopilot(link, 10.0)
        if sysid is None:
            print(f"mocap-bridge: no autopilot heartbeat on {args.connect} within 10 s", file=sys.stderr)
            return EXIT_FAILED
        link.set_target(sysid, 1)
        client = ParamClient(link)
        try:
            params = for_vehicle(ekf2_parameters(cfg), client)
            if not args.check:
                client.write(params)
                print(f"wrote {len(params)} parameters to system {sysid}; waiting {AUTOSAVE_WAIT_S:g} s for "
                      f"PX4 to save them")
                time.sleep(AUTOSAVE_WAIT_S)
                result = _reboot(link) if args.reboot else None
                if result == 0:
                    print("rebooting; run `mocap-bridge params --check` once the vehicle is back")
                else:
                    if args.reboot:
                        print(f"the vehicle did not accept the reboot command (result {result})")
                    print("reboot the vehicle now (EKF2_HGT_REF, MAG_TYPE, EV_DELAY and DELAY_MAX act after a "
                          "reboot), then run `mocap-bridge params --check`")
                return EXIT_OK
            wrong = client.verify(params)
        except ParamError as exc:
            print(f"mocap-bridge: {exc}", file=sys.stderr)
            return EXIT_FAILED
        for name, (want, got) in wrong.items():
            print(f"{name}: vehicle {got.value:g}, setup {want.value:g}")
        print(f"{len(params) - len(wrong)} of {len(params)} parameters as in the setup")
        return EXIT_FAILED if wrong else EXIT_OK
    finally:
        link.close()


def _run(args, cfg) -> int:
    held: list = []
    code = _run_source(args, cfg, held)
    if any(source.blocked() for source in held):
        # libmotioncapture still waits for a frame in its thread (no frame came since the stop): the
        # interpreter's exit would abort on that thread, so leave now, with everything said.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _run_source(args, cfg, held: list) -> int:
    from companion.mavlink.link import MavLink
    from companion.mocap.bridge import (
        MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY,
        Frames,
        MocapBridge,
        UdpPoseSource,
        wait_for_autopilot,
    )
    from companion.mocap.sources import (
        JSON_KIND,
        MotioncaptureMissing,
        MotionCaptureSource,
        SourceError,
        import_motioncapture,
    )

    if args.realtime is not None:                  # before the link and the source start their threads
        refused = set_realtime(args.realtime)
        if refused is not None:
            print(f"mocap-bridge: warning: --realtime {args.realtime} refused, {refused}; running at normal "
                  "priority", file=sys.stderr)
    spec = args.source
    mocap = None
    if spec.kind != JSON_KIND:
        if not args.body:
            print(f"mocap-bridge: error: --source {spec.kind}:// needs --body NAME (the rigid body to forward)",
                  file=sys.stderr)
            return EXIT_USAGE
        try:
            import_motioncapture()
        except MotioncaptureMissing as exc:
            print(f"mocap-bridge: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    link = MavLink(args.connect, args.sysid or 1, MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, args.baud)
    lock = threading.Lock()

    def send(**fields) -> None:
        with lock:
            link.send_odometry(**fields)

    def say(line: str) -> None:
        print(line, flush=True)

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    source = None
    bridge = MocapBridge(send, cfg)
    try:
        sysid = args.sysid or wait_for_autopilot(link, 10.0)
        if sysid is None:
            print(f"mocap-bridge: no autopilot heartbeat on {args.connect} within 10 s", file=sys.stderr)
            return EXIT_FAILED
        link.set_source(sysid, MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
        if spec.kind == JSON_KIND:
            try:
                source = UdpPoseSource(spec.host, spec.port, bridge.on_pose, args.frame)
            except OSError as exc:
                print(f"mocap-bridge: error: cannot listen on {spec}: {exc}", file=sys.stderr)
                return EXIT_USAGE
        else:
            mocap = MotionCaptureSource(spec, args.body, Frames.from_settings(cfg.frames), bridge.on_pose,
                                        cfg.tracking.lost_after_s)
            mocap.on_report = say
            held.append(mocap)
            try:
                mocap.connect(cfg.tracking.connect_timeout_s)
            except SourceError as exc:
                print(f"mocap-bridge: {exc}", file=sys.stderr)
                return EXIT_FAILED
        bridge.start()
        (source or mocap).start()
        if not args.quiet:
            what = f"{spec}" if mocap is None else f"body {args.body!r} of {spec}"
            print(f"forwarding poses from {what} to system {sysid} on {args.connect} at up to "
                  f"{cfg.bridge.rate_hz:g} Hz", flush=True)

        def status() -> str:
            extra = f"malformed datagrams {source.malformed}" if source is not None else mocap.summary()
            return f"{bridge.summary()}, {extra}"

        next_hb = next_status = 0.0
        while not stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                with lock:
                    link.send_heartbeat()
                next_hb = now + 1.0
            if mocap is not None:
                line = mocap.poll()
                if line is not None:
                    say(line)
            if now >= next_status and not args.quiet:
                if next_status:
                    say(status())
                next_status = now + 5.0
            link.wait(0.02 if mocap is not None else 0.1)
            for _ in link.receive():        # drained, never answered (no TIMESYNC on this link)
                pass
        if not args.quiet:
            print(f"stopped: {status()}")
        return EXIT_OK
    finally:
        for s in (source, mocap):
            if s is not None:
                s.stop()
        bridge.stop()
        link.close()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from companion.config import ConfigError
    from companion.mavlink.link import LinkError
    from companion.mocap.bridge import load_mocap_config
    try:
        cfg = load_mocap_config(args.config)
    except ConfigError as exc:
        print(f"mocap-bridge: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return _params(args, cfg) if args.command == "params" else _run(args, cfg)
    except LinkError as exc:
        print(f"mocap-bridge: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
