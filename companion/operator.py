"""Operator output: timestamped lines on stdout, copied into the flight log, and the confirmation prompt."""

from __future__ import annotations

import time


class Operator:
    """Prints ``[seconds since start] text`` lines (none with ``quiet``); ``link`` copies them into the tlog."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet
        self.link = None
        self._t_start = time.monotonic()

    def say(self, text: str, log: bool = True) -> None:
        """One operator line; ``log`` also writes it to the tlog as our STATUSTEXT."""
        if not self.quiet:
            print(f"[{time.monotonic() - self._t_start:7.2f}] {text}", flush=True)
        if log and self.link is not None:
            self.link.log_statustext(text[:200])

    def phase(self, name: str, mission_time: float | None, boot_ms: int, code: int) -> None:
        """A phase line, and NAMED_VALUE_FLOAT "phase" = ``code`` in the tlog."""
        self.say(f"phase: {name}" + (f" (mission t = {mission_time:.2f} s)" if mission_time is not None else ""))
        if self.link is not None:
            self.link.log_named_value_float(boot_ms, "phase", float(code))

    @staticmethod
    def confirm(prompt: str) -> bool:
        """Ask on the terminal; only "y" or "yes" confirms (end of input and Ctrl-C do not)."""
        try:
            answer = input(prompt)
        except (EOFError, KeyboardInterrupt):
            return False
        return answer.strip().lower() in ("y", "yes")
