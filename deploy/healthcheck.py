"""Container health check: does this container's service serve?  (docker-compose.yml)

    python -m rpf.deploy.healthcheck ROLE [--run-dir DIR] [--pid PID]

Exit 0 when RUN_DIR/status/ROLE.ready (common/readiness.py: the service writes it once it
serves and removes it when it stops) names PID (default 1, a container's main process) and
was written after that process started; exit 1 otherwise, with the reason on stdout (Docker
and podman keep the last outputs in `inspect`).

Why the start-time check: in a container every service is PID 1, so the launcher's rule (a
marker counts only with its child's pid, deploy/wait_ready.py) cannot tell a restarted service
from the marker its SIGKILLed predecessor left behind on the named volume.  A marker older
than the process is that predecessor's.  Imports nothing heavy: it runs every few seconds.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from rpf.common.readiness import read_marker
from rpf.common.run_dir import RunDir

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def process_start_time(pid: int) -> float:
    """Wall-clock start time of `pid` (to ~10 ms), from /proc; OSError if there is no such process.

    /proc/PID/stat gives the start in clock ticks since boot and /proc/uptime the time since
    boot now, both with 10 ms resolution (btime in /proc/stat is whole seconds only)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    start_ticks = int(stat.rsplit(")", 1)[1].split()[19])      # field 22, after comm's ")"
    uptime = float(Path("/proc/uptime").read_text().split()[0])
    return time.time() - uptime + start_ticks / CLOCK_TICKS


def check(run_dir: RunDir, role: str, pid: int = 1) -> str | None:
    """None when `role`'s marker is `pid`'s own and no older than it, else why not."""
    marker = run_dir.ready_marker(role)
    info = read_marker(marker)
    if info is None:
        return f"no readiness marker {marker}"
    if info.get("role") != role or info.get("pid") != pid:
        return f"{marker} names {info.get('role')!r} pid {info.get('pid')!r}, not {role!r} pid {pid}"
    try:
        started = process_start_time(pid)
        written = marker.stat().st_mtime
    except (OSError, ValueError, IndexError) as e:
        return f"cannot compare {marker} with process {pid}: {e}"
    if written < started:
        return f"{marker} is older than process {pid}: left by an earlier instance"
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="rpf-healthcheck", description=__doc__.splitlines()[0])
    p.add_argument("role", help="the service: replay or learner")
    p.add_argument("--run-dir", default="/data/run", help="the run directory (default /data/run)")
    p.add_argument("--pid", type=int, default=1, help="the service's pid (default 1: the container's main process)")
    args = p.parse_args(argv)
    why = check(RunDir(args.run_dir), args.role, args.pid)
    print(f"{args.role}: {why or 'serving'}")
    return 0 if why is None else 1


if __name__ == "__main__":
    sys.exit(main())
