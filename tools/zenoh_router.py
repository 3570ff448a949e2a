"""A Zenoh router in a process of its own, as zenohd would be: PX4's bridge and the companion join it.

    python -m tools.zenoh_router tcp/127.0.0.1:7460 [--realtime PRIORITY]

Prints ``listening on LOCATOR`` once the router listens, then routes until SIGTERM or SIGINT (exit 0); a
locator it cannot listen on is one line on stderr, exit 2. A process of its own so that its threads run at
``--realtime`` whatever Zenoh sessions the caller has opened before (Zenoh's runtime threads are made once
per process), and so that killing it cuts every link through it at once.
"""

from __future__ import annotations

import signal
import sys
import threading

from companion.console import EXIT_OK, EXIT_USAGE, Parser, number, run
from companion.flight.scheduling import REALTIME_PRIORITIES, set_realtime
from companion.zenoh.session import Bus, ZenohError, parse_endpoint

READY = "listening on"


def _main(argv: list[str] | None) -> int:
    p = Parser(prog="python -m tools.zenoh_router", description=__doc__.splitlines()[0])
    p.add_argument("locator", help="tcp/HOST:PORT to listen on")
    p.add_argument("--realtime", type=number(*REALTIME_PRIORITIES, int), default=None, metavar="PRIORITY",
                   help="run at SCHED_FIFO PRIORITY (where permitted; else a warning line)")
    args = p.parse_args(argv)
    try:
        _, locator = parse_endpoint(f"zenoh:{args.locator}")
    except ValueError as exc:
        p.error(str(exc))
    if args.realtime is not None:
        refused = set_realtime(args.realtime)
        if refused is not None:
            print(f"zenoh_router: warning: --realtime {args.realtime} refused, {refused}", file=sys.stderr)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        bus = Bus("router", locator)
    except ZenohError as exc:
        print(f"zenoh_router: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        print(f"{READY} {locator}", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        bus.close()
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    return run("zenoh_router", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
