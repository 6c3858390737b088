"""Start, watch and stop child processes: the generic part of the one-command local run.

Children are separate commands (never forks of a process holding a Zenoh session).  A child
that dies is logged and restarted with a back-off; on shutdown children are stopped in the
given order with SIGTERM, then SIGKILL after a grace period.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)


@dataclass
class ChildSpec:
    name: str
    argv: list[str]
    restart: bool = True


@dataclass
class _Child:
    spec: ChildSpec
    proc: subprocess.Popen | None = None
    restarts: int = 0
    next_start: float = 0.0
    started_at: float = 0.0
    exit_codes: list[int] = field(default_factory=list)


class Supervisor:
    """Keeps every child running until `stop_all`; a child that exits non-zero or is killed is
    restarted, one that exits 0 has finished its work and stays stopped.  A child stopped by a
    signal from outside exits 128 + signum after its clean stop (common/shutdown.py), so it
    is restarted too: only the learner's "reached total_transitions" (exit 0) ends a run."""

    def __init__(self, specs: list[ChildSpec], log_dir: Path, max_backoff_s: float = 10.0,
                 env: dict[str, str] | None = None):
        self._children = {s.name: _Child(s) for s in specs}
        if len(self._children) != len(specs):
            raise ValueError("child names must be unique")
        self._log_dir = Path(log_dir)
        self._log_dir.mkdir(parents=True, exist_ok=True)
        self._max_backoff = max_backoff_s
        self._env = {**os.environ, **(env or {})}
        self._stopping = False

    def _start(self, child: _Child) -> None:
        out = open(self._log_dir / f"{child.spec.name}.log", "ab")
        child.proc = subprocess.Popen(child.spec.argv, stdout=out, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, env=self._env,
                                      start_new_session=True)  # Ctrl-C reaches only us
        out.close()
        child.started_at = time.monotonic()
        log.info("started %s (pid %d)", child.spec.name, child.proc.pid)

    def start(self, name: str) -> None:
        self._start(self._children[name])

    def process(self, name: str) -> subprocess.Popen | None:
        """The child's current process (None before its start or after it was reaped), for
        a caller that watches it without restarting it (the launcher's readiness wait)."""
        return self._children[name].proc

    def pid(self, name: str) -> int | None:
        proc = self._children[name].proc
        return proc.pid if proc is not None and proc.poll() is None else None

    def restarts(self, name: str) -> int:
        return self._children[name].restarts

    def metrics_state(self) -> dict[str, dict[str, int]]:
        """Restarts and liveness per child for rpf-train's /metrics.  Read on the scrape thread,
        so it only looks (returncode as the last poll() saw it) and never reaps a child."""
        children = list(self._children.items())
        return {"restarts": {n: c.restarts for n, c in children},
                "up": {n: int(c.proc is not None and c.proc.returncode is None) for n, c in children}}

    def poll(self) -> list[str]:
        """Restart dead children whose back-off has passed; returns names that died now."""
        died = []
        now = time.monotonic()
        for child in self._children.values():
            if child.proc is None:
                if child.next_start and now >= child.next_start and not self._stopping:
                    child.next_start = 0.0
                    self._start(child)
                continue
            code = child.proc.poll()
            if code is None:
                continue
            child.proc = None
            child.exit_codes.append(code)
            died.append(child.spec.name)
            if self._stopping:
                continue
            if code == 0:
                log.info("%s finished (exit code 0)", child.spec.name)
                continue
            if not child.spec.restart:
                log.error("%s exited with code %d; not restarting", child.spec.name, code)
                continue
            # Back off when a child keeps dying right after its start.
            uptime = now - child.started_at
            child.restarts += 1
            delay = 0.5 if uptime > 30 else min(self._max_backoff, 0.5 * 2 ** min(child.restarts, 5))
            child.next_start = now + delay
            log.warning("%s died with exit code %d after %.1f s; restart #%d in %.1f s",
                        child.spec.name, code, uptime, child.restarts, delay)
        return died

    def finished(self, name: str) -> bool:
        child = self._children[name]
        return child.proc is None and not child.next_start and bool(child.exit_codes) \
            and child.exit_codes[-1] == 0

    def alive(self, name: str) -> bool:
        proc = self._children[name].proc
        return proc is not None and proc.poll() is None

    def stop(self, name: str, timeout_s: float = 30.0) -> int | None:
        """SIGTERM one child and wait for it; SIGKILL when it overstays."""
        child = self._children[name]
        child.next_start = 0.0
        proc = child.proc
        if proc is None or proc.poll() is not None:
            return None if proc is None else proc.returncode
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.error("%s ignored SIGTERM for %.0f s; killing it", name, timeout_s)
            proc.kill()
            code = proc.wait()
        log.info("stopped %s (exit code %d)", name, code)
        child.proc = None
        return code

    def stop_all(self, order: list[str], timeout_s: float = 30.0) -> dict[str, int | None]:
        self._stopping = True
        return {name: self.stop(name, timeout_s) for name in order}
