"""Clean shutdown on SIGINT/SIGTERM: handlers only set a flag the main loop polls."""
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
        if install:
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._handle)

    def _handle(self, signum: int, _frame: object) -> None:
        self.signal_name = signal.Signals(signum).name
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
