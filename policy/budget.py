"""A safe rule's one hyperparameter set to a departure budget on held-out in-distribution episodes.

Why a budget and not 2 x the mean c_v (the paper's calibration, policy/threshold.py): a rule is
judged by what it costs where nothing is novel, and that cost is the share of in-distribution
decisions on which it departs from the greedy action (issue 36: at most 0.1%).  The share is
computed by running the rule itself (policy/rules.choose_action) over recorded decisions, in
episode order so that hysteresis sees its sequences: no second copy of any rule.  The share is
monotone in theta (a larger threshold, or a smaller kappa for lcb, departs less), so a bisection
over the candidate values finds the least cautious setting that keeps to the budget.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rpf.policy.rules import SafeRule, SafeState, choose_action


@dataclass(frozen=True)
class RecordedDecision:
    """One in-distribution decision as recorded: every member's Q [K, A], the rule's detector's u
    [A], and the legal equivalents `canon` [A] (None: every action legal)."""
    q: np.ndarray
    u: np.ndarray
    canon: np.ndarray | None = None
    fallback: int | None = None       # the rule's fallback action here (policy/fallbacks.py; None: brake)


def departure_share(rule: SafeRule, episodes: Sequence[Sequence[RecordedDecision]]) -> float:
    """The share of the decisions on which `rule` chooses another action than greedy or hands the
    step to the SUMO driver (each episode from a calm state)."""
    n = departed = 0
    for episode in episodes:
        state = SafeState()
        for d in episode:
            out = choose_action(d.q, "safe", safe=rule, u=d.u, canon=d.canon, state=state, fallback_action=d.fallback)
            state = out.state
            departed += out.action != out.greedy or out.handover
            n += 1
    if n == 0:
        raise ValueError("no recorded decisions to set a budget on")
    return departed / n


def theta_at_budget(rule: SafeRule, episodes: Sequence[Sequence[RecordedDecision]], budget: float,
                    candidates: Sequence[float]) -> tuple[float, float]:
    """(theta, its departure share): among the positive finite `candidates`, the smallest threshold
    (gate, paper, paper_le) or the largest kappa (lcb) whose departure share is <= budget; the
    rest of `rule` (detector, hysteresis) as given.  ValueError when no candidate keeps to it."""
    if not 0.0 < budget < 1.0:
        raise ValueError(f"a departure budget must be in (0, 1), got {budget}")
    values = np.unique([c for c in np.asarray(candidates, dtype=np.float64) if np.isfinite(c) and c > 0])
    if values.size == 0:
        raise ValueError("no positive finite candidate values for theta")
    cautious_first = rule.kind != "lcb"            # thresholds: larger departs less; kappa: smaller departs less
    ordered = values if cautious_first else values[::-1]
    share = {}

    def ok(i: int) -> bool:
        if i not in share:
            share[i] = departure_share(dataclasses.replace(rule, theta=float(ordered[i])), episodes)
        return share[i] <= budget

    if not ok(ordered.size - 1):
        raise ValueError(f"{rule.name}: even theta={ordered[-1]:g} departs on {share[ordered.size - 1]:.4%} of the "
                         f"decisions, over the budget {budget:.4%}")
    lo, hi = -1, ordered.size - 1                  # ok(hi) holds; find the first index that is ok
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return float(ordered[hi]), share[hi]
