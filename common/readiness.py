"""Readiness markers, the services' side: how a service tells its launcher that it serves.

Why files and not a Zenoh query: the launcher (deploy/launcher.py) spawns its children with
subprocess and holds no Zenoh session (a process must never fork after opening one).  Once
its subscribers and queryables are declared and it serves, a service writes
RUN_DIR/status/<role>.ready (`RunDir.ready_marker`) atomically, a JSON object
{"role", "pid", "endpoints"}, and removes it on a clean stop if it is still its own.  The
launcher takes a marker only with its child's pid (deploy/wait_ready.wait_ready), so one left
behind by a crashed earlier run, or written by another instance, never counts.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from rpf.common.atomic import atomic_write
from rpf.common.run_dir import RunDir


def mark_ready(run_dir: RunDir, role: str, endpoints: dict[str, Any]) -> Path:
    """Write this process's marker for `role`; returns its path."""
    path = run_dir.ready_marker(role)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "w", durable=False) as f:     # losing it in a power cut is harmless
        f.write(json.dumps({"role": role, "pid": os.getpid(), "endpoints": endpoints}))
    return path


def clear_ready(run_dir: RunDir, role: str) -> None:
    """Remove the marker for `role` if this process wrote it (a newer instance's stays)."""
    path = run_dir.ready_marker(role)
    info = read_marker(path)
    if info is not None and info.get("pid") == os.getpid():
        path.unlink(missing_ok=True)


def read_marker(path: Path) -> dict[str, Any] | None:
    """The marker's content, or None if there is none (or it is not a marker)."""
    try:
        info = json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return info if isinstance(info, dict) else None
