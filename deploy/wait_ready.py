"""Readiness markers: how the launcher learns that a service it started now serves.

Why files and not a Zenoh query: the launcher spawns its children with subprocess and holds
no Zenoh session (a process must never fork after opening one, and the launcher keeps
starting children for as long as the run lasts).

The contract, and the services' side of it (writing and removing a marker), is
common/readiness.py: the services may not import this room.  Here the launcher takes a
marker only with its child's pid, so one left behind by a crashed earlier run (or by
another instance) never counts.
"""
from __future__ import annotations

import subprocess
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rpf.common.readiness import read_marker
from rpf.common.shutdown import ShutdownFlag

__all__ = ["NotReadyError", "read_marker", "wait_ready"]


class NotReadyError(RuntimeError):
    """A started service exited (`exit_code`), or did not become ready in time (None)."""

    def __init__(self, message: str, exit_code: int | None = None):
        super().__init__(message)
        self.exit_code = exit_code


def wait_ready(marker: Path, proc: subprocess.Popen, timeout_s: float,
               shutdown: ShutdownFlag | None = None, poll_s: float = 0.05,
               depends_on: Mapping[str, subprocess.Popen] | None = None) -> dict[str, Any] | None:
    """Block until `marker` names `proc`'s pid; returns the marker's content.

    Returns None if `shutdown` is set first.  Raises NotReadyError if the process exits
    before it is ready, if one it needs (`depends_on`: name -> process, e.g. the learner
    needs replay) exits meanwhile, or after `timeout_s`.  A marker with another pid (a stale
    one) is ignored."""
    deadline = time.monotonic() + timeout_s
    while True:
        info = read_marker(marker)
        if info is not None and info.get("pid") == proc.pid:
            return info
        code = proc.poll()
        if code is not None:
            raise NotReadyError(f"pid {proc.pid} exited with code {code} before it was ready", code)
        for name, other in (depends_on or {}).items():
            if other.poll() is not None:
                raise NotReadyError(f"{name} (pid {other.pid}), which it needs, exited with code "
                                    f"{other.returncode} while it was starting")
        if time.monotonic() >= deadline:
            raise NotReadyError(f"pid {proc.pid} not ready after {timeout_s:g} s (no {marker})")
        if shutdown is not None:
            if shutdown.wait(poll_s):
                return None
        else:
            time.sleep(poll_s)
