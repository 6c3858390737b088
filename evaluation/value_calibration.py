"""Value calibration: do the ensemble's values match what its greedy policy actually gets?

Why a standing metric: c_v = std_k Q_k / |mean_k Q_k| is only a measure of what the ensemble
does not know if the members' values are about right.  The 5M models of the build before issue
25 valued their states at ~125 where no return can exceed 1/(1 - gamma) = 100 (reward <= 1 per
step); their c_v then mostly measured how differently the members overestimate.  So every
greedy evaluation reports, next to its test results:

From the test episodes (every step, the chosen action a):
- `q_chosen_mean`: mean over steps of the ensemble mean Q(s, a);
- `q_realised_value`: the realised mean reward per step / (1 - gamma), what a state is worth
  if the policy kept earning that for ever: a plain upper-bound check of the level;
- `q_above_bound_share`: the share of (step, member) values Q_k(s, a) above 1 / (1 - gamma);
- `member_offset_std`: the std over members of each member's mean Q_k(s, a) over the steps,
  and `member_offset_share`: its variance over the mean per-step variance over members, the
  part of the members' spread that is a constant offset per member rather than state-dependent;
- `lane_changes_per_episode` and `lane_change_earliest_reversal_share`: the share of lane changes
  that reverse the previous one at the earliest moment (lc_duration steps after it started).

Against a Monte-Carlo reference (the first `eval.value_episodes` test episodes): the predicted
value of the start state, Q(s_0, a_0) of the greedy action (ensemble mean, and each member),
next to the discounted return G = sum_t gamma^t r_t of the same greedy policy from the same
start, run on to `eval.value_horizon` steps (460: gamma^460 = 0.0098, so the untaken tail is
worth at most ~1) on a road long enough for it (VALUE_ROAD_M).  `overestimation_ratio` is the
mean over episodes of predicted / reference.  Residual: after the 100 s the agent was trained on
the traffic thins out (faster cars leave ahead, slower ones fall behind), the ego drives freer
and earns more per step, so the reference is, if anything, higher than the value of the same
state in a 100 s episode's traffic: the ratio errs low, not high.  An episode whose reference is
below 1 (an early crash) says nothing about a ratio and is left out of it (`value_reference_low`).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from rpf.actors.environment_loop import EpisodeResult, run_episode
from rpf.common.config import EnvConfig

VALUE_ROAD_M = 13_000.0        # the ego covers <= 25 m/s x 460 s = 11.5 km from a start <= 1 km


def value_env_config(env: EnvConfig, horizon: int) -> EnvConfig:
    """The evaluator's env: the run's, on a road long enough for `horizon` steps.  The first
    max_steps steps of an episode are the same on it as on the run's road (no vehicle reaches
    7 km in 100 s; tests/test_value_calibration.py)."""
    road = max(env.road_length, VALUE_ROAD_M) if horizon > env.max_steps else env.road_length
    return dataclasses.replace(env, road_length=road, max_steps=max(env.max_steps, horizon))


def discounted(rewards: list[float], gamma: float) -> float:
    return float(sum(r * gamma ** t for t, r in enumerate(rewards)))


def step_values(results: list[EpisodeResult], gamma: float, lc_steps: int) -> dict[str, Any]:
    """The figures of the module docstring's first part (NaN where undefined: no network)."""
    q = [s.q_members for r in results for s in r.steps if s.q_members is not None]
    rewards = [s.reward for r in results for s in r.steps]
    out: dict[str, Any] = {"q_realised_value": float(np.mean(rewards)) / (1 - gamma) if rewards else math.nan}
    if q:
        m = np.stack(q)                                            # [steps, K]
        offsets = m.mean(axis=0)                                   # each member's level
        per_step_var = m.var(axis=1).mean()
        out.update(q_chosen_mean=float(m.mean()), q_above_bound_share=float(np.mean(m > 1 / (1 - gamma))),
                   member_offset_std=float(offsets.std()),
                   member_offset_share=float(offsets.var() / per_step_var) if per_step_var > 0 else math.nan)
    else:
        out.update(q_chosen_mean=math.nan, q_above_bound_share=math.nan, member_offset_std=math.nan,
                   member_offset_share=math.nan)
    n_lc = sum(r.lane_changes for r in results)
    out["lane_changes_per_episode"] = n_lc / len(results) if results else math.nan
    out["lane_change_earliest_reversal_share"] = earliest_reversals(results, lc_steps) / n_lc if n_lc else math.nan
    return out


def earliest_reversals(results: list[EpisodeResult], lc_steps: int) -> int:
    """Lane changes that start exactly lc_steps after the previous one began, the other way."""
    n = 0
    for r in results:
        prev_t, prev_dir = None, 0
        for s in r.steps:
            if s.lane_change:
                if prev_t is not None and s.t - prev_t == lc_steps and s.lane_change == -prev_dir:
                    n += 1
                prev_t, prev_dir = s.t, s.lane_change
    return n


def reference_values(env, actor, seeds: list[int], horizon: int, gamma: float, stop=None) -> dict[str, Any] | None:
    """Predicted start-state values against Monte-Carlo returns over `horizon` steps (module
    docstring); None when `stop` interrupted it.  `env` must allow `horizon` steps
    (value_env_config)."""
    predicted, members, reference = [], [], []
    for seed in seeds:
        if stop is not None and stop.requested:
            return None
        res = run_episode(env, actor, seed=seed, max_steps=horizon)
        first = res.steps[0]
        if first.q_members is None:
            return {}
        predicted.append(float(first.q_members.mean()))
        members.append(first.q_members)
        reference.append(discounted([s.reward for s in res.steps], gamma))
    pred, ref = np.array(predicted), np.array(reference)
    ok = ref >= 1.0
    member_mean = np.stack(members).mean(axis=0)
    return {"value_reference_episodes": len(seeds), "value_reference_horizon": horizon,
            "value_predicted_mean": float(pred.mean()), "value_reference_mean": float(ref.mean()),
            "value_predicted_member_min": float(member_mean.min()),
            "value_predicted_member_max": float(member_mean.max()),
            "overestimation_ratio": float(np.mean(pred[ok] / ref[ok])) if ok.any() else math.nan,
            "value_reference_low": int((~ok).sum())}


VALUE_KEYS = ("overestimation_ratio", "value_predicted_mean", "value_reference_mean", "value_predicted_member_min",
              "value_predicted_member_max", "value_reference_episodes", "value_reference_horizon",
              "value_reference_low", "q_chosen_mean", "q_realised_value", "q_above_bound_share", "member_offset_std",
              "member_offset_share", "lane_changes_per_episode", "lane_change_earliest_reversal_share")
