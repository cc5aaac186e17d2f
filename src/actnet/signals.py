"""Stopping a long-running command on SIGINT or SIGTERM.

A signal handler runs on the main thread between two bytecodes, possibly while that thread is
inside the previous handler. ``threading.Event.set`` takes a lock: a second signal arriving
while the first handler holds it (Ctrl-C, then a SIGTERM from a supervisor) makes the second
handler wait for a lock its own thread holds, forever. :class:`StopFlag` sets a plain
attribute instead, which no handler can block on.
"""

from __future__ import annotations

import signal
import time


class StopFlag:
    """Whether a stop was asked for: ``flag.install()``, then ``while not flag.is_set(): ...``."""

    def __init__(self) -> None:
        self.requested = False

    def set(self, *_signal_args) -> None:
        """Ask for a stop (also the signal handler: ``(signum, frame)`` are ignored)."""
        self.requested = True

    def is_set(self) -> bool:
        return self.requested

    def install(self, signals=(signal.SIGINT, signal.SIGTERM)) -> "StopFlag":
        """Make each of ``signals`` set the flag (on the main thread)."""
        for sig in signals:
            signal.signal(sig, self.set)
        return self

    def wait(self, timeout: float) -> bool:
        """Sleep up to ``timeout`` seconds, less once the flag is set; returns the flag."""
        end = time.monotonic() + timeout
        while not self.requested and (left := end - time.monotonic()) > 0:
            time.sleep(min(left, 0.05))
        return self.requested
