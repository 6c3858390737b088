"""Wall time of a training run over all its starts, from its launcher log (run_dir/logs/train.log).

    .venv/bin/python results/wall_time.py runs/rpf5m_s0 [runs/dqn5m_s0 ...]

A long run is stopped and resumed (`--resume`), so its wall time is the sum over its starts: each
from the launcher's "run <dir>: ..." line to the last line it logged before the next start (the
gaps between starts, when nothing ran, are not counted).  Prints, per run, the starts, the
transitions the log covers (from the first count it logged: a run restored on another machine
brings its checkpoints and curves, not its logs, so its log starts at the restore), the summed
wall time and the mean rate over the covered transitions.  The launcher logs as `__main__` when
started with `python -m rpf.deploy.launcher` (rpf-reproduce) and as `rpf.deploy.launcher`
otherwise; both are read.
"""
from __future__ import annotations

import argparse
import re
import statistics
import sys
from datetime import datetime
from pathlib import Path

from rpf.common.run_dir import RunDir

STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),\d+ ")
LAUNCHER = r" train \w+ (?:rpf\.deploy\.launcher|__main__): "
START = re.compile(LAUNCHER + r"run \S+(?: \(id \w+\))?: ")
PROGRESS = re.compile(LAUNCHER + r"(\d+)/(\d+) transitions")
FINISHED = re.compile(r"learner finished: (\d+) transitions")
# a start's first line, logged just before its "run ..." line: it must not extend the start before
SERVING = re.compile(r" train \w+ rpf\.common\.metrics: serving Prometheus metrics")
LOAD = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d)Z load=([\d.]+),")


def first_count(log: Path) -> int:
    """The first transition count the log gives: where the logged part of the run begins."""
    for line in log.read_text(errors="replace").splitlines():
        p = PROGRESS.search(line)
        if p:
            return int(p.group(1))
    return 0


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
        elif out and not SERVING.search(line):
            out[-1][1] = t
            p = PROGRESS.search(line) or FINISHED.search(line)
            if p:
                out[-1][2] = int(p.group(1))
    return [(a, b, n) for a, b, n in out]


def loads_while_running(load_log: Path, segs: list[tuple[datetime, datetime, int]]) -> list[float]:
    """The 1-minute load averages load_log.py logged inside one of the starts."""
    if not load_log.is_file():
        return []
    out = []
    for line in load_log.read_text(errors="replace").splitlines():
        m = LOAD.match(line)
        if m:
            t = datetime.strptime(m.group(1), "%Y-%m-%dT%H:%M:%S")
            if any(a <= t <= b for a, b, _ in segs):
                out.append(float(m.group(2)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run directories")
    args = ap.parse_args(argv)
    print("| run | starts | transitions logged | wall time | mean rate | load median (range) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for run in args.runs:
        log = run / "logs" / "train.log"
        if not log.is_file():
            print(f"{log}: no launcher log", file=sys.stderr)
            return 1
        segs = starts(log)
        wall = sum((b - a).total_seconds() for a, b, _ in segs)
        reached = max((n for _, _, n in segs), default=0)
        first = first_count(log)
        # the first progress line comes ~30 s into a start: from 0 a fresh run, else where the log begins
        begin = 0 if first < 50_000 else first
        rate = f"{(reached - begin) / wall:,.0f}/s" if wall > 0 else "-"
        covered = f"{reached:,}" if begin == 0 else f"{begin:,}–{reached:,}"
        loads = loads_while_running(RunDir(run).load_log, segs)
        load = f"{statistics.median(loads):.1f} ({min(loads):.1f}–{max(loads):.1f})" if loads else "-"
        print(f"| {run} | {len(segs)} | {covered} | {wall / 3600:.2f} h | {rate} | {load} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
