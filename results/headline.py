"""Issue 25's headline table: per algorithm and seed, the greedy test evaluation with its value
calibration, and the three expectations of the winning arm checked at a point every run has reached.

    .venv/bin/python results/headline.py runs/grid5m/rpf_seed0 runs/grid5m/dqn_seed0 [...] [--at N]

First each run's newest evaluation (one row per run: where it is).  Then the comparison at one
nominal point, --at N or by default the largest point every run has been evaluated at, so that an
algorithm further along is not compared with one behind it: the same columns per run, and per seed
that has both algorithms
- RPF's overestimation ratio <= 1.3 (predicted value of the start state / the Monte-Carlo return of
  the same greedy policy, evaluation/value_calibration.py);
- RPF's lane changes per test episode within 2x DQN's;
- RPF's normalised return >= DQN's;
each "holds" or "refuted" on the figures printed beside it; then, as context (one evaluation is
noisy), each run's mean and range over its last 5 evaluations up to the point.  These are the
issue's expectations, to be shown or refuted, not criteria that chose anything.  `updates` is the learner's count: a run
restored on another machine refills replay to learning_starts without updating (docs/training.md).

--over-training prints instead the runs side by side along training, one row per point of
OVER_TRAINING (those a run has not reached: –): collision-free share / normalised return, for RPF
c_v of the chosen action (mean / p99), lane changes per episode and the overestimation ratio.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from ablation_table import COLUMNS, points

from rpf.common.config import load_config
from rpf.common.run_dir import RunDir
from rpf.evaluation.outputs import to_float

RATIO_MAX = 1.3
LANE_CHANGE_FACTOR = 2.0
WINDOW = 5                   # evaluations (250k at the paper's interval) in the context lines
OVER_TRAINING = (100_000, 250_000, 500_000, 750_000, 1_000_000, 1_500_000, 2_000_000, 2_500_000, 3_000_000,
                 3_500_000, 4_000_000, 4_500_000, 5_000_000)


def header() -> list[str]:
    return ["| run | transitions | updates | " + " | ".join(label for _, label, _ in COLUMNS) + " |",
            "|" + " --- |" * (3 + len(COLUMNS))]


def row_line(name: str, point: int, r: dict) -> str:
    cells = []
    single = to_float(r.get("k")) == 1          # DQN: no c_v, no spread between members
    for column, _, fmt in COLUMNS:
        v = to_float(r.get(column))
        cells.append("–" if math.isnan(v) or (single and column == "member_offset_std") else format(v, fmt))
    updates = to_float(r.get("updates"))
    return (f"| {name} | {point:,} | {'–' if math.isnan(updates) else f'{int(updates):,}'} | "
            + " | ".join(cells) + " |")


def checks(at_point: dict[tuple[str, int], dict]) -> list[str]:
    """The three expectations, per seed with both algorithms evaluated at the point."""
    out = []
    for seed in sorted({s for a, s in at_point if a == "rpf"}):
        rpf = at_point[("rpf", seed)]
        ratio = to_float(rpf.get("overestimation_ratio"))
        out.append(f"seed {seed}: RPF overestimation ratio {ratio:.3f} <= {RATIO_MAX}: "
                   + ("holds" if ratio <= RATIO_MAX else "refuted"))
        dqn = at_point.get(("dqn", seed))
        if dqn is None:
            out.append(f"seed {seed}: no DQN run at this point: the comparisons with DQN wait")
            continue
        lc_r, lc_d = (to_float(x.get("lane_changes_per_episode")) for x in (rpf, dqn))
        ok = lc_r <= LANE_CHANGE_FACTOR * lc_d
        out.append(f"seed {seed}: RPF lane changes / episode {lc_r:.2f} within {LANE_CHANGE_FACTOR:g}x DQN's "
                   f"{lc_d:.2f}: " + ("holds" if ok else "refuted"))
        ret_r, ret_d = (to_float(x.get("normalised_return")) for x in (rpf, dqn))
        out.append(f"seed {seed}: RPF normalised return {ret_r:.3f} >= DQN's {ret_d:.3f}: "
                   + ("holds" if ret_r >= ret_d else "refuted"))
    return out


def window_lines(evaluated: dict[tuple[str, int], dict[int, dict]], names: dict[tuple[str, int], str],
                 point: int, n: int = WINDOW) -> list[str]:
    """Context for the checks: one evaluation is noisy (DQN's return moves by ~0.1 between points), so
    per run the mean and range of the three quantities over its last n evaluations up to the point."""
    out = []
    for key in sorted(evaluated):
        pts = sorted(t for t in evaluated[key] if t <= point)[-n:]
        parts = []
        for column, label, fmt in (("normalised_return", "normalised return", ".3f"),
                                   ("lane_changes_per_episode", "lane changes / episode", ".2f"),
                                   ("overestimation_ratio", "overestimation ratio", ".2f")):
            vals = [v for t in pts if math.isfinite(v := to_float(evaluated[key][t].get(column)))]
            if vals:
                parts.append(f"{label} {sum(vals) / len(vals):{fmt}} ({min(vals):{fmt}}–{max(vals):{fmt}})")
        out.append(f"{names[key]}, the {len(pts)} evaluations {pts[0]:,}–{pts[-1]:,}: " + ", ".join(parts))
    return out


def _evaluated(runs: list[Path]) -> tuple[dict[tuple[str, int], dict[int, dict]], dict[tuple[str, int], str]]:
    """(algo, seed) -> its greedy evaluations by nominal point, and -> the run's name."""
    evaluated: dict[tuple[str, int], dict[int, dict]] = {}
    names: dict[tuple[str, int], str] = {}
    for run in runs:
        cfg = load_config(RunDir(run).config)
        key = (cfg.agent.algo, cfg.seed)
        if key in evaluated:
            raise SystemExit(f"{run}: a second {key[0]} run with seed {key[1]}")
        evaluated[key], names[key] = points(run), run.name
    return evaluated, names


def _cell(r: dict) -> str:
    f = {c: to_float(r.get(c)) for c in ("collision_free_share", "normalised_return", "cv_mean", "cv_p99",
                                         "lane_changes_per_episode", "overestimation_ratio")}
    cell = f"{f['collision_free_share']:.2f} / {f['normalised_return']:.3f}"
    if to_float(r.get("k")) != 1:
        cell += f", c_v {f['cv_mean']:.3f} / {f['cv_p99']:.3f}"
    return cell + f", LC {f['lane_changes_per_episode']:.2f}, ratio {f['overestimation_ratio']:.2f}"


def over_training(runs: list[Path], at: tuple[int, ...] = OVER_TRAINING) -> list[str]:
    """The runs side by side along training (RPF before DQN, then by seed)."""
    evaluated, names = _evaluated(runs)
    keys = sorted(evaluated, key=lambda k: (k[0] != "rpf", k))
    lines = ["| transitions | " + " | ".join(names[k] for k in keys) + " |", "|" + " --- |" * (1 + len(keys))]
    for t in at:
        lines.append(f"| {t:,} | " + " | ".join(_cell(evaluated[k][t]) if t in evaluated[k] else "–" for k in keys)
                     + " |")
    return lines


def headline(runs: list[Path], at: int | None = None) -> list[str]:
    """The lines this script prints (a test reads them)."""
    evaluated, names = _evaluated(runs)
    empty = [names[k] for k, rows in evaluated.items() if not rows]
    if empty:
        raise SystemExit(f"no greedy evaluation yet in {', '.join(empty)}")
    lines = ["Newest evaluation of each run (greedy, the 100 test episodes):", *header()]
    for key in sorted(evaluated):
        newest = max(evaluated[key])
        lines.append(row_line(names[key], newest, evaluated[key][newest]))
    common = sorted(set.intersection(*(set(rows) for rows in evaluated.values())))
    point = at if at is not None else (common[-1] if common else None)
    if point is None or point not in common:
        missing = [names[k] for k, rows in evaluated.items() if point not in rows]
        return lines + ["", f"no comparison: {point if point is not None else 'no point'} is not evaluated in "
                            f"{', '.join(missing) if point is not None else 'every run'}"]
    at_point = {k: rows[point] for k, rows in evaluated.items()}
    lines += ["", f"At {point:,} transitions, the largest point every run has reached"
              if at is None else f"At {point:,} transitions", *header()]
    lines += [row_line(names[k], point, at_point[k]) for k in sorted(at_point)]
    return lines + ["", *checks(at_point), "", "Mean (range) over the last evaluations up to that point:",
                    *window_lines(evaluated, names, point)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories (or results/runs/<name> copies)")
    p.add_argument("--at", type=int, help="compare at this nominal point (default: the largest all have reached)")
    p.add_argument("--over-training", action="store_true", help="the runs side by side along training instead")
    a = p.parse_args(argv)
    print("\n".join(over_training(a.runs) if a.over_training else headline(a.runs, a.at)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
