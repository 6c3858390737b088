"""Wall time of a training run over all its starts, from its launcher log (run_dir/logs/train.log).

    .venv/bin/python results/wall_time.py runs/rpf5m_s0 [runs/dqn5m_s0 ...]

A long run is stopped and resumed (`--resume`), so its wall time is the sum over its starts: each
from the launcher's "run <dir>: ..." line to the last line it logged before the next start (the
gaps between starts, when nothing ran, are not counted).  Prints, per run, the starts, the
transitions reached, the summed wall time and the mean rate over it.
"""
from __future__ import annotations

import argparse
import re
import sys
from datetime import datetime
from pathlib import Path

STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),\d+ ")
START = re.compile(r"rpf\.deploy\.launcher: run \S+(?: \(id \w+\))?: ")
PROGRESS = re.compile(r"rpf\.deploy\.launcher: (\d+)/(\d+) transitions")
FINISHED = re.compile(r"learner finished: (\d+) transitions")


def starts(log: Path) -> list[tuple[datetime, datetime, int]]:
    """(first, last time stamp, newest transition count) of each start in a launcher log."""
    out: list[list] = []
    for line in log.read_text(errors="replace").splitlines():
        m = STAMP.match(line)
        if m is None:
            continue
        t = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S")
        if START.search(line):
            out.append([t, t, out[-1][2] if out else 0])
        elif out:
            out[-1][1] = t
            p = PROGRESS.search(line) or FINISHED.search(line)
            if p:
                out[-1][2] = int(p.group(1))
    return [(a, b, n) for a, b, n in out]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run directories")
    args = ap.parse_args(argv)
    print("| run | starts | transitions | wall time | mean rate |")
    print("| --- | --- | --- | --- | --- |")
    for run in args.runs:
        log = run / "logs" / "train.log"
        if not log.is_file():
            print(f"{log}: no launcher log", file=sys.stderr)
            return 1
        segs = starts(log)
        wall = sum((b - a).total_seconds() for a, b, _ in segs)
        reached = max((n for _, _, n in segs), default=0)
        rate = f"{reached / wall:,.0f}/s" if wall > 0 else "-"
        print(f"| {run} | {len(segs)} | {reached:,} | {wall / 3600:.2f} h | {rate} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
