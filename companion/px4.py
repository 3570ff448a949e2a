"""PX4 over MAVLink: its custom modes and the MAVLink enums both sides use.

The one table of PX4 modes for the companion, the mock and the tests. A PX4 HEARTBEAT's
``custom_mode`` is ``(sub << 24) | (main << 16)`` (facts section 4); main and AUTO sub-mode
numbers are pymavlink's ``PX4_CUSTOM_*`` constants where it has them. MAV_RESULT, MAV_CMD,
MAV_MODE_FLAG and the other MAVLink enums are pymavlink's (``mavlink2`` below).
"""

from __future__ import annotations

import os
from enum import Enum

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MAVLINK_DIALECT", "common")   # mavutil would load every dialect ("all") at import
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

MAIN_AUTO = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
MAIN_MODE_NAMES = {
    mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL: "MANUAL", mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL: "ALTCTL",
    mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL: "POSCTL", MAIN_AUTO: "AUTO",
    mavutil.PX4_CUSTOM_MAIN_MODE_ACRO: "ACRO", mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD: "OFFBOARD",
    mavutil.PX4_CUSTOM_MAIN_MODE_STABILIZED: "STABILIZED", mavutil.PX4_CUSTOM_MAIN_MODE_RATTITUDE: "RATTITUDE",
    10: "TERMINATION", 11: "ALTITUDE_CRUISE",        # not in pymavlink (px4_custom_mode.h)
}
AUTO_SUB_MODE_NAMES = {
    mavutil.PX4_CUSTOM_SUB_MODE_AUTO_READY: "READY", mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF: "TAKEOFF",
    mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER: "LOITER", mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION: "MISSION",
    mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL: "RTL", mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND: "LAND",
    mavutil.PX4_CUSTOM_SUB_MODE_AUTO_FOLLOW_TARGET: "FOLLOW_TARGET",
    9: "PRECLAND", 10: "VTOL_TAKEOFF",               # not in pymavlink
}


def custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT custom_mode of a PX4 main/sub mode."""
    return (sub << 24) | (main << 16)


def split_custom_mode(value: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    return (value >> 16) & 0xFF, (value >> 24) & 0xFF


class Mode(Enum):
    """The PX4 modes the companion commands and the mock flies, valued (main, sub)."""

    HOLD = (MAIN_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER)
    POSCTL = (mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL, 0)
    OFFBOARD = (mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD, 0)
    LAND = (MAIN_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND)
    RTL = (MAIN_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL)
    TAKEOFF = (MAIN_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF)

    @property
    def main(self) -> int:
        return self.value[0]

    @property
    def sub(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        return custom_mode(*self.value)

    @property
    def label(self) -> str:
        """The name PX4's ground stations show."""
        return _LABELS[self]

    def matches(self, main: int, sub: int) -> bool:
        """True if a heartbeat's (main, sub) is this mode (sub-modes count under AUTO only)."""
        return main == self.main and (main != MAIN_AUTO or sub == self.sub)


_LABELS = {Mode.HOLD: "Hold", Mode.POSCTL: "Position", Mode.OFFBOARD: "Offboard", Mode.LAND: "Land",
           Mode.RTL: "Return", Mode.TAKEOFF: "Takeoff"}


def mode_name(base_mode: int, value: int) -> tuple[int, int, str]:
    """(main, sub, name) of a PX4 heartbeat; name "UNKNOWN" without the custom-mode flag."""
    if not base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return 0, 0, "UNKNOWN"
    main, sub = split_custom_mode(value)
    name = MAIN_MODE_NAMES.get(main, f"MODE{main}")
    if main == MAIN_AUTO:
        name = "HOLD" if Mode.HOLD.matches(main, sub) else "AUTO." + AUTO_SUB_MODE_NAMES.get(sub, str(sub))
    return main, sub, name
