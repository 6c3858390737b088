"""Issue 25's lane-change ablation in numbers, and the decision by the criteria fixed before it.

    .venv/bin/python results/ablation_table.py runs/ablation/rpf_seed0_L0 runs/ablation/rpf_seed0_L1 ...
        [--points 250000,500000,750000,1000000] [--decide-at 750000,1000000] [--copy-to results/ablation]

Per arm (the run directory's name after the last '_') and evaluation point: collision-free share,
normalised return, lane changes per test episode and the share reversing at the earliest moment,
c_v of the chosen action (mean, p99), the overestimation ratio and the members' offset spread
(evaluation/value_calibration.py).  Then the criteria of docs/SPEC.md §6, on the mean over the
--decide-at points: eligible if collision-free >= 0.95 at each; the overestimation ratio closest to
1 by |log ratio|, arms within 0.1 of the best ratio tied; then fewer lane changes per episode (the
earliest-reversal share breaking ties); then the higher normalised return.  --copy-to keeps each
arm's history.csv and config.toml.
"""
from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path

from rpf.common.config import load_config
from rpf.common.run_dir import RunDir
from rpf.evaluation.outputs import one_per_point, read_history, to_float

COLUMNS = (("collision_free_share", "collision-free", ".2f"), ("normalised_return", "normalised return", ".3f"),
           ("lane_changes_per_episode", "lane changes / episode", ".2f"),
           ("lane_change_earliest_reversal_share", "earliest reversals", ".2f"), ("cv_mean", "c_v mean", ".4f"),
           ("cv_p99", "c_v p99", ".4f"), ("overestimation_ratio", "overestimation ratio", ".2f"),
           ("member_offset_std", "members' offset std", ".2f"))


def points(run: Path) -> dict[int, dict]:
    """nominal evaluation point -> the greedy history row (the first of a point), from a run directory
    or from its copy under results/runs/ (history.csv and config.toml side by side)."""
    layout = RunDir(run)
    every = load_config(layout.config).learner.checkpoint_every
    return {point: r for (point, policy), r in one_per_point(read_history(layout.history), every).items()
            if policy == "greedy"}


def mean_at(rows: dict[int, dict], at: list[int], column: str) -> float:
    vals = [to_float(rows[t].get(column)) for t in at if t in rows]
    return sum(vals) / len(vals) if len(vals) == len(at) else math.nan


def decide(arms: dict[str, dict[int, dict]], at: list[int]) -> tuple[str | None, list[str]]:
    """The winner by the fixed criteria, and the reasoning line by line."""
    why, eligible = [], []
    unfinished = [name for name, rows in arms.items() if not all(t in rows for t in at)]
    if unfinished:               # an arm still training is not ineligible: nothing is decided yet
        return None, [f"undecided: {', '.join(unfinished)} not yet evaluated at {at}"]
    for name, rows in arms.items():
        cf = [to_float(rows[t]["collision_free_share"]) if t in rows else math.nan for t in at]
        ok = all(c >= 0.95 for c in cf)
        why.append(f"{name}: collision-free {cf} -> {'eligible' if ok else 'NOT eligible (< 0.95 or missing)'}")
        if ok:
            eligible.append(name)
    if not eligible:
        return None, why + ["no eligible arm"]
    dist = {n: abs(math.log(mean_at(arms[n], at, "overestimation_ratio"))) for n in eligible}
    ratio = {n: mean_at(arms[n], at, "overestimation_ratio") for n in eligible}
    best = min(eligible, key=lambda n: dist[n])
    tied = [n for n in eligible if abs(ratio[n] - ratio[best]) <= 0.1]
    why.append("overestimation ratio: " + ", ".join(f"{n} {ratio[n]:.3f} (|log| {dist[n]:.3f})" for n in eligible)
               + f" -> best {best}; within 0.1 of it: {tied}")
    if len(tied) > 1:
        key = {n: (mean_at(arms[n], at, "lane_changes_per_episode"),
                   mean_at(arms[n], at, "lane_change_earliest_reversal_share"),
                   -mean_at(arms[n], at, "normalised_return")) for n in tied}
        why.append("then lane changes / episode, earliest reversals, normalised return: " +
                   ", ".join(f"{n} {k[0]:.2f} / {k[1]:.2f} / {-k[2]:.3f}" for n, k in key.items()))
        best = min(tied, key=lambda n: key[n])
    return best, why + [f"winner: {best}"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--points", default="250000,500000,750000,1000000")
    p.add_argument("--decide-at", default="750000,1000000")
    p.add_argument("--copy-to", help="keep each arm's history.csv and config.toml under DIR/<arm>/")
    a = p.parse_args(argv)
    arms = {Path(r).name.rsplit("_", 1)[-1]: points(Path(r)) for r in a.runs}
    at = [int(x) for x in a.points.split(",")]
    print("| arm | transitions | " + " | ".join(label for _, label, _ in COLUMNS) + " |")
    print("| --- | --- | " + "--- | " * len(COLUMNS))
    for name, rows in arms.items():
        for t in at:
            if t in rows:
                cells = [format(to_float(rows[t].get(c)), f) for c, _, f in COLUMNS]
                print(f"| {name} | {t:,} | " + " | ".join(cells) + " |")
    winner, why = decide(arms, [int(x) for x in a.decide_at.split(",")])
    print("\n" + "\n".join(why))
    if a.copy_to:
        for run in a.runs:
            out = Path(a.copy_to) / Path(run).name
            out.mkdir(parents=True, exist_ok=True)
            for f in (RunDir(run).eval_history, RunDir(run).config):
                shutil.copyfile(f, out / f.name)
    return 0 if winner else 1


if __name__ == "__main__":
    sys.exit(main())
