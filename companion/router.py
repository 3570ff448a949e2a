"""Routing of received messages to the companion's bookkeeping (``companion.system``).

Telemetry, heartbeats, landed state, command acks and STATUSTEXT count only from the
autopilot (its system and component); TIMESYNC replies only if they answer our requests.
Commands addressed to us get UNSUPPORTED; broadcast ones (PX4's gimbal manager) are ignored.
"""

from __future__ import annotations

import time
from typing import Callable

from companion.px4 import mavlink2
from companion.system import AutopilotStatus, CommandSender, Telemetry, TimeSync, is_autopilot_heartbeat

STATE_MESSAGES = ("ODOMETRY", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")


class StatusTextAssembler:
    """Whole STATUSTEXT texts: chunks with the same non-zero id are joined until one is shorter than 50."""

    CHUNK = 50

    def __init__(self):
        self._chunks: dict[int, str] = {}

    def add(self, msg) -> str | None:
        """The complete text once its last chunk arrived, else None."""
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
        chunk_id = getattr(msg, "id", 0)
        if not chunk_id:
            return text
        self._chunks[chunk_id] = self._chunks.get(chunk_id, "") + text
        if len(msg.text) >= self.CHUNK:
            return None
        return self._chunks.pop(chunk_id)


class MessageRouter:
    """``route(msg, now)`` updates status, telemetry, commands and time sync; True if a fresh state arrived.

    ``on_heartbeat(previous_mode, now)`` runs after every autopilot heartbeat, ``on_statustext(msg, text)``
    for every complete STATUSTEXT from the autopilot.
    """

    def __init__(self, link, status: AutopilotStatus, telemetry: Telemetry, commands: CommandSender,
                 timesync: TimeSync, on_heartbeat: Callable[[str, float], None],
                 on_statustext: Callable[[object, str], None]):
        self.link = link
        self.status = status
        self.telemetry = telemetry
        self.commands = commands
        self.timesync = timesync
        self.on_heartbeat = on_heartbeat
        self.on_statustext = on_statustext
        self.statustext = StatusTextAssembler()

    def route(self, msg, now: float) -> bool:
        kind = msg.get_type()
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        status = self.status
        from_autopilot = src_sys == status.system and src_comp == status.component
        if kind in STATE_MESSAGES:
            return from_autopilot and self.telemetry.update(msg)
        if kind == "HEARTBEAT":
            if from_autopilot and is_autopilot_heartbeat(msg):
                before = status.mode
                status.on_heartbeat(msg, now)
                self.on_heartbeat(before, now)
        elif kind == "EXTENDED_SYS_STATE":
            if from_autopilot:
                status.landed_state = msg.landed_state
        elif kind == "ATTITUDE_TARGET":
            if from_autopilot:
                status.thrust_setpoint = msg.thrust
        elif kind == "COMMAND_ACK":
            us = self.link.source
            ours = msg.target_system in (0, us[0]) and msg.target_component in (0, us[1])
            if from_autopilot and ours:
                self.commands.on_ack(msg, now)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                if from_autopilot:
                    self.link.send_timesync(time.monotonic_ns(), msg.ts1)
            else:
                self.timesync.on_message(msg.tc1, msg.ts1, time.monotonic_ns())
        elif kind == "STATUSTEXT":
            if from_autopilot:
                text = self.statustext.add(msg)
                if text is not None:
                    self.on_statustext(msg, text)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            us = self.link.source
            if msg.target_system == us[0] and msg.target_component == us[1]:
                self.link.send_command_ack(msg.command, mavlink2.MAV_RESULT_UNSUPPORTED, src_sys, src_comp)
        return False
