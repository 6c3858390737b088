"""Two runs' evaluations compared episode by episode, and whether they differ beyond the
evaluation's noise (issue 27: learning with learner shards unchanged).

    .venv/bin/python results/paired_eval.py runs/shards_learning/shards1 runs/shards_learning/shards2 \
        [--points 200000,250000,300000] [--policy greedy]

Both runs are evaluated on the same fixed test episodes (highway/episode_seeds.py), so each
episode of run B has its counterpart in run A: the difference in return is paired, and the noise
of the comparison is that of the test episodes' sample.  The criterion, fixed before the runs it
judges: over the evaluation points --points pooled (n paired episodes),
- the return: the 95% bootstrap interval (10,000 resamples of the episodes, seed 0) of the mean
  paired difference B - A contains 0;
- the collision-free share: |share B - share A| <= 1.96 * sqrt(2 p (1 - p) / n), p the pooled share
  (the two-proportion test at 5%; when p is 0 or 1 both shares are equal and it passes).
Both hold: "within evaluation noise".  What it cannot see: the spread between training seeds, which
is larger (results/seed_spread.py); one seed per arm says only that sharding moved nothing the test
episodes can detect.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np

from rpf.common.config import load_config
from rpf.common.run_dir import RunDir, nominal_transitions
from rpf.evaluation.outputs import read_history


def episodes_at(run: Path, points: list[int], policy: str) -> dict[int, dict[int, dict[str, float]]]:
    """{point: {test seed: {"return", "collision"}}} of the checkpoint evaluated at each point."""
    rd = RunDir(run)
    interval = load_config(rd.config).learner.checkpoint_every
    by_point: dict[int, str] = {}
    for r in read_history(rd.eval_history):
        if r["policy"] == policy:
            by_point.setdefault(nominal_transitions(int(r["transitions"]), interval), r["checkpoint"])
    out = {}
    for p in points:
        if p not in by_point:
            raise SystemExit(f"{run}: no {policy} evaluation at {p:,} transitions (have {sorted(by_point)})")
        path = rd.eval_dir / Path(by_point[p]).stem / policy / "episodes.csv"
        with open(path) as f:
            out[p] = {int(e["seed"]): {"return": float(e["return"]),
                                       "collision": int(int(e["collision"]) or int(e["off_road"]))}
                      for e in csv.DictReader(f)}
    return out


def compare(a: dict, b: dict, points: list[int]) -> dict:
    diffs, col_a, col_b, rows = [], [], [], []
    for p in points:
        seeds = sorted(set(a[p]) & set(b[p]))
        if len(seeds) != len(a[p]) or len(seeds) != len(b[p]):
            raise SystemExit(f"at {p:,}: the runs were evaluated on different test episodes")
        ra = np.array([a[p][s]["return"] for s in seeds])
        rb = np.array([b[p][s]["return"] for s in seeds])
        ca = np.array([a[p][s]["collision"] for s in seeds])
        cb = np.array([b[p][s]["collision"] for s in seeds])
        rows.append((p, len(seeds), ra.mean(), rb.mean(), 1 - ca.mean(), 1 - cb.mean()))
        diffs.append(rb - ra)
        col_a.append(ca)
        col_b.append(cb)
    d, ca, cb = np.concatenate(diffs), np.concatenate(col_a), np.concatenate(col_b)
    rng = np.random.default_rng(0)
    boot = d[rng.integers(0, len(d), (10_000, len(d)))].mean(axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    fa, fb = 1 - ca.mean(), 1 - cb.mean()
    pooled = (fa + fb) / 2
    bound = 1.96 * math.sqrt(2 * pooled * (1 - pooled) / len(d))
    return {"rows": rows, "n": len(d), "diff": float(d.mean()), "ci": (float(lo), float(hi)),
            "return_ok": bool(lo <= 0 <= hi), "cf": (fa, fb), "cf_bound": bound,
            "cf_ok": bool(abs(fb - fa) <= bound + 1e-12)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_a", type=Path)
    p.add_argument("run_b", type=Path)
    p.add_argument("--points", default="200000,250000,300000")
    p.add_argument("--policy", default="greedy")
    args = p.parse_args(argv)
    points = [int(x) for x in args.points.split(",")]
    r = compare(episodes_at(args.run_a, points, args.policy), episodes_at(args.run_b, points, args.policy), points)
    name_a, name_b = args.run_a.name, args.run_b.name
    print(f"| transitions | episodes | mean return {name_a} | mean return {name_b} | "
          f"collision-free {name_a} | collision-free {name_b} |")
    print("| --- | --- | --- | --- | --- | --- |")
    for pt, n, ma, mb, fa, fb in r["rows"]:
        print(f"| {pt:,} | {n} | {ma:.2f} | {mb:.2f} | {fa:.2f} | {fb:.2f} |")
    lo, hi = r["ci"]
    print(f"pooled over {len(points)} points, {r['n']} paired episodes:")
    print(f"  return {name_b} - {name_a}: {r['diff']:+.2f}, 95% bootstrap interval [{lo:+.2f}, {hi:+.2f}] "
          f"-> {'contains 0' if r['return_ok'] else 'excludes 0'}")
    fa, fb = r["cf"]
    print(f"  collision-free {fa:.3f} vs {fb:.3f}: |difference| {abs(fb - fa):.3f}, bound {r['cf_bound']:.3f} "
          f"-> {'within' if r['cf_ok'] else 'beyond'}")
    verdict = r["return_ok"] and r["cf_ok"]
    print(f"verdict: {name_b} {'within' if verdict else 'NOT within'} evaluation noise of {name_a}")
    return 0 if verdict else 1


if __name__ == "__main__":
    sys.exit(main())
