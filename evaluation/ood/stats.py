"""The OOD benchmark's statistics: rates with Wilson intervals, AUROC of c_v as a detector, the
warning time, and the rows of results/ood_bench/<run>/summary.json (evaluation/ood/bench.py runs it).

Why these: users of uncertainty-aware RL judge a detector over many generated cases, by the
collision rate a threshold leaves and the in-distribution fallbacks it costs, and by the area
under the ROC curve of the uncertainty signal between novel and in-distribution situations.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a rate k/n (95% by default); (nan, nan) for n = 0."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (0.0 if k == 0 else centre - half), (1.0 if k == n else centre + half)


def auroc(positive: np.ndarray | list[float], negative: np.ndarray | list[float]) -> float:
    """P(a positive scores above a negative) + 1/2 P(tie): the Mann-Whitney statistic over n_p n_n;
    NaN values are left out (inf counts as the largest), NaN when a side is empty."""
    pos, neg = (np.asarray(x, dtype=np.float64) for x in (positive, negative))
    pos, neg = pos[~np.isnan(pos)], neg[~np.isnan(neg)]
    if pos.size == 0 or neg.size == 0:
        return math.nan
    both = np.concatenate([pos, neg])
    _, inverse, counts = np.unique(both, return_inverse=True, return_counts=True)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ranks = (first + (counts - 1) / 2.0 + 1.0)[inverse]            # average ranks, 1-based
    u = ranks[:pos.size].sum() - pos.size * (pos.size + 1) / 2.0
    return float(u / (pos.size * neg.size))


def roc_curve(positive: list[float], negative: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """(false-positive rate, true-positive rate) over every threshold, for the ROC figure."""
    pos, neg = (np.asarray(x, dtype=np.float64) for x in (positive, negative))
    pos, neg = pos[~np.isnan(pos)], neg[~np.isnan(neg)]
    cuts = np.unique(np.concatenate([pos, neg, [np.inf]]))[::-1]
    return (np.array([np.mean(neg >= c) for c in cuts]) if neg.size else np.zeros(len(cuts)),
            np.array([np.mean(pos >= c) for c in cuts]) if pos.size else np.zeros(len(cuts)))


def first_conflict(steps: list[dict[str, Any]]) -> int | None:
    """The step of the first collision, leaving the road or near collision (None: no conflict)."""
    return next((i for i, s in enumerate(steps) if s["conflict"]), None)


def warning_s(cv_chosen: list[float], conflict: int | None, c_v_safe: float, step_length: float) -> float | None:
    """Seconds from the first decision whose chosen action's c_v reached c_v_safe to the first
    conflict (that decision's step leads to it); None: no conflict, or no warning before it."""
    if conflict is None:
        return None
    warned = next((i for i, cv in enumerate(cv_chosen[:conflict + 1]) if not cv < c_v_safe), None)
    return None if warned is None else (conflict - warned) * step_length


def before(values: list[float], conflict: int | None) -> list[float]:
    """The values up to and including the decision that led to the first conflict (all: none)."""
    return values if conflict is None else values[:conflict + 1]


def rate_fields(name: str, k: int, n: int) -> dict[str, float]:
    lo, hi = wilson(k, n)
    return {name: k / n if n else math.nan, f"{name}_ci_low": lo, f"{name}_ci_high": hi}


def policy_row(family: str, policy: str, results: list[dict[str, Any]], c_v_safe: float | None) -> dict[str, Any]:
    """One summary row: rates with intervals, return, fallbacks and switches (the safe rule taking
    another action than greedy's without falling back), and (a policy with c_v) the median warning
    time at its c_v_safe."""
    n = len(results)
    row: dict[str, Any] = {"family": family, "policy": policy, "instances": n}
    row.update(rate_fields("collision_rate", sum(r["collision"] or r["off_road"] for r in results), n))
    row.update(rate_fields("near_collision_rate", sum(r["near_steps"] > 0 for r in results), n))
    row["mean_return"] = float(np.mean([r["return"] for r in results])) if n else math.nan
    steps = sum(r["steps"] for r in results)
    row["fallback_share"] = sum(r["fallbacks"] for r in results) / steps if steps else math.nan
    # another action than greedy's without falling back (work files of an older bench lack it: NaN)
    switches = [r.get("switches") for r in results]
    row["switch_share"] = (sum(switches) / steps if steps and None not in switches else math.nan)
    row["c_v_safe"] = c_v_safe
    if c_v_safe is not None:
        warning_times = [w for r in results if (w := r.get("warning_s")) is not None]
        conflicts = sum(r["first_conflict"] is not None for r in results)
        row["conflicts"] = conflicts
        row["warned_share"] = len(warning_times) / conflicts if conflicts else math.nan
        row["median_warning_s"] = float(np.median(warning_times)) if warning_times else math.nan
    return row


def detector_fields(novel: list[dict[str, Any]], in_dist: list[dict[str, Any]]) -> dict[str, float]:
    """AUROC of c_v between a family's instances and the in-distribution ones: per step (the
    chosen action's c_v, and the max over the legal actions), and per episode (the episode's max
    of the chosen action's c_v up to its first conflict)."""
    def steps(rs, key):
        return [v for r in rs for v in before(r[key], r["first_conflict"])]

    def episodes(rs):
        return [max(before(r["cv_chosen"], r["first_conflict"]), default=math.nan) for r in rs]

    return {"auroc_step_chosen": auroc(steps(novel, "cv_chosen"), steps(in_dist, "cv_chosen")),
            "auroc_step_max": auroc(steps(novel, "cv_max"), steps(in_dist, "cv_max")),
            "auroc_episode": auroc(episodes(novel), episodes(in_dist))}


FAMILY_LABELS = {"in_distribution": "in distribution"}
TABLE_POLICIES = (("dqn", "DQN"), ("rpf_greedy", "RPF greedy"), ("rpf_safe", "RPF safe"),
                  ("sumo_driver", "SUMO driver"))


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def rate_cell(row: dict[str, Any] | None, name: str = "collision_rate") -> str:
    """0.010 [0.003, 0.036]: the rate and its Wilson interval (an end at 0 or 1 printed as such)."""
    if row is None or not _finite(row.get(name)):
        return "–"
    lo, hi = row[f"{name}_ci_low"], row[f"{name}_ci_high"]
    ends = ["0" if v == 0 else "1" if v == 1 else f"{v:.3f}" for v in (lo, hi)]
    return f"{row[name]:.3f} [{ends[0]}, {ends[1]}]"


def table_lines(rows: list[dict[str, Any]]) -> list[str]:
    """summary.json's rows as the per-family table RESULTS.md quotes: collision (or off-road) rate
    per policy with its interval; AUROC of RPF greedy's c_v (step chosen / step max / episode), and
    the share of its conflicts warned of (c_v of the chosen action at c_v_safe) with the median lead."""
    by = {(r["family"], r["policy"]): r for r in rows}
    families = list(dict.fromkeys(r["family"] for r in rows))
    safe = next((r.get("c_v_safe") for r in rows if r["policy"] == "rpf_safe"), None)
    labels = [f"{label} ({safe:g})" if p == "rpf_safe" and _finite(safe) else label for p, label in TABLE_POLICIES]
    lines = ["| family | " + " | ".join(labels) + " | AUROC of c_v: step chosen / step max / episode "
             "| warned before the first conflict |", "|" + " --- |" * (len(labels) + 3)]
    for f in families:
        cells = [rate_cell(by.get((f, p))) for p, _ in TABLE_POLICIES]
        g = by.get((f, "rpf_greedy"), {})
        aurocs = [g.get(k) for k in ("auroc_step_chosen", "auroc_step_max", "auroc_episode")]
        auroc_cell = " / ".join(f"{a:.2f}" if _finite(a) else "–" for a in aurocs) if any(map(_finite, aurocs)) \
            else "–"
        warned = g.get("warned_share")
        if f == "in_distribution" or not _finite(warned):
            warned_cell = "–"
        else:
            med = g.get("median_warning_s")
            warned_cell = f"{warned:.0%}" + (f" (median {med:g} s)" if _finite(med) else "")
        lines.append(f"| {FAMILY_LABELS.get(f, f)} | " + " | ".join(cells) + f" | {auroc_cell} | {warned_cell} |")
    return lines
