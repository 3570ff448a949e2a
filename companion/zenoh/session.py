"""Opening Zenoh: the one home of the companion's and the mock's Zenoh sessions.

    mode, locator = parse_endpoint("zenoh:tcp/127.0.0.1:7447")   # ("router", ...): listen, PX4 connects
    with Bus(mode, locator) as bus:
        inbox = Inbox()
        bus.subscribe(key, lambda payload: inbox.put("odometry", payload))
        send = bus.publisher(key_in)
        send(payload)
        for tag, payload, t_arrival in inbox.drain(): ...

PX4's Zenoh bridge (zenoh-pico) is a client of one TCP locator: in ``router`` mode the Bus listens there
(no multicast scouting), in ``client`` mode it joins a router that already listens.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable

SCHEMES = {"zenoh": "router", "zenoh+client": "client"}


class ZenohError(RuntimeError):
    """A Zenoh session could not be opened or used (one line)."""


def parse_endpoint(url: str) -> tuple[str, str]:
    """(mode, locator) of ``zenoh:tcp/HOST:PORT`` (router: listen) or ``zenoh+client:tcp/HOST:PORT`` (client)."""
    scheme, sep, locator = str(url).partition(":")
    if not sep or scheme not in SCHEMES:
        raise ValueError(f"not a Zenoh endpoint: {url!r} (expected zenoh:tcp/HOST:PORT or zenoh+client:tcp/HOST:PORT)")
    proto, sep, address = locator.partition("/")
    host, colon, port = address.rpartition(":")
    if proto not in ("tcp", "udp") or not sep or not colon or not host or not port.isdigit() \
            or not 0 < int(port) < 65536:
        raise ValueError(f"not a Zenoh locator: {locator!r} in {url!r} (expected tcp/HOST:PORT, port 1-65535)")
    return SCHEMES[scheme], locator


def _zenoh():
    try:
        import zenoh
    except ImportError:
        raise ZenohError("Zenoh is not installed: pip install eclipse-zenoh") from None
    return zenoh


class Bus:
    """One Zenoh session: ``router`` listens on ``locator``, ``client`` connects to it.

    Handlers run on Zenoh's threads. ``close`` is idempotent and undeclares everything, so the process can exit.
    """

    def __init__(self, mode: str, locator: str):
        if mode not in ("router", "client"):
            raise ValueError(f"Zenoh mode {mode!r}: expected router or client")
        zenoh = _zenoh()
        self.mode, self.locator = mode, locator
        self._zenoh = zenoh
        self._entities: list = []
        self._publishers: dict = {}
        self._lock = threading.Lock()
        self._closed = False
        conf = zenoh.Config()
        try:
            conf.insert_json5("mode", json.dumps(mode))
            conf.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", json.dumps([locator]))
            if mode == "client":
                conf.insert_json5("listen/endpoints", "[]")
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("scouting/gossip/enabled", "false")
            if mode == "client":
                conf.insert_json5("connect/timeout_ms", "2000")
                conf.insert_json5("connect/exit_on_failure", "true")
        except Exception as exc:  # zenoh.ZError: a malformed locator
            raise ZenohError(f"Zenoh config for {locator}: {_line(exc)}") from None
        try:
            self.session = zenoh.open(conf)
        except Exception as exc:
            what = "listen on" if mode == "router" else "connect to"
            raise ZenohError(f"Zenoh cannot {what} {locator}: {_line(exc)}") from None

    def subscribe(self, key: str, handler: Callable[[bytes], None]) -> None:
        """Call ``handler(payload)`` for every sample on ``key`` (a key expression), on Zenoh's thread."""
        def on_sample(sample, handler=handler):
            handler(sample.payload.to_bytes())
        self._declare(lambda: self.session.declare_subscriber(key, on_sample), key)

    def subscribe_samples(self, key: str, handler: Callable[[object], None]) -> None:
        """Call ``handler(sample)`` with Zenoh's sample (key, payload, attachment) for every sample on ``key``."""
        self._declare(lambda: self.session.declare_subscriber(key, handler), key)

    def publisher(self, key: str) -> Callable[[bytes], None]:
        """A send function for ``key``: congestion drop, real-time priority, not express. PX4 2026-05's
        zenoh-pico stops taking express samples from a router after 10-60 s at 750 samples/s (its
        failsafe_flags then show offboard_control_signal_lost); without express none was lost in 90 s."""
        z = self._zenoh
        pub = self._declare(lambda: self.session.declare_publisher(
            key, congestion_control=z.CongestionControl.DROP, priority=z.Priority.REAL_TIME, express=False), key)

        def send(payload: bytes, put=pub.put) -> None:
            put(payload)
        self._publishers[key] = pub
        return send

    def matched(self, key: str) -> bool:
        """True if a subscriber somewhere matches the publisher of ``key`` (declared with ``publisher``)."""
        pub = self._publishers.get(key)
        return pub is not None and not self._closed and pub.matching_status.matching

    def connected_peers(self) -> list[tuple[str, str]]:
        """(whatami, zid) of every session connected to this one (PX4 appears as a ``client``)."""
        if self._closed:
            return []
        return [(str(t.whatami).lower().rpartition(".")[2], str(t.zid)) for t in self.session.info.transports()]

    def wait_peer(self, timeout: float, whatami: str = "client") -> bool:
        """True once a session of kind ``whatami`` is connected, False after ``timeout`` [s]."""
        deadline = time.monotonic() + timeout
        while True:
            if any(kind == whatami for kind, _ in self.connected_peers()):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.05)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = self._entities, []
        for entity in entities:
            try:
                entity.undeclare()
            except Exception:  # already gone with a failed session
                pass
        try:
            self.session.close()
        except Exception:
            pass

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _declare(self, make, key: str):
        with self._lock:
            if self._closed:
                raise ZenohError(f"Zenoh session on {self.locator} is closed")
            try:
                entity = make()
            except Exception as exc:
                raise ZenohError(f"Zenoh key {key!r}: {_line(exc)}") from None
            self._entities.append(entity)
            return entity


def _line(exc: BaseException) -> str:
    """The first line of Zenoh's message, without its source locations."""
    text = str(exc).strip().splitlines()
    line = re.sub(r"\s*at \S+\.rs:\d+\.?", "", text[0]).strip() if text else ""
    return line or type(exc).__name__


class Inbox:
    """Thread-safe FIFO of (tag, payload, t_arrival [time.monotonic() s]) fed from Zenoh's handlers.

    ``fileno()`` is readable while items wait (for select); ``wait(timeout)`` blocks until then.
    """

    def __init__(self):
        self._items: deque = deque()
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._rfd, self._wfd = os.pipe()
        os.set_blocking(self._rfd, False)
        os.set_blocking(self._wfd, False)
        self._signalled = False

    def put(self, tag, payload: bytes) -> None:
        item = (tag, payload, time.monotonic())
        with self._lock:
            self._items.append(item)
            if not self._signalled:
                self._signalled = True
                try:
                    os.write(self._wfd, b"\0")
                except OSError:  # closed
                    pass
                self._cond.notify_all()

    def drain(self) -> list[tuple[object, bytes, float]]:
        """Every waiting item, oldest first; the wakeup fd is cleared."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            if self._signalled:
                self._signalled = False
                try:
                    os.read(self._rfd, 64)
                except OSError:
                    pass
        return items

    def wait(self, timeout: float | None = None) -> bool:
        """True once items wait, False after ``timeout`` [s]."""
        with self._cond:
            return self._cond.wait_for(lambda: bool(self._items), timeout)

    def fileno(self) -> int:
        return self._rfd

    def __len__(self) -> int:
        return len(self._items)

    def close(self) -> None:
        for fd in (self._rfd, self._wfd):
            try:
                os.close(fd)
            except OSError:
                pass
        self._rfd = self._wfd = -1
