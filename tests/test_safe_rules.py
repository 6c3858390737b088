"""The safe rule's named variants (policy/rules.py, issue 36): paper and paper_le, gate, lcb and
hysteresis, on hand-made Q, each against its definition in the module docstring."""
from __future__ import annotations

import numpy as np
import pytest

from rpf.policy import choose_action
from rpf.policy.rules import SafeRule, SafeState, alarm_ratio
from rpf.policy.spaces import SAFE_ACTION

GREEDY = 5


def q_with(greedy_values: list[float], others: float = 10.0, safe_values: list[float] | None = None) -> np.ndarray:
    """[K, 10]: every action at `others`, the greedy action 5 at `greedy_values` per member."""
    q = np.full((len(greedy_values), 10), others)
    q[:, GREEDY] = greedy_values
    if safe_values is not None:
        q[:, SAFE_ACTION] = safe_values
    return q


def test_paper_is_strict_and_paper_le_accepts_the_threshold_itself():
    q = q_with([20.0, 20.0, 20.0, 20.0])
    u = np.full(10, 0.5)
    u[2] = 0.1                                                 # action 2 sits exactly at theta
    assert choose_action(q, "safe", safe=SafeRule("paper", 0.1), u=u).fell_back
    d = choose_action(q, "safe", safe=SafeRule("paper_le", 0.1), u=u)
    assert (d.action, d.fell_back) == (2, False) and d.candidates.tolist() == [i == 2 for i in range(10)]
    assert choose_action(q, "safe", c_v_safe=0.02).candidates.all()       # identical members: c_v 0


def test_the_default_safe_rule_is_the_papers_on_c_v():
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.normal(10.0, 1.0, (6, 10))
        a = choose_action(q, "safe", c_v_safe=0.05)
        b = choose_action(q, "safe", safe=SafeRule("paper", 0.05, "cv"))
        assert (a.action, a.fell_back) == (b.action, b.fell_back)


def test_gate_keeps_greedy_or_falls_back_and_never_switches():
    q = q_with([20.0, 20.0, 20.0, 20.0])
    u = np.zeros(10)
    u[GREEDY] = 0.3
    d = choose_action(q, "safe", safe=SafeRule("gate", 0.3), u=u)       # at theta: not exceeded
    assert (d.action, d.fell_back) == (GREEDY, False)
    d = choose_action(q, "safe", safe=SafeRule("gate", 0.29), u=u)
    assert (d.action, d.fell_back) == (SAFE_ACTION, True)                # not action 0, whose u is 0
    paper = choose_action(q, "safe", safe=SafeRule("paper", 0.29), u=u)
    assert paper.action not in (GREEDY, SAFE_ACTION) and not paper.fell_back   # the paper rule switches


def test_lcb_keeps_greedy_only_while_it_is_surely_better_than_the_fallback():
    sure = q_with([20.0, 20.5, 19.5, 20.0], safe_values=[10.0, 10.0, 10.0, 10.0])   # D = 10 +- 0.35
    unsure = q_with([25.0, 5.0, 30.0, 20.0], safe_values=[10.0, 10.0, 10.0, 10.0])  # D = 10 +- 9.4
    for kappa, keeps_unsure in ((1.0, True), (2.0, False)):
        assert choose_action(sure, "safe", safe=SafeRule("lcb", kappa)).action == GREEDY
        d = choose_action(unsure, "safe", safe=SafeRule("lcb", kappa))
        assert (d.action == GREEDY) is keeps_unsure and d.fell_back is not keeps_unsure
    d_mean = 10.0
    d_std = np.std([15.0, -5.0, 20.0, 10.0])
    assert alarm_ratio(SafeRule("lcb", 2.0), unsure, np.zeros(10), GREEDY, SAFE_ACTION) == pytest.approx(
        2.0 * d_std / d_mean)
    worse = q_with([9.0, 9.0, 9.0, 9.0], others=5.0, safe_values=[10.0, 10.0, 10.0, 10.0])
    assert choose_action(worse, "safe", safe=SafeRule("lcb", 0.5)).action == SAFE_ACTION    # greedy is a_safe here


def test_hysteresis_enters_at_theta_and_leaves_after_hold_decisions_below_leave():
    q = q_with([20.0, 20.0, 20.0, 20.0])
    rule = SafeRule("gate", 1.0, leave=0.5, hold=2)
    state, actions = SafeState(), []
    for u_greedy in (0.2, 1.5, 0.8, 0.4, 0.9, 0.3, 0.2, 0.8):
        u = np.zeros(10)
        u[GREEDY] = u_greedy
        d = choose_action(q, "safe", safe=rule, u=u, state=state)
        state = d.state
        actions.append(d.action)
    # calm; enters at 1.5; 0.8 is not below leave; 0.4 one calm step; 0.9 resets; 0.3, 0.2 two: left; 0.8 < 1: calm
    assert actions == [GREEDY, SAFE_ACTION, SAFE_ACTION, SAFE_ACTION, SAFE_ACTION, SAFE_ACTION, GREEDY, GREEDY]
    no_hyst = SafeRule("gate", 1.0)
    assert choose_action(q, "safe", safe=no_hyst, u=np.where(np.arange(10) == GREEDY, 0.8, 0.0),
                         state=SafeState(alarmed=True)).action == GREEDY


def test_bad_rules_and_inputs_are_named():
    for kwargs, match in (({"kind": "careful"}, "kind"), ({"theta": 0.0}, "theta"), ({"theta": float("nan")}, "theta"),
                          ({"kind": "paper", "leave": 0.5, "hold": 2}, "hysteresis"),
                          ({"kind": "gate", "leave": 1.5, "hold": 2}, "leave"),
                          ({"kind": "gate", "leave": 0.5, "hold": 0}, "hold")):
        with pytest.raises(ValueError, match=match):
            SafeRule(**kwargs)
    with pytest.raises(ValueError, match="one uncertainty per action"):
        choose_action(q_with([1.0, 2.0]), "safe", safe=SafeRule(), u=np.zeros(3))
    assert SafeRule("gate", 0.1, "std_offset", 0.5, 3).name == "gate/std_offset+hyst0.5x3"
