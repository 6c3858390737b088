"""A gate's threshold set in closed loop: the rule itself driving the calibration episodes (SPEC §6,
the fourth registration of the safe rule).

Why: `bench_scores.budget_rules` runs a rule over RPF greedy's *recorded* decisions, so it counts the
departures greedy's own trajectory would trigger.  A rule that hands the step to the SUMO driver
leaves that trajectory at its first alarm, and SUMO's driving (closer and slower than the agent's)
leads into states where the ensemble keeps alarming: at bench seed 13 one or two of the 200
negatives took 15-35 hand-overs each, carrying the share from <= 0.1% on the calibration record to
0.14-0.34% on the negatives.  The closed-loop share counts those episodes.

Exact and cheap: a gate takes greedy's action until its first alarm (hysteresis too: it starts
calm), so an episode whose greedy record never has u(greedy) > theta departs 0 times at theta, with
greedy's length; only the episodes whose record's maximum exceeds theta are run with the rule.
theta is searched over the episodes' maxima (between two of them the set of alarmed episodes is the
same), from the top, where no episode alarms, down: galloping, then bisecting, on the assumption
that the share falls as theta rises (true of the open-loop share by construction; in closed loop it
is what the search assumes, and the share at the chosen theta is measured, not assumed).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from rpf.policy.detectors import legal_and_safe, per_action
from rpf.policy.legal_actions import canonical
from rpf.policy.rules import SafeRule, greedy_actions
from rpf.policy.spaces import SAFE_ACTION

# run(rule, episode indices) -> (departures, decisions) of those calibration episodes with the rule
RunEpisodes = Callable[[SafeRule, Sequence[int]], tuple[int, int]]


class Stopped(Exception):
    """The shutdown flag was set while a closed-loop calibration ran its episodes."""


def departures(steps) -> int:
    """Decisions (StepRecords) that departed from greedy: a hand-over to the SUMO driver, or another
    action than greedy's.  The one count: the budget's closed loop, the benchmark and criterion 2."""
    return sum(s.handover or (s.greedy_action is not None and s.action != s.greedy_action) for s in steps)


def episode_maxima(arrays: dict[str, np.ndarray], detector: str, fitted, lanes: int | None) -> np.ndarray:
    """Per recorded episode (arrays["episode"] 0..E-1, in order), the maximum over its decisions of
    the detector's u at the greedy action: the smallest threshold at which a gate never alarms there."""
    q, obs = arrays["q"], arrays["obs"]
    canon = None if lanes is None else canonical(obs, lanes)
    legal, a_safe = (None, SAFE_ACTION) if canon is None else legal_and_safe(canon)
    u = per_action(detector, q, obs, legal, fitted, safe_action=a_safe)
    at_greedy = u[np.arange(len(q)), greedy_actions(q, arrays["legal"])]
    episode = arrays["episode"]
    n_episodes = int(episode.max()) + 1 if len(episode) else 0
    out = np.full(n_episodes, -np.inf)
    np.maximum.at(out, episode, np.where(np.isnan(at_greedy), np.inf, at_greedy))   # NaN alarms (the gate's rule)
    return out


def closed_loop_theta(rule: SafeRule, maxima: np.ndarray, lengths: np.ndarray, run: RunEpisodes,
                      target: float) -> tuple[float, float, int]:
    """(theta, its closed-loop departure share, trials): the smallest of the episodes' maxima at which
    `rule` (a gate; theta replaced) departs on at most `target` of the calibration decisions, every
    episode with a maximum above theta run with the rule (`run`), the others counted with their
    greedy `lengths` and no departure."""
    if rule.kind != "gate":
        raise ValueError(f"closed-loop calibration is exact for gates only (greedy until the first alarm), "
                         f"not {rule.kind!r}")
    if not 0.0 < target < 1.0:
        raise ValueError(f"a departure target must be in (0, 1), got {target}")
    if len(maxima) != len(lengths) or len(maxima) == 0:
        raise ValueError(f"one maximum and one length per episode, got {len(maxima)} and {len(lengths)}")
    values = np.unique(maxima[np.isfinite(maxima) & (maxima > 0)])
    if values.size == 0:
        raise ValueError(f"{rule.name}: no positive finite maximum of u to set theta at")
    share: dict[int, float] = {}

    def ok(i: int) -> bool:
        if i not in share:
            theta = float(values[i])
            alarmed = np.flatnonzero(~(maxima <= theta))
            departed, decisions = run(SafeRule(rule.kind, theta, rule.detector, rule.leave, rule.hold, rule.fallback),
                                      [int(e) for e in alarmed]) if alarmed.size else (0, 0)
            calm = np.ones(len(maxima), dtype=bool)
            calm[alarmed] = False
            share[i] = departed / (decisions + int(lengths[calm].sum()))
        return share[i] <= target

    top = values.size - 1
    if not ok(top):
        raise ValueError(f"{rule.name}: even theta={values[top]:g} departs on {share[top]:.4%}, over {target:.4%}")
    good, bad, step = top, -1, 1                      # gallop down from the top while the share holds
    while good > 0:
        i = max(0, good - step)
        if not ok(i):
            bad = i
            break
        good, step = i, step * 2
    while good - bad > 1:                             # bisect (bad, good]: ok(good) holds, ok(bad) fails
        mid = (bad + good) // 2
        if ok(mid):
            good = mid
        else:
            bad = mid
    return float(values[good]), share[good], len(share)


def calibrate(rule: SafeRule, arrays: dict[str, np.ndarray], lengths: np.ndarray, fitted, lanes: int | None,
              run: RunEpisodes, target: float) -> tuple[SafeRule, dict[str, Any]]:
    """`rule` with its theta set in closed loop on the calibration episodes recorded by greedy
    (`arrays`: q, obs, legal, episode; `lengths`: each episode's decisions), and what the search
    found: theta, the closed-loop share, the trials, how many episodes alarm at that theta."""
    maxima = episode_maxima(arrays, rule.detector, fitted, lanes)
    theta, share, trials = closed_loop_theta(rule, maxima, lengths, run, target)
    return dataclasses.replace(rule, theta=theta), {
        "theta": theta, "closed_loop_share": share, "target": target, "trials": trials,
        "episodes": len(lengths), "episodes_alarmed": int((~(maxima <= theta)).sum())}
