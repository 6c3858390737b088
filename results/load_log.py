"""The machine's load beside long runs: one line a minute into each run's RUN/load.log.

    .venv/bin/python results/load_log.py runs/grid5m/rpf_seed2 [runs/grid5m/rpf_seed3 ...] [--every 60]

Why: a run's wall time means little without the load it ran under (this host has 2 cores, and
tests, benchmarks and other runs share them), and the closing notes and RESULTS.md give both.
Each line is the 1-, 5- and 15-minute load averages and the run's newest checkpoint:

    2026-12-25T11:13:19Z load=4.98,5.26,5.33 transitions=700016

(`transitions=` is empty before the first checkpoint).  Start it beside the runs (setsid nohup ...
&), stop it with SIGINT or SIGTERM; it appends, so a run resumed on the same machine, or restored
with its load.log (in_progress.py --restore), goes on with one file.  `wall_time.py` summarises
it.  Linux only (/proc/loadavg).
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

from rpf.common.run_dir import RunDir

LOADAVG = Path("/proc/loadavg")


def load_line(run: Path) -> str:
    """One line of RUN/load.log for the present moment."""
    loads = LOADAVG.read_text().split()[:3]
    newest = RunDir(run).list_checkpoints()
    stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    return f"{stamp} load={','.join(loads)} transitions={newest[-1][0] if newest else ''}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run directories (each gets RUN/load.log)")
    ap.add_argument("--every", type=float, default=60.0, help="seconds between lines (default 60)")
    ap.add_argument("--once", action="store_true", help="write one line to each and exit")
    args = ap.parse_args(argv)
    if args.every <= 0:
        ap.error(f"--every must be positive, got {args.every}")
    missing = [str(r) for r in args.runs if not r.is_dir()]
    if missing:
        print(f"load_log: not a directory: {', '.join(missing)}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while True:
        for run in args.runs:
            with open(RunDir(run).load_log, "a") as f:
                f.write(load_line(run) + "\n")
        if args.once or stop.wait(args.every):
            return 0


if __name__ == "__main__":
    sys.exit(main())
