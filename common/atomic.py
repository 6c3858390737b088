"""Atomic file replacement: write a temporary file beside the target, fsync, rename over it.

A crash leaves either the old file or the new one, never half of one; readers polling the
file (the launcher's progress line, a restarted process) never see a partial write.
"""
from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import IO


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "wb", durable: bool = True, **open_kwargs) -> Iterator[IO]:
    """`with atomic_write(p) as f: f.write(...)` replaces p only if the block succeeds.

    durable=True also fsyncs the file and its folder (checkpoints, snapshots); False skips the
    fsyncs for files rewritten every second whose loss in a power cut is harmless (status)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, mode, **open_kwargs) as f:
            yield f
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    if durable:
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)          # make the rename itself durable
        finally:
            os.close(dir_fd)
