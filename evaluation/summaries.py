"""Evaluation (SPEC §4): summarise what an actor did on the fixed test episodes.

The episodes themselves run in the one episode loop (actors/environment_loop.py) with an
actor that has no adder: `PolicyActor` on a checkpoint's ensemble with rule "greedy" (argmax
of the ensemble mean, no threshold: the paper's test runs; for a DQN checkpoint, K=1, its
single member) or "safe" (SPEC §3's deployed policy), or `SumoDriverActor` (SUMO's own
driver; evaluating it here must give normalised return 1.0).  This module turns their
EpisodeResults into the reported figures and rows.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from rpf.actors.environment_loop import EpisodeResult


def cv_stats(values: Iterable[float] | np.ndarray, prefix: str = "cv_") -> dict[str, float]:
    """mean, std (population), percentiles 1 and 99 and max of the finite c_v values (NaN
    when there are none), and how many were not finite (inf: an ensemble mean of exactly 0)."""
    arr = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=np.float64)
    nan_or_inf = ~np.isfinite(arr)
    fin = arr[~nan_or_inf]
    out = {f"{prefix}nonfinite": int(np.isinf(arr).sum())}
    if fin.size == 0:
        out.update({f"{prefix}{k}": math.nan for k in ("mean", "std", "p1", "p99", "max")})
    else:
        out.update({f"{prefix}mean": float(fin.mean()), f"{prefix}std": float(fin.std()),
                    f"{prefix}p1": float(np.percentile(fin, 1)), f"{prefix}p99": float(np.percentile(fin, 99)),
                    f"{prefix}max": float(fin.max())})
    return out


def normalised_return(mean_return: float, sumo_mean_return: float) -> float:
    if not (math.isfinite(sumo_mean_return) and sumo_mean_return > 0):
        raise ValueError(f"the SUMO driver's mean return must be positive to normalise by it, "
                         f"got {sumo_mean_return!r}")
    return mean_return / sumo_mean_return


def summarise(results: list[EpisodeResult], sumo_returns: dict[int, float]) -> dict[str, Any]:
    """Overall figures: share of collision-free episodes (neither a collision nor leaving the
    road, both of which end an episode with r_col), mean return normalised by the SUMO
    driver's mean return on the SAME episodes, c_v of the chosen action pooled over all steps."""
    if not results:
        raise ValueError("no episode to summarise")
    missing = [r.seed for r in results if r.seed not in sumo_returns]
    if missing:
        raise ValueError(f"no SUMO-driver return for seeds {missing[:5]}")
    mean_ret = float(np.mean([r.ret for r in results]))
    sumo_mean = float(np.mean([sumo_returns[r.seed] for r in results]))
    all_cv = np.concatenate([r.cv_chosen for r in results])
    conf = np.array([s.confidence for r in results for s in r.steps], dtype=np.float64)
    n_steps = sum(r.length for r in results)
    out: dict[str, Any] = {
        "n_episodes": len(results), "n_steps": n_steps,
        "collision_free_share": float(np.mean([not (r.collision or r.off_road) for r in results])),
        "collisions": int(sum(r.collision for r in results)), "off_road": int(sum(r.off_road for r in results)),
        "mean_return": mean_ret, "sumo_mean_return": sumo_mean,
        "normalised_return": normalised_return(mean_ret, sumo_mean),
        "fallback_share": sum(r.fallbacks for r in results) / max(n_steps, 1),
        "near_time_gap": int(sum(r.near_time_gap for r in results)),
        "near_emergency_brake": int(sum(r.near_emergency_brake for r in results)),
        "lane_changes": int(sum(r.lane_changes for r in results)),
    }
    out.update(cv_stats(all_cv))
    fin = conf[np.isfinite(conf)]
    out["confidence_mean"] = float(fin.mean()) if fin.size else math.nan
    out["confidence_min"] = float(fin.min()) if fin.size else math.nan
    return out


def episode_rows(results: list[EpisodeResult], sumo_returns: dict[int, float]) -> list[dict[str, Any]]:
    """One row per episode for episodes.csv."""
    rows = []
    for r in results:
        sumo = sumo_returns.get(r.seed, math.nan)
        row = {"seed": r.seed, "return": r.ret, "sumo_return": sumo, "length": r.length,
               "collision": int(r.collision), "off_road": int(r.off_road), "lane_changes": r.lane_changes,
               "near_time_gap": r.near_time_gap, "near_emergency_brake": r.near_emergency_brake,
               "fallbacks": r.fallbacks}
        row.update(cv_stats(r.cv_chosen))
        rows.append(row)
    return rows


def step_rows(results: list[EpisodeResult]) -> list[dict[str, Any]]:
    """One row per decision for steps.csv (c_v and confidence of the chosen action)."""
    return [{"seed": r.seed, "t": s.t, "action": s.action, "fell_back": int(s.fell_back),
             "ego_speed": s.ego_speed, "cv_chosen": s.cv_chosen, "confidence": s.confidence,
             "reward": s.reward, "near": "+".join(s.near)} for r in results for s in r.steps]
