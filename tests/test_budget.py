"""policy/budget.py: a rule's theta set to a departure budget by running the rule itself."""
from __future__ import annotations

import numpy as np
import pytest

from rpf.policy.budget import RecordedDecision, departure_share, theta_at_budget
from rpf.policy.rules import SafeRule
from rpf.policy.spaces import SAFE_ACTION

GREEDY = 5


def _episodes(u_greedy: list[list[float]]) -> list[list[RecordedDecision]]:
    q = np.full((4, 10), 10.0)
    q[:, GREEDY] = [20.0, 21.0, 19.0, 20.0]
    q[:, SAFE_ACTION] = 9.0
    out = []
    for ep in u_greedy:
        out.append([RecordedDecision(q, np.where(np.arange(10) == GREEDY, u, 0.0)) for u in ep])
    return out


def test_gate_theta_is_the_smallest_that_keeps_to_the_budget():
    eps = _episodes([[0.1, 0.2, 0.3, 0.4, 0.5], [0.6, 0.7, 0.8, 0.9, 1.0]])   # 10 decisions
    theta, share = theta_at_budget(SafeRule("gate", 1.0), eps, 0.2, candidates=[k / 20 for k in range(1, 21)])
    assert theta == pytest.approx(0.8) and share == 0.2          # 0.9 and 1.0 exceed it: 2 of 10
    assert departure_share(SafeRule("gate", 0.75), eps) == 0.3
    paper, share = theta_at_budget(SafeRule("paper", 1.0), eps, 0.2, candidates=[0.8, 0.85, 0.9, 0.95])
    assert paper == 0.85 and share == 0.2                         # strict: 0.8 itself departs at 0.8
    with pytest.raises(ValueError, match="over the budget"):
        theta_at_budget(SafeRule("gate", 1.0), eps, 0.05, candidates=[0.5])


def test_hysteresis_costs_more_departures_at_the_same_theta_and_the_budget_accounts_for_it():
    eps = _episodes([[0.1, 0.95, 0.6, 0.6, 0.1, 0.1, 0.1]])
    plain, hyst = SafeRule("gate", 0.9), SafeRule("gate", 0.9, leave=0.5, hold=2)
    assert departure_share(plain, eps) == pytest.approx(1 / 7)
    assert departure_share(hyst, eps) == pytest.approx(4 / 7)    # alarmed from 0.95 until two calm decisions
    theta, _ = theta_at_budget(hyst, eps, 0.15, candidates=np.linspace(0.1, 2.0, 39))
    assert departure_share(SafeRule("gate", theta, leave=0.5, hold=2), eps) <= 0.15


def test_lcb_kappa_is_the_largest_that_keeps_to_the_budget():
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(20):
        q = np.full((5, 10), 10.0)
        q[:, GREEDY] = 15.0 + rng.normal(0, rng.uniform(0.5, 5.0), 5)
        q[:, SAFE_ACTION] = 10.0
        episodes.append([RecordedDecision(q, np.zeros(10))])
    kappa, share = theta_at_budget(SafeRule("lcb", 1.0), episodes, 0.1, candidates=np.linspace(0.05, 10, 200))
    assert share <= 0.1 and departure_share(SafeRule("lcb", kappa + 0.05), episodes) > 0.1 or kappa == 10
