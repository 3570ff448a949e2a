"""PX4 parameters over MAVLink: PARAM_SET and read-back with PX4's wire encoding.

PX4 carries every parameter in PARAM_VALUE/PARAM_SET's float field: REAL32 values as floats,
INT32 values byte-copied into the float (PX4's ``src/modules/mavlink/mavlink_parameters.cpp``), so an INT32 11
travels as the float whose bytes are 0x0000000b. ``encode``/``decode`` are that mapping;
``ParamClient`` writes and reads named parameters with retries and checks each reply's type.
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
TYPE_NAMES = {MAV_PARAM_TYPE_INT32: "INT32", MAV_PARAM_TYPE_REAL32: "REAL32"}


class ParamError(RuntimeError):
    """A parameter could not be written or read back as asked (one line naming it)."""


@dataclass(frozen=True)
class ParamValue:
    """A parameter's value with its PX4 type (MAV_PARAM_TYPE_INT32 or _REAL32)."""

    value: int | float
    param_type: int

    def matches(self, other: ParamValue) -> bool:
        if self.param_type != other.param_type:
            return False
        if self.param_type == MAV_PARAM_TYPE_INT32:
            return int(self.value) == int(other.value)
        return math.isclose(float(self.value), float(other.value), rel_tol=1e-6, abs_tol=1e-9)


def encode(value: int | float, param_type: int) -> float:
    """The float PX4 expects in PARAM_SET for ``value`` of ``param_type``."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    if param_type == MAV_PARAM_TYPE_REAL32:
        return float(value)
    raise ValueError(f"unsupported parameter type {param_type} (PX4 uses INT32 {MAV_PARAM_TYPE_INT32} "
                     f"and REAL32 {MAV_PARAM_TYPE_REAL32})")


def decode(raw: float, param_type: int) -> int | float:
    """The value behind PARAM_VALUE's float field ``raw`` of ``param_type``."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<i", struct.pack("<f", raw))[0]
    if param_type == MAV_PARAM_TYPE_REAL32:
        return float(struct.unpack("<f", struct.pack("<f", raw))[0])
    raise ValueError(f"unsupported parameter type {param_type}")


def _name(msg) -> str:
    pid = msg.param_id
    if isinstance(pid, (bytes, bytearray)):
        pid = pid.decode("ascii", "replace")
    return pid.rstrip("\x00")


class ParamClient:
    """Writes and reads PX4 parameters by name on a ``companion.mavlink.link.MavLink`` aimed at the autopilot.

    Each request is resent every ``timeout`` s until PX4's PARAM_VALUE for it arrives, at most
    ``retries`` times; PX4 does not answer for a parameter it does not have.
    """

    def __init__(self, link, timeout: float = 0.5, retries: int = 6, clock=time.monotonic):
        self.link = link
        self.timeout = timeout
        self.retries = retries
        self.clock = clock

    def _replies(self, wait: float) -> list:
        self.link.wait(wait)
        target = (self.link.target_system, self.link.target_component)
        return [m for m in self.link.receive()
                if m.get_type() == "PARAM_VALUE" and (m.get_srcSystem(), m.get_srcComponent()) == target]

    def _exchange(self, names: list[str], send, done, missing_ok: bool = False) -> dict[str, ParamValue]:
        """Send ``send(name, attempt)`` for each name until ``done(name, ParamValue)``; the replies by name.
        A name unanswered after every retry is an error, or (``missing_ok``) left out of the replies."""
        got: dict[str, ParamValue] = {}
        pending = {name: 0 for name in names}
        last_sent = {}
        while pending:
            now = self.clock()
            for name, attempts in list(pending.items()):
                if now - last_sent.get(name, -math.inf) < self.timeout:
                    continue
                if attempts > self.retries and missing_ok:
                    del pending[name]
                    continue
                if attempts > self.retries:
                    raise ParamError(f"{name}: no answer from system {self.link.target_system} after "
                                     f"{attempts} requests (not a parameter of this PX4?)")
                send(name, attempts)
                pending[name] = attempts + 1
                last_sent[name] = now
            for msg in self._replies(0.02):
                name = _name(msg)
                if name not in pending:
                    continue
                value = ParamValue(decode(msg.param_value, msg.param_type), msg.param_type)
                got[name] = value
                if done(name, value):
                    del pending[name]
        return got

    def read(self, names, missing_ok: bool = False) -> dict[str, ParamValue]:
        """Current values of ``names`` as PX4 reports them; with ``missing_ok`` those PX4 lacks are left out."""
        return self._exchange(list(names), lambda name, attempt: self.link.send_param_request_read(name),
                              lambda name, value: True, missing_ok)

    def write(self, params: dict[str, ParamValue]) -> dict[str, ParamValue]:
        """PARAM_SET every parameter with its type; done when PX4 reports each with the new value.

        Retries alternate a read with the set, so a reply lost (or none sent for an unchanged
        value) costs one period. A parameter whose PX4 type differs from the requested one is an
        error (PX4 refuses it).
        """
        def send(name: str, attempt: int) -> None:
            want = params[name]
            if attempt % 2:
                self.link.send_param_request_read(name)
            else:
                self.link.send_param_set(name, encode(want.value, want.param_type), want.param_type)

        def done(name: str, value: ParamValue) -> bool:
            want = params[name]
            if value.param_type != want.param_type:
                raise ParamError(f"{name}: PX4 has it as {TYPE_NAMES.get(value.param_type, value.param_type)}, "
                                 f"requested {TYPE_NAMES.get(want.param_type, want.param_type)}")
            return want.matches(value)

        return self._exchange(list(params), send, done)

    def verify(self, params: dict[str, ParamValue]) -> dict[str, tuple[ParamValue, ParamValue]]:
        """{name: (wanted, on the vehicle)} of every parameter that differs; empty when all match."""
        current = self.read(params)
        return {name: (want, current[name]) for name, want in params.items() if not want.matches(current[name])}
