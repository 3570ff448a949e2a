"""The flight log: a standard MAVLink telemetry log (.tlog) with the controller's signals.

Each record is an 8-byte big-endian unix time [us] followed by one raw MAVLink
packet (what pymavlink, mavlogdump.py, MAVExplorer and QGroundControl read). The
low bit of the timestamp is 1 for messages we sent or logged, 0 for received ones.
Writes go to a buffer that ``maybe_flush`` empties at least once a second.

Controller signals: one DEBUG_FLOAT_ARRAY per control step, name "MSMC",
array_id 1, time_usec = the autopilot's timestamp of the telemetry used [us since
boot]; ``data`` holds the fields of ``CONTROL_LAYOUT`` in order. Phase changes are
NAMED_VALUE_FLOAT "phase" with ``companion.flight.sequence.Phase.code``;
operator lines are STATUSTEXT. All of these come from our own system/component.
"""

from __future__ import annotations

import math
import os
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from companion.mavlink.px4 import mavlink2

CONTROL_ARRAY_NAME = "MSMC"
CONTROL_ARRAY_ID = 1
_DEBUG_ARRAY = mavlink2.MAVLink_debug_float_array_message
DEBUG_ARRAY_SIZE = _DEBUG_ARRAY.array_lengths[_DEBUG_ARRAY.fieldnames.index("data")]   # floats per record

# (name, width): desired/actual position [m, NED] and velocity [m/s, NED], MRPs (body to NED),
# sliding variables s1..s4, m_hat [kg], Xi_hat [kg m^2], T_d [N], omega_c [rad/s, FRD, as sent],
# normalised thrust (as sent), phase code, mission time [s], measured body rate [rad/s],
# omega_d [rad/s, desired frame], desired yaw [rad], saturation flag, telemetry-to-send latency [ms],
# d_hat [N, NED] and kv_hat [N/(m/s)] (NaN for the baselines), prediction horizon [ms], the controller's
# body torque tau_d [N m, FRD] (what the torque level sends, before normalisation).
CONTROL_LAYOUT = (
    ("pos_d", 3), ("pos", 3), ("vel_d", 3), ("vel", 3), ("sigma", 3), ("sigma_d", 3),
    ("s1", 3), ("s2", 3), ("s3", 3), ("s4", 3), ("m_hat", 1), ("xi_hat", 3), ("T_d", 1),
    ("omega_c", 3), ("thrust", 1), ("phase", 1), ("t_mission", 1), ("omega", 3), ("omega_d", 3),
    ("yaw_d", 1), ("saturated", 1), ("latency_ms", 1), ("d_hat", 3), ("kv_hat", 1), ("horizon_ms", 1),
    ("tau_d", 3),
)
CONTROL_INDEX: dict[str, slice] = {}
_i = 0
for _name, _n in CONTROL_LAYOUT:
    CONTROL_INDEX[_name] = slice(_i, _i + _n)
    _i += _n
CONTROL_SIZE = _i
assert CONTROL_SIZE <= DEBUG_ARRAY_SIZE


def control_columns() -> list[str]:
    """Column names of the layout, vectors expanded with _x/_y/_z."""
    cols = []
    for name, n in CONTROL_LAYOUT:
        if n == 1:
            cols.append(name)
        else:
            cols.extend(f"{name}_{axis}" for axis in "xyz")
    return cols


class LogError(OSError):
    """The flight log cannot be created (one line: the path and the reason)."""


class TlogWriter:
    """Buffered .tlog writer: ``write(usec, packet)``, ``maybe_flush()`` (>= 1 Hz), ``sync()``, ``close()``.

    A log that cannot be created raises ``LogError``. A write that fails later (disk full, file size
    limit) sets ``error`` (one line) and ends the writing; the caller decides (the companion never
    arms without a log, and lands when it loses it in flight).
    """

    def __init__(self, path: str | Path, flush_period: float = 0.5):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("wb", buffering=1 << 16)
        except OSError as exc:
            raise LogError(f"cannot create the flight log {self.path}: {exc.strerror or exc}") from None
        self._flush_period = flush_period
        self._last_flush = time.monotonic()
        self.records = 0
        self.error: str | None = None

    def _fail(self, exc: OSError) -> None:
        self.error = f"cannot write the flight log {self.path}: {exc.strerror or exc}"
        fh, self._fh = self._fh, None
        try:
            fh.close()
        except OSError:
            pass

    def write(self, usec: int, packet: bytes) -> None:
        if self._fh is None:
            return
        try:
            self._fh.write(usec.to_bytes(8, "big"))
            self._fh.write(packet)
        except OSError as exc:
            self._fail(exc)
            return
        self.records += 1

    def maybe_flush(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if self._fh is not None and now - self._last_flush >= self._flush_period:
            try:
                self._fh.flush()
            except OSError as exc:
                self._fail(exc)
            self._last_flush = now

    def sync(self) -> bool:
        """Write everything so far through to the disk; False (and ``error``) if that failed."""
        if self._fh is not None:
            try:
                self._fh.flush()
                os.fsync(self._fh.fileno())
            except OSError as exc:
                self._fail(exc)
        return self.error is None

    def close(self) -> None:
        if self._fh is not None:
            try:
                self._fh.flush()
                self._fh.close()
            except OSError as exc:
                self._fail(exc)
            self._fh = None


def tlog_frames(path: str | Path):
    """(record time [us, unix, the low bit marking ours], message id, whole frame, header length) of every
    record of a .tlog, in order, up to the last whole record (a log cut off by a killed process)."""
    from companion.mavlink import codec
    data = Path(path).read_bytes()
    i, n = 0, len(data)
    while i + 8 + codec.HEADER_V1 <= n:
        j = i + 8
        magic, length = data[j], data[j + 1]
        if magic == codec.MAGIC_V2:
            header = codec.HEADER_V2
            size = header + length + 2 + (codec.SIGNATURE_LEN if data[j + 2] & codec.IFLAG_SIGNED else 0)
            msg_id = data[j + 7] | (data[j + 8] << 8) | (data[j + 9] << 16) if j + header <= n else -1
        elif magic == codec.MAGIC_V1:
            header = codec.HEADER_V1
            size = header + length + 2
            msg_id = data[j + 5]
        else:
            return                                # not a tlog record: the file is damaged from here on
        if j + size > n:
            return
        yield int.from_bytes(data[i:j], "big"), msg_id, data[j:j + size], header
        i = j + size


def read_control(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(autopilot time [s], records [n, DEBUG_ARRAY_SIZE]) of every control step in a .tlog, in order.

    Fast (companion.mavlink.codec, no pymavlink): hours of flight read in seconds. A log cut off by a killed
    process reads up to its last whole record.
    """
    from companion.mavlink import codec
    decoder = codec.Decoder()
    times, rows = [], []
    array_id = mavlink2.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY
    name = CONTROL_ARRAY_NAME.encode()
    for _, msg_id, frame, header in tlog_frames(path):
        if msg_id == array_id:
            msg = decoder.decode(msg_id, frame, header)
            if msg.name == name and msg.array_id == CONTROL_ARRAY_ID:
                times.append(msg.time_usec * 1e-6)
                rows.append(msg.data)
    return np.array(times), np.array(rows, dtype=np.float64).reshape(-1, DEBUG_ARRAY_SIZE)


def new_log_path(log_dir: str | Path) -> Path:
    """LOG_DIR/<UTC timestamp>.tlog, unique within the directory."""
    stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H-%M-%S.%fZ")
    return Path(log_dir) / f"{stamp}.tlog"


class ControlRecord:
    """One control step's signals in ``CONTROL_LAYOUT`` order, in a reusable array the size of
    DEBUG_FLOAT_ARRAY's ``data`` (no allocation per step); unset fields are NaN."""

    def __init__(self):
        self.data = np.full(DEBUG_ARRAY_SIZE, math.nan)

    def clear(self) -> None:
        self.data[:] = math.nan

    def set(self, name: str, value) -> None:
        self.data[CONTROL_INDEX[name]] = value

    def get(self, name: str) -> np.ndarray:
        """The field ``name`` (a view; length 1 for scalars)."""
        return self.data[CONTROL_INDEX[name]]
