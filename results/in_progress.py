"""Commit a long run's curves while it is still going (the guide: results as they arrive).

    .venv/bin/python results/in_progress.py runs/rpf5m_s0 [...]

Per run: eval/history.csv, config.toml and a training curve (episodes.csv per 50,000
transitions) go to results/runs/<run name>/ (no checkpoint: the shipped models change only
with make_results.py); prints the evaluation table RESULTS.md quotes (one row per nominal
evaluation point; a stop-and-resume adds an extra row at the stop's transition count).
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from rpf.common.run_dir import RunDir
from rpf.evaluation.outputs import write_csv
from rpf.evaluation.watch import read_history
from rpf.learner.episode_log import training_curve

RESULTS = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--every", type=int, default=250_000, help="table rows every this many nominal transitions")
    args = p.parse_args(argv)
    for run in map(Path, args.runs):
        layout = RunDir(run)
        if not layout.eval_history.is_file():
            print(f"{run}: no eval/history.csv", file=sys.stderr)
            return 1
        out = RESULTS / "runs" / run.name
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy(layout.eval_history, out / "history.csv")
        shutil.copy(layout.config, out / "config.toml")
        write_csv(out / "training_curve.csv", training_curve(layout.episodes_csv, 50_000))
        rows = [r for r in read_history(layout.eval_history) if r["policy"] == "greedy"]
        by_nominal: dict[int, dict] = {}
        for r in rows:
            by_nominal[int(r["nominal_transitions"])] = r          # the latest evaluation per point
        print(f"\n{run.name}: {len(rows)} evaluations, newest at {int(rows[-1]['transitions']):,} transitions")
        print("| transitions | collision-free | normalised return | c_v mean | c_v p99 |")
        print("| --- | --- | --- | --- | --- |")
        for n, r in sorted(by_nominal.items()):
            if n % args.every == 0 or r is rows[-1]:
                print(f"| {n:,} | {float(r['collision_free_share']):.2f} | {float(r['normalised_return']):.3f} "
                      f"| {float(r['cv_mean']):.3f} | {float(r['cv_p99']):.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
