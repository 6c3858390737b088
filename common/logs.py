"""Stdlib logging with the process role in every line."""
from __future__ import annotations

import logging
import sys
import time


class StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is when a record is emitted, not the stream of setup time.

    Why: a handler bound to the sys.stderr of its setup keeps writing to that object after
    someone replaces it.  pytest's capture replaces sys.stderr per test and closes the old one,
    so a role's main() run inside a test left a handler that raised "I/O operation on closed
    file" (--- Logging error ---) at every later log line of the session."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:       # logging.StreamHandler.__init__ assigns it
        pass


def setup_logging(role: str, level: str = "INFO", file: str | None = None) -> logging.Logger:
    """Configure the root logger once per process; every line names `role`."""
    fmt = logging.Formatter(f"%(asctime)s {role} %(levelname)s %(name)s: %(message)s")
    root = logging.getLogger()
    for old in root.handlers:
        old.close()
    root.handlers.clear()
    handler: logging.Handler = StderrHandler()
    handler.setFormatter(fmt)
    root.addHandler(handler)
    if file:
        fh = logging.FileHandler(file)
        fh.setFormatter(fmt)
        root.addHandler(fh)
    root.setLevel(level.upper())
    return logging.getLogger(f"rpf.{role}")


class RateLimitedLog:
    """Logs at most once per `period_s` per key; counts what it swallowed.

    Services log rejected messages through this so a flood of bad input cannot flood the log.
    """

    def __init__(self, logger: logging.Logger, period_s: float = 5.0):
        self._logger = logger
        self._period = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, key: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) >= self._period:
            extra = self._suppressed.pop(key, 0)
            suffix = f" ({extra} similar suppressed)" if extra else ""
            self._logger.warning(msg + suffix, *args)
            self._last[key] = now
        else:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
