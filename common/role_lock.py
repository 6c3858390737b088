"""One replay service and one learner per run directory.

Why: two learners in one run would both write episodes.csv and checkpoints into the same
folder, and two replay services would split the actors' transitions and the learner's
samples between them.  Each service holds an exclusive flock on run_dir/status/<role>.lock for
its whole life; the kernel drops it when the process ends in any way, so a SIGKILLed service
leaves no stale lock and its restart takes it at once.
"""
from __future__ import annotations

import fcntl
import os

from rpf.common.run_dir import RunDir


class RoleLockError(RuntimeError):
    """Another process of this role holds the run directory; the message names it."""


class RoleLock:
    def __init__(self, run_dir: RunDir, role: str):
        self.path = run_dir.status_dir / f"{role}.lock"
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:            # a read-only or unwritable run directory: say where
            raise RoleLockError(f"cannot write {self.path}: {e.strerror}; the run directory must be "
                                f"writable") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self._fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(self._fd)
            raise RoleLockError(f"run_dir {run_dir.root}: another {role} (pid {holder}) is running there; "
                                f"one {role} per run (a second run needs its own run_dir)") from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)          # closing the descriptor drops the lock
            self._fd = -1
