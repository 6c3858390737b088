"""Clean shutdown on SIGINT/SIGTERM: handlers only set a flag the main loop polls.

A service stopped by a signal still exits non-zero, 128 + the signal's number (the shell's
convention: 143 for SIGTERM, 130 for SIGINT), after its clean stop: exit 0 means "my work is
done" (the learner reached total_transitions, an evaluator evaluated the last checkpoint),
so a supervisor restarts a service that someone else stopped instead of taking it for
finished (rpf-train's supervisor, compose's `restart: on-failure`)."""
from __future__ import annotations

import logging
import signal
import threading

log = logging.getLogger(__name__)


class ShutdownFlag:
    """Set by SIGINT or SIGTERM.  `wait(t)` sleeps up to t seconds, waking early on a signal."""

    def __init__(self, install: bool = True):
        self._event = threading.Event()
        self.signal_name: str | None = None
        self.signum: int | None = None
        if install:
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._handle)

    def _handle(self, signum: int, _frame: object) -> None:
        self.signal_name = signal.Signals(signum).name
        self.signum = int(signum)
        if self._event.is_set():
            log.warning("second %s: already shutting down", self.signal_name)
        self._event.set()

    def set(self) -> None:
        self._event.set()

    def __bool__(self) -> bool:
        return self._event.is_set()

    @property
    def requested(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float) -> bool:
        return self._event.wait(timeout)

    def exit_code(self, done: int = 0) -> int:
        """What the process returns: 128 + signum after a signal, else `done`."""
        return 128 + self.signum if self.signum is not None else done
