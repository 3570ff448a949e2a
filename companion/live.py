"""``--live-udp``: each control step's signals as one JSON datagram (PlotJuggler's UDP server)."""

from __future__ import annotations

import json
import socket

import numpy as np

from companion.flightlog import ControlRecord

VECTORS = ("pos", "pos_d", "omega_c", "s1", "s2")


class LiveStream:
    """Sends ``timestamp``, ``phase``, ``thrust`` and, where finite, the vectors as ``{x, y, z}``;
    ``m_hat`` and ``error`` on controller steps. Lost datagrams are never an error."""

    def __init__(self, address: tuple[str, int]):
        self.address = address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)

    def send(self, t: float, phase: str, record: ControlRecord, controlled: bool, error: float) -> None:
        payload = {"timestamp": t, "phase": str(phase), "thrust": float(record.get("thrust")[0])}
        for name in VECTORS:
            v = record.get(name)
            if np.isfinite(v).all():
                payload[name] = {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}
        if controlled:
            payload["m_hat"] = float(record.get("m_hat")[0])
            payload["error"] = error
        try:
            self.sock.sendto(json.dumps(payload).encode(), self.address)
        except OSError:
            pass

    def close(self) -> None:
        self.sock.close()
