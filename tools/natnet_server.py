"""A NatNet server (OptiTrack Motive's streaming protocol) playing a recorded trajectory, for the lab.

    python -m tools.natnet_server --body drone --circle 60          # a 60 s circle, 1.5 m radius at 1.5 m
    python -m tools.natnet_server --body drone --play track.csv      # t,x,y,z,qw,qx,qy,qz[,tracked] rows

    with NatNetServer({"drone": 1}, command_port=0, data_port=0) as server:   # in-process (tests)
        server.play(trajectory, rate_hz=120.0)

Written from NatNet's published packet format (the NatNet SDK's PacketClient description of
NatNet 3.x bitstreams), not from any implementation. Scope: what a client needs to receive rigid
bodies:

- the command port (1510): NAT_CONNECT (0, the "ping") is answered with NAT_SERVERINFO (1): the
  application's name and version, the NatNet version (3.1 here), the high-resolution clock
  frequency, the data port, whether the stream is multicast and its group; NAT_REQUEST_MODELDEF (4)
  with NAT_MODELDEF (5): one rigid body description per body (name, id, parent -1, zero offset, no
  markers); NAT_KEEPALIVE (10) and NAT_CONNECT register a unicast client, NAT_DISCONNECT (9) drops
  it; anything else is answered with NAT_UNRECOGNIZED_REQUEST (100).
- the data port (1511): NAT_FRAMEOFDATA (7), multicast to the group (default 239.255.42.99, on the
  loopback interface) or unicast to every registered client's address: frame number, no marker
  sets, no other markers, the rigid bodies (id, position [m], quaternion x-y-z-w, mean error, the
  params word with bit 0 "tracked"), no skeletons, labeled markers, force plates or devices, the
  timecode, the timestamp [s], the three high-resolution timestamps, the frame params and the end
  tag. An untracked body is sent with its params bit 0 clear (and a zero pose), as Motive does.

Not in scope: markers, skeletons, assets, NatNet 4 bitstreams, string commands (NAT_REQUEST).
Positions and quaternions travel as float32, as in NatNet.
"""

from __future__ import annotations

import argparse
import csv
import math
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.control.mrp import euler_to_quat, quat_multiply

NAT_CONNECT, NAT_SERVERINFO = 0, 1
NAT_REQUEST_MODELDEF, NAT_MODELDEF = 4, 5
NAT_FRAMEOFDATA = 7
NAT_DISCONNECT, NAT_KEEPALIVE = 9, 10
NAT_UNRECOGNIZED_REQUEST = 100
DATASET_RIGID_BODY = 1
NATNET_VERSION = (3, 1, 0, 0)
APP_VERSION = (2, 3, 0, 0)
APP_NAME = b"msmc natnet_server"
CLOCK_HZ = 1_000_000_000                # the high-resolution timestamps are in ns
DEFAULT_GROUP = "239.255.42.99"         # Motive's default multicast group
RB_TRACKED = 0x01


# -- a recorded trajectory -------------------------------------------------------------------------
@dataclass
class Trajectory:
    """Rigid-body samples in the mocap's own frame: time [s], position [m] (N, 3), quaternion w-x-y-z
    (body -> mocap frame, N x 4), tracked (N,) bool."""

    time: np.ndarray
    position: np.ndarray
    q: np.ndarray
    tracked: np.ndarray

    def __len__(self) -> int:
        return self.time.size

    def save(self, path: str | Path) -> None:
        """CSV rows t,x,y,z,qw,qx,qy,qz,tracked with a header line."""
        with open(path, "w", newline="") as fh:
            out = csv.writer(fh)
            out.writerow(["t", "x", "y", "z", "qw", "qx", "qy", "qz", "tracked"])
            for i in range(len(self)):
                out.writerow([repr(float(self.time[i])), *(repr(float(v)) for v in self.position[i]),
                              *(repr(float(v)) for v in self.q[i]), int(bool(self.tracked[i]))])

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        rows = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        if rows.shape[1] not in (8, 9) or not len(rows):
            raise ValueError(f"{path}: expected rows t,x,y,z,qw,qx,qy,qz[,tracked]")
        tracked = rows[:, 8] != 0 if rows.shape[1] == 9 else np.ones(len(rows), dtype=bool)
        return cls(rows[:, 0], rows[:, 1:4], rows[:, 4:8], tracked)


def circle_trajectory(duration: float = 20.0, rate_hz: float = 120.0, radius: float = 1.5, height: float = 1.5,
                      period: float = 10.0, roll_deg: float = 10.0, pitch_deg: float = -5.0) -> Trajectory:
    """A circle of ``radius`` at ``height`` [m] in a z-up mocap frame (x, y horizontal), counter-clockwise
    seen from above, one turn per ``period`` s; the body (FLU: x forward, y left, z up) faces along the
    path, banked by ``roll_deg`` about its forward axis and pitched by ``pitch_deg`` about its left axis."""
    t = np.arange(int(round(duration * rate_hz))) / rate_hz
    w = 2.0 * math.pi / period
    pos = np.stack([radius * np.cos(w * t), radius * np.sin(w * t), np.full_like(t, height)], axis=1)
    bank = euler_to_quat(math.radians(roll_deg), math.radians(pitch_deg), 0.0)   # about x, then y, of the body
    q = np.array([quat_multiply(euler_to_quat(0.0, 0.0, w * ti + 0.5 * math.pi), bank) for ti in t])
    return Trajectory(t, pos, q, np.ones(t.size, dtype=bool))


# -- packets -------------------------------------------------------------------------------------
def _packet(message_id: int, payload: bytes) -> bytes:
    return struct.pack("<HH", message_id, len(payload)) + payload


def server_info(data_port: int, group: str | None) -> bytes:
    """NAT_SERVERINFO: sSender (name[256], app version[4], NatNet version[4]) and the NatNet 3 server
    fields (clock frequency u64, data port u16, multicast flag u8, group address[4])."""
    name = APP_NAME[:255].ljust(256, b"\0")
    addr = socket.inet_aton(group) if group else b"\0\0\0\0"
    payload = (name + bytes(APP_VERSION) + bytes(NATNET_VERSION)
               + struct.pack("<QHB", CLOCK_HZ, data_port, 1 if group else 0) + addr)
    return _packet(NAT_SERVERINFO, payload)


def model_def(bodies: dict[str, int]) -> bytes:
    """NAT_MODELDEF with one rigid body description per body: name, id, parent id (-1), offset (0, 0, 0)
    and (NatNet 3) no markers."""
    payload = struct.pack("<i", len(bodies))
    for name, rb_id in bodies.items():
        payload += struct.pack("<i", DATASET_RIGID_BODY) + name.encode() + b"\0"
        payload += struct.pack("<iifffi", rb_id, -1, 0.0, 0.0, 0.0, 0)
    return _packet(NAT_MODELDEF, payload)


def frame_of_data(frame: int, bodies: list[tuple[int, np.ndarray, np.ndarray, bool]], timestamp: float) -> bytes:
    """NAT_FRAMEOFDATA (NatNet 3.x) with ``bodies`` = (id, position [m], q w-x-y-z, tracked)."""
    out = [struct.pack("<iii", frame, 0, 0)]                          # frame, marker sets, other markers
    out.append(struct.pack("<i", len(bodies)))
    for rb_id, p, q, tracked in bodies:
        if not tracked:
            p, q = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
        out.append(struct.pack("<i7ffh", rb_id, p[0], p[1], p[2], q[1], q[2], q[3], q[0], 0.0,
                               RB_TRACKED if tracked else 0))
    out.append(struct.pack("<iiii", 0, 0, 0, 0))                      # skeletons, labeled markers, plates, devices
    ticks = int(timestamp * CLOCK_HZ)
    out.append(struct.pack("<IIdQQQhi", 0, 0, timestamp, ticks, ticks, ticks, 0, 0))
    return _packet(NAT_FRAMEOFDATA, b"".join(out))


# -- the server ------------------------------------------------------------------------------------
class NatNetServer:
    """A NatNet server on ``host``: command port (answers in a thread), data port (frames from ``send``
    or ``play``). Port 0 picks a free one (``command_port``, ``data_port`` tell which). ``group`` None
    streams unicast to the clients that connected on the command port."""

    def __init__(self, bodies: dict[str, int], host: str = "127.0.0.1", command_port: int = 1510,
                 data_port: int = 1511, group: str | None = DEFAULT_GROUP):
        self.bodies = dict(bodies)
        self.host = host
        self.group = group
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind((host, command_port))
        self.cmd.settimeout(0.1)
        self.command_port = self.cmd.getsockname()[1]
        if data_port == 0:                 # a free port, for clients that bind it (multicast or unicast)
            probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            probe.bind((host, 0))
            data_port = probe.getsockname()[1]
            probe.close()
        self.data_port = data_port
        self.out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if group:
            self.out.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(host))
            self.out.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            self.out.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self.clients: set[str] = set()
        self.requests: dict[int, int] = {}      # message id -> count
        self.frames_sent = 0
        self.untracked: set[str] = set()       # bodies sent as not tracked, whatever the trajectory says
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._serve, name="natnet-command", daemon=True)
        self._player: threading.Thread | None = None

    def __enter__(self) -> NatNetServer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        for thread in (self._player, self._thread):
            if thread is not None and thread.is_alive():
                thread.join(2.0)
        self.cmd.close()
        self.out.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, sender = self.cmd.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if len(data) < 4:
                continue
            message = struct.unpack_from("<H", data)[0]
            self.requests[message] = self.requests.get(message, 0) + 1
            if message == NAT_CONNECT:
                with self._lock:
                    self.clients.add(sender[0])
                reply = server_info(self.data_port, self.group)
            elif message == NAT_REQUEST_MODELDEF:
                reply = model_def(self.bodies)
            elif message == NAT_KEEPALIVE:
                with self._lock:
                    self.clients.add(sender[0])
                continue
            elif message == NAT_DISCONNECT:
                with self._lock:
                    self.clients.discard(sender[0])
                continue
            else:
                reply = _packet(NAT_UNRECOGNIZED_REQUEST, b"")
            try:
                self.cmd.sendto(reply, sender)
            except OSError:
                pass

    def send(self, frame: int, poses: dict[str, tuple[np.ndarray, np.ndarray, bool]], timestamp: float) -> None:
        """One frame: ``poses`` = {body name: (position, q w-x-y-z, tracked)} in the mocap frame."""
        bodies = [(self.bodies[name], p, q, tracked and name not in self.untracked)
                  for name, (p, q, tracked) in poses.items()]
        packet = frame_of_data(frame, bodies, timestamp)
        with self._lock:
            targets = [(self.group, self.data_port)] if self.group else [(c, self.data_port) for c in self.clients]
        for target in targets:
            try:
                self.out.sendto(packet, target)
            except OSError:
                pass
        self.frames_sent += 1

    def play(self, trajectory: Trajectory, body: str | None = None, rate_hz: float | None = None,
             loop: bool = False, on_frame=None) -> threading.Thread:
        """Stream ``trajectory`` as ``body`` (default: the only one) in real time, in a thread; ``rate_hz``
        None takes the trajectory's own spacing. ``on_frame(index, before, after)`` is called after each send, with
        time.monotonic() just before and just after it."""
        body = body or next(iter(self.bodies))
        t = trajectory.time

        def run():
            start = time.monotonic()
            frame, offset = 0, 0.0
            while not self._stop.is_set():
                for i in range(len(trajectory)):
                    due = start + offset + (i / rate_hz if rate_hz else t[i] - t[0])
                    while not self._stop.is_set() and time.monotonic() < due:
                        time.sleep(max(min(due - time.monotonic(), 0.005), 0.0))
                    if self._stop.is_set():
                        return
                    before = time.monotonic()
                    self.send(frame, {body: (trajectory.position[i], trajectory.q[i], bool(trajectory.tracked[i]))},
                              before - start)
                    if on_frame is not None:
                        on_frame(i, before, time.monotonic())
                    frame += 1
                if not loop:
                    return
                offset += (len(trajectory) / rate_hz if rate_hz else t[-1] - t[0] + (t[1] - t[0] if len(t) > 1 else 0))

        self._player = threading.Thread(target=run, name="natnet-play", daemon=True)
        self._player.start()
        return self._player


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.natnet_server", description="A NatNet (OptiTrack) server "
                                "playing a recorded rigid-body trajectory on loopback.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--play", metavar="CSV", help="rows t,x,y,z,qw,qx,qy,qz[,tracked] (a header line first)")
    src.add_argument("--circle", type=float, metavar="SECONDS", help="a generated circle of this duration")
    p.add_argument("--body", default="drone", help="the rigid body's name (default drone)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--command-port", type=int, default=1510)
    p.add_argument("--data-port", type=int, default=1511)
    p.add_argument("--unicast", action="store_true", help="stream to connected clients instead of multicast")
    p.add_argument("--group", default=DEFAULT_GROUP, help=f"multicast group (default {DEFAULT_GROUP})")
    p.add_argument("--rate", type=float, default=120.0, help="frames per second for --circle (default 120)")
    p.add_argument("--loop", action="store_true", help="play the trajectory again and again")
    p.add_argument("--save", metavar="CSV", help="write the generated circle to this file as well")
    args = p.parse_args(argv)
    traj = Trajectory.load(args.play) if args.play else circle_trajectory(args.circle, args.rate)
    if args.save:
        traj.save(args.save)
    with NatNetServer({args.body: 1}, args.host, args.command_port, args.data_port,
                      None if args.unicast else args.group) as server:
        print(f"NatNet {'.'.join(map(str, NATNET_VERSION))} server: command {args.host}:{server.command_port}, "
              f"data {'unicast' if args.unicast else args.group}:{server.data_port}, body {args.body!r}, "
              f"{len(traj)} frames", flush=True)
        player = server.play(traj, args.body, loop=args.loop)
        try:
            while player.is_alive():
                player.join(0.5)
        except KeyboardInterrupt:
            pass
        print(f"sent {server.frames_sent} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
