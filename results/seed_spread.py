"""Claim 2 in numbers: how far the seeds of each algorithm are apart, evaluation by evaluation.

    .venv/bin/python results/seed_spread.py --rpf runs/rpf5m_s0 --rpf runs/rpf5m_s1 \
        --dqn runs/dqn5m_s0 --dqn runs/dqn5m_s1 [--from 1500000] [--every 500000]

A run is a run directory or its kept copy (results/runs/grid5m/rpf_seed0: history.csv beside
config.toml), so the committed curves give the same tables as the runs that made them.

The paper's Fig. 3 shows the mean and std band over seeds; "more stable" means a narrower
band.  The band of the learning curves (evaluation/figures.py) is the std over runs at each
evaluation point, here printed as numbers: per algorithm, a table of each seed's collision-free
share and normalised return with the std over seeds, then over the evaluation points from
--from on (where all seeds have one), the mean std over seeds (the band's mean width), the
share of points where some seed collided, and per seed its mean and its std over evaluations
(the run-to-run wobble within one seed).  Points are the nominal evaluation counts
(common/run_dir.nominal_transitions), so runs of different seeds line up.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from rpf.common.run_dir import RunDir
from rpf.evaluation.figures import collect_histories
from rpf.evaluation.outputs import to_float

COLUMNS = ("collision_free_share", "normalised_return")


def common_points(runs: list[dict[int, dict]], start: int) -> list[int]:
    """Evaluation points from `start` on that every run has."""
    shared = set.intersection(*(set(r) for r in runs)) if runs else set()
    return sorted(t for t in shared if t >= start)


def spread(runs: list[dict[int, dict]], start: int) -> dict:
    """The band's mean width and each seed's own mean and wobble over the shared points."""
    points = common_points(runs, start)
    out: dict = {"runs": len(runs), "points": len(points)}
    if not points:
        return out
    for col in COLUMNS:
        vals = np.array([[to_float(r[t].get(col)) for t in points] for r in runs])   # runs x points
        out[col] = {"std_over_seeds_mean": float(vals.std(axis=0).mean()),
                    "std_over_seeds_max": float(vals.std(axis=0).max()),
                    "per_seed_mean": [float(v) for v in vals.mean(axis=1)],
                    "per_seed_std": [float(v) for v in vals.std(axis=1)]}
    cf = np.array([[to_float(r[t].get("collision_free_share")) for t in points] for r in runs])
    out["points_with_a_collision"] = int((cf < 1.0).any(axis=0).sum())
    return out


def seed_table(algo: str, runs: list[dict[int, dict]], names: list[str], every: int) -> list[str]:
    points = sorted({t for r in runs for t in r if t % every == 0})
    head = " | ".join(names)
    lines = [f"| transitions | {head} | std over seeds (return) |",
             "| --- | " + "--- | " * len(runs) + "--- |"]
    for t in points:
        cells, rets = [], []
        for r in runs:
            if t in r:
                cf, ret = (to_float(r[t].get(c)) for c in COLUMNS)
                cells.append(f"{cf:.2f} / {ret:.3f}")
                rets.append(ret)
            else:
                cells.append("-")
        band = f"{np.std(rets):.3f}" if len(rets) == len(runs) > 1 else "-"
        lines.append(f"| {t:,} | {' | '.join(cells)} | {band} |")
    return [f"\n{algo.upper()}: collision-free / normalised return per seed", *lines]


def summary_lines(algo: str, s: dict, start: int) -> list[str]:
    if not s["points"]:
        return [f"{algo.upper()}: no evaluation point from {start:,} on that all {s['runs']} runs have"]
    r, c = s["normalised_return"], s["collision_free_share"]
    seeds = ", ".join(f"{m:.3f} ± {sd:.3f}" for m, sd in zip(r["per_seed_mean"], r["per_seed_std"]))
    return [f"{algo.upper()} ({s['runs']} runs, {s['points']} shared points from {start:,}): "
            f"normalised return std over seeds mean {r['std_over_seeds_mean']:.3f} "
            f"(max {r['std_over_seeds_max']:.3f}); "
            f"collision-free std over seeds mean {c['std_over_seeds_mean']:.4f}; "
            f"points where a seed collided {s['points_with_a_collision']}/{s['points']}; "
            f"per seed mean ± std over evaluations: {seeds}"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rpf", action="append", default=[], help="an RPF run directory (repeatable)")
    p.add_argument("--dqn", action="append", default=[], help="a DQN run directory (repeatable)")
    p.add_argument("--from", dest="start", type=int, default=1_500_000, help="summary over points from here on")
    p.add_argument("--every", type=int, default=500_000, help="table rows every this many transitions")
    a = p.parse_args(argv)
    missing = [d for d in [*a.rpf, *a.dqn] if not RunDir(d).history.is_file()]
    if missing or not (a.rpf or a.dqn):
        print(f"no eval/history.csv or kept history.csv in: {', '.join(missing) or '(no runs given)'}",
              file=sys.stderr)
        return 1
    groups = collect_histories([Path(d) for d in [*a.rpf, *a.dqn]])
    for algo, dirs in (("rpf", a.rpf), ("dqn", a.dqn)):
        if len(groups.get(algo, [])) != len(dirs):
            print(f"--{algo} got {len(dirs)} runs but their histories hold {len(groups.get(algo, []))} {algo} runs: "
                  f"is a run under the wrong flag?", file=sys.stderr)
            return 1
    summaries = []
    for algo, dirs in (("rpf", a.rpf), ("dqn", a.dqn)):
        if algo in groups:         # one group per algorithm, its runs in the order given
            print("\n".join(seed_table(algo, groups[algo], [Path(d).name for d in dirs], a.every)))
            summaries += summary_lines(algo, spread(groups[algo], a.start), a.start)
    print("\n" + "\n".join(summaries))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
