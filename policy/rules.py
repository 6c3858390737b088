"""The action rules: how an action follows from every member's Q [K, A], written once.

   "member"  RPF training: greedy on the episode's member Q_k (SPEC §3)
   "epsilon" DQN training: epsilon-greedy on its single network, epsilon from the run's transitions
   "greedy"  test time: argmax of the ensemble mean (for K=1 the single network)
   "safe"    the deployed policy: argmax of the mean over actions with c_v < c_v_safe, else a_safe

`choose_action` is the only place an action is chosen from Q.  It works on the legal actions
(`canon`, policy/legal_actions.canonical: each action's exact equivalent in the state; None:
every action is legal) and returns a `Decision` that also carries the greedy action and the
legal set, so that nothing else re-derives either.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rpf.common.config import AgentConfig
from rpf.policy.spaces import SAFE_ACTION
from rpf.policy.uncertainty import ensemble_stats

ACTION_RULES = ("member", "epsilon", "greedy", "safe")


@dataclass
class Decision:
    """An action and what it was chosen from."""
    action: int
    fell_back: bool = False           # the safe rule found no action with c_v < c_v_safe
    q: np.ndarray | None = None       # [K, A] of every member; None where no network decided (SUMO driver)
    greedy: int | None = None         # argmax of the ensemble mean over the legal actions (None: no network)
    legal: np.ndarray | None = None   # bool [A]: the actions it chose among (None: no network)


def epsilon(step: int, cfg: AgentConfig) -> float:
    """DQN exploration rate: linear from eps_start to eps_end over eps_decay_steps, then flat."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    frac = min(1.0, step / cfg.eps_decay_steps) if cfg.eps_decay_steps > 0 else 1.0
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def choose_action(q: np.ndarray, rule: str, *, member: int = 0, eps: float = 0.0,
                  rng: np.random.Generator | None = None, c_v_safe: float | None = None,
                  canon: np.ndarray | None = None) -> Decision:
    """The action of `rule` (ACTION_RULES; "safe" needs c_v_safe) from Q [K, A], among the legal
    actions of `canon` [A] (an action is legal when it is its own equivalent; None: all are).
    Ties go to the lowest index.  The safe rule's fallback is a_safe's legal equivalent."""
    q = np.asarray(q)
    n_actions = q.shape[-1]
    if canon is None:
        legal, fallback = np.ones(n_actions, dtype=bool), SAFE_ACTION
    else:
        legal, fallback = canon == np.arange(n_actions), int(canon[SAFE_ACTION])

    def best(scores: np.ndarray, allowed: np.ndarray = legal) -> int:
        return int(np.argmax(np.where(allowed, scores, -np.inf)))

    greedy = best(q.mean(axis=0))
    fell_back = False
    if rule == "member":
        if not 0 <= member < q.shape[0]:
            raise ValueError(f"member must be in 0..{q.shape[0] - 1}, got {member}")
        action = best(q[member])
    elif rule == "epsilon":
        if rng is None:
            raise ValueError("the epsilon rule needs a random generator")
        if not 0.0 <= eps <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {eps}")
        action = int(rng.choice(np.flatnonzero(legal))) if rng.random() < eps else best(q[0])
    elif rule == "greedy":
        action = greedy
    elif rule == "safe":
        if c_v_safe is None:
            raise ValueError("the safe rule needs a threshold c_v_safe")
        mean, _, c_v = ensemble_stats(q)
        under = legal & (c_v < c_v_safe)
        fell_back = not under.any()
        action = fallback if fell_back else best(mean, under)
    else:
        raise ValueError(f"action rule must be one of {ACTION_RULES}, got {rule!r}")
    return Decision(action, fell_back, q, greedy, legal)


def check_rule_fits(rule: str, k: int, c_v_safe: float) -> None:
    """Refuse a rule a network cannot follow, before any episode runs."""
    if rule not in ACTION_RULES:
        raise ValueError(f"action rule must be one of {ACTION_RULES}, got {rule!r}")
    if rule == "safe" and k < 2:
        raise ValueError(f"the safe policy needs an ensemble (K >= 2) for c_v; this network has K={k}")
    if not (isinstance(c_v_safe, (int, float)) and c_v_safe > 0 and math.isfinite(c_v_safe)):
        raise ValueError(f"c_v_safe must be a positive finite number, got {c_v_safe!r}")
