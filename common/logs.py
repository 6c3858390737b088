"""Stdlib logging with the process role in every line."""
from __future__ import annotations

import logging
import sys
import time


def setup_logging(role: str, level: str = "INFO", file: str | None = None) -> logging.Logger:
    """Configure the root logger once per process; every line names `role`."""
    fmt = logging.Formatter(f"%(asctime)s {role} %(levelname)s %(name)s: %(message)s")
    root = logging.getLogger()
    root.handlers.clear()
    handler: logging.Handler = logging.StreamHandler(sys.stderr)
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
