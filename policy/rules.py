"""The action rules: how an action follows from every member's Q [K, A], written once.

   "member"  RPF training: greedy on the episode's member Q_k (SPEC §3)
   "epsilon" DQN training: epsilon-greedy on its single network, epsilon from the run's transitions
   "greedy"  test time: argmax of the ensemble mean (for K=1 the single network)
   "safe"    the deployed policy: a SafeRule on an uncertainty u [A] (default: the paper's rule on
             c_v, SPEC §3: the best mean over the actions with c_v < c_v_safe, else a_safe)

The safe rule's named variants (SafeRule.kind, issue 36):
   "paper"     the best mean among the actions with u < theta, else the fallback (SPEC §3)
   "paper_le"  the same with u <= theta (the authors' later code accepts c_v <= theta)
   "gate"      the greedy action unless its own u exceeds theta, then the fallback: never another
               action than greedy or the fallback
   "lcb"       the greedy action while mean_k D_k - theta * std_k D_k > 0, D_k = Q_k(greedy) -
               Q_k(fallback) (theta is kappa), else the fallback
and, for gate and lcb, hysteresis: once alarmed the rule stays alarmed until the alarm ratio
(u_greedy / theta; for lcb theta * std D / mean D) has stayed below `leave` for `hold` decisions.

`choose_action` is the only place an action is chosen from Q.  It works on the legal actions
(`canon`, policy/legal_actions.canonical: each action's exact equivalent in the state; None:
every action is legal) and returns a `Decision` that also carries the greedy action, the legal
set and the actions the rule chose among, so that nothing else re-derives any of them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rpf.common.config import AgentConfig
from rpf.policy.fallbacks import FALLBACKS, HANDS_OVER
from rpf.policy.spaces import SAFE_ACTION
from rpf.policy.uncertainty import ensemble_stats

ACTION_RULES = ("member", "epsilon", "greedy", "safe")
SAFE_KINDS = ("paper", "paper_le", "gate", "lcb")
HYSTERESIS_KINDS = ("gate", "lcb")


@dataclass(frozen=True)
class SafeRule:
    """One named safe rule: its kind (SAFE_KINDS), its one hyperparameter theta (a threshold on u,
    or kappa for lcb) and, for gate and lcb, hysteresis (leave < 1 and hold >= 1; leave None: none).
    `detector` names the uncertainty u it reads (policy/detectors.py; "cv" is c_v): the caller
    computes u, the rule only compares it."""
    kind: str = "paper"
    theta: float = 0.02
    detector: str = "cv"
    leave: float | None = None
    hold: int = 0
    fallback: str = "brake"           # policy/fallbacks.FALLBACKS

    def __post_init__(self) -> None:
        if self.fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {self.fallback!r}")
        if self.kind == "lcb" and self.fallback in HANDS_OVER:
            raise ValueError(f"lcb compares Q of the greedy action with Q of its fallback; the {self.fallback} "
                             f"fallback's action is known only after the step, so lcb cannot use it")
        if self.kind not in SAFE_KINDS:
            raise ValueError(f"safe rule kind must be one of {SAFE_KINDS}, got {self.kind!r}")
        if isinstance(self.theta, bool) or not (math.isfinite(self.theta) and self.theta > 0):
            raise ValueError(f"safe rule {self.kind}: theta must be a positive finite number, got {self.theta!r}")
        if self.leave is not None:
            if self.kind not in HYSTERESIS_KINDS:
                raise ValueError(f"hysteresis is defined for {HYSTERESIS_KINDS}, not {self.kind!r}")
            if not (0.0 < self.leave <= 1.0) or isinstance(self.hold, bool) or not self.hold >= 1:
                raise ValueError(f"hysteresis needs 0 < leave <= 1 and hold >= 1, got leave={self.leave!r}, "
                                 f"hold={self.hold!r}")

    @property
    def name(self) -> str:
        """<kind>/<detector>, with +hyst<leave>x<hold> for hysteresis (the benchmark's policy names)."""
        return f"{self.kind}/{self.detector}" + (f"+hyst{self.leave:g}x{self.hold}" if self.leave is not None else "")


def rule_label(safe: SafeRule | None) -> str:
    """<kind>/<detector>[+hyst]/<fallback> of a safe rule (None: the default, the paper's rule on
    c_v with the brake fallback): what metrics, TensorBoard, the progress line and the benchmark
    call the rule in use."""
    safe = safe or SafeRule()
    return f"{safe.name}/{safe.fallback}"


@dataclass(frozen=True)
class SafeState:
    """What a hysteresis rule carries from one decision to the next (a new episode starts calm)."""
    alarmed: bool = False
    calm: int = 0                     # consecutive decisions with the alarm ratio below `leave`


@dataclass
class Decision:
    """An action and what it was chosen from."""
    action: int
    fell_back: bool = False           # the safe rule found no action with c_v < c_v_safe
    q: np.ndarray | None = None       # [K, A] of every member; None where no network decided (SUMO driver)
    greedy: int | None = None         # argmax of the ensemble mean over the legal actions (None: no network)
    legal: np.ndarray | None = None   # bool [A]: the legal actions (None: no network)
    candidates: np.ndarray | None = None   # bool [A]: the actions the rule took the best of (safe: those
                                           # under its threshold; None: no network, or a random pick)
    state: SafeState | None = None    # the safe rule's state after this decision (hysteresis)
    handover: bool = False            # the step goes to the SUMO driver (the `sumo` fallback); `action`
                                      # is then only nominal (a_safe's legal equivalent)


def greedy_actions(q: np.ndarray, legal: np.ndarray | None = None) -> np.ndarray:
    """The greedy action of every state of q [..., K, A]: the argmax of the ensemble mean over the
    legal actions (legal [..., A]; None: all), ties to the lowest index, the mean taken in q's own
    dtype.  The one definition: choose_action, the detectors and the benchmark all call it."""
    mean = np.asarray(q).mean(axis=-2)
    if legal is not None:
        mean = np.where(legal, mean, -np.inf)
    return np.argmax(mean, axis=-1)


def epsilon(step: int, cfg: AgentConfig) -> float:
    """DQN exploration rate: linear from eps_start to eps_end over eps_decay_steps, then flat."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    frac = min(1.0, step / cfg.eps_decay_steps) if cfg.eps_decay_steps > 0 else 1.0
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def choose_action(q: np.ndarray, rule: str, *, member: int = 0, eps: float = 0.0,
                  rng: np.random.Generator | None = None, c_v_safe: float | None = None,
                  canon: np.ndarray | None = None, safe: SafeRule | None = None, u: np.ndarray | None = None,
                  state: SafeState | None = None, fallback_action: int | None = None) -> Decision:
    """The action of `rule` (ACTION_RULES) from Q [K, A], among the legal actions of `canon` [A]
    (an action is legal when it is its own equivalent; None: all are).  Ties go to the lowest index.
    "safe" follows `safe` (None: the paper's rule at c_v_safe) on the uncertainty `u` [A] of its
    detector (None: c_v of q); its fallback is a_safe's legal equivalent, or `fallback_action`, the
    action of the rule's own fallback in this state (policy/fallbacks.fallback_action; needed for
    any but brake); `state` is the previous decision's Decision.state (hysteresis; None: calm)."""
    q = np.asarray(q)
    n_actions = q.shape[-1]
    if canon is None:
        legal, fallback = np.ones(n_actions, dtype=bool), SAFE_ACTION
    else:
        legal, fallback = canon == np.arange(n_actions), int(canon[SAFE_ACTION])

    def best(scores: np.ndarray, allowed: np.ndarray = legal) -> int:
        return int(np.argmax(np.where(allowed, scores, -np.inf)))

    greedy = int(greedy_actions(q, legal))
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
        if safe is None:
            if c_v_safe is None:
                raise ValueError("the safe rule needs a threshold c_v_safe or a SafeRule")
            safe = SafeRule("paper", float(c_v_safe))
        if fallback_action is not None:
            fallback = int(fallback_action)
        elif safe.fallback != "brake":
            raise ValueError(f"the {safe.fallback} fallback needs its action in this state (fallback_action=)")
        mean = q.mean(axis=0)
        if u is None:
            u = ensemble_stats(q)[2]
        elif np.shape(u) != (n_actions,):
            raise ValueError(f"u must hold one uncertainty per action, shape ({n_actions},), got {np.shape(u)}")
        action, fell_back, candidates, state = _safe(safe, q, mean, np.asarray(u, np.float64), legal, greedy,
                                                     fallback, state or SafeState())
        return Decision(action, fell_back, q, greedy, legal, candidates, state,
                        handover=fell_back and safe.fallback in HANDS_OVER)
    else:
        raise ValueError(f"action rule must be one of {ACTION_RULES}, got {rule!r}")
    return Decision(action, fell_back, q, greedy, legal, None if rule == "epsilon" else legal)


def _safe(r: SafeRule, q: np.ndarray, mean: np.ndarray, u: np.ndarray, legal: np.ndarray, greedy: int,
          fallback: int, state: SafeState) -> tuple[int, bool, np.ndarray, SafeState]:
    """(action, fell back, candidates, next state) of the safe rule `r` (the module docstring)."""
    if r.kind in ("paper", "paper_le"):
        under = legal & ((u <= r.theta) if r.kind == "paper_le" else (u < r.theta))
        if not under.any():
            return fallback, True, under, state
        return int(np.argmax(np.where(under, mean, -np.inf))), False, under, state
    ratio = alarm_ratio(r, q, u, greedy, fallback)
    # gate: alarmed when u exceeds theta; lcb: when mean - kappa std <= 0; an undefined ratio alarms
    enters = not (ratio <= 1.0 if r.kind == "gate" else ratio < 1.0)
    if r.leave is None or not state.alarmed:
        alarmed, calm = enters, 0
    else:                                                   # left after `hold` decisions in a row below `leave`
        calm = state.calm + 1 if ratio < r.leave else 0
        alarmed = calm < r.hold
        calm = calm if alarmed else 0
    action = fallback if alarmed else greedy
    candidates = np.zeros_like(legal)
    candidates[action] = True
    return action, alarmed, candidates, SafeState(alarmed, calm)


def alarm_ratio(r: SafeRule, q: np.ndarray, u: np.ndarray, greedy: int, fallback: int) -> float:
    """The gate's and lcb's alarm as a ratio to its level (>= 1: alarm): gate u[greedy] / theta;
    lcb theta * std_k D_k / mean_k D_k with D_k = Q_k(greedy) - Q_k(fallback) (inf where the mean is
    not positive: the greedy action is not surely better than the fallback)."""
    if r.kind == "gate":
        return float(u[greedy]) / r.theta
    d = q[:, greedy].astype(np.float64) - q[:, fallback]
    m, sd = float(d.mean()), float(d.std())
    if greedy == fallback:
        return 0.0                                           # the fallback is the greedy action
    return r.theta * sd / m if m > 0 else math.inf


def check_rule_fits(rule: str, k: int, c_v_safe: float) -> None:
    """Refuse a rule a network cannot follow, before any episode runs."""
    if rule not in ACTION_RULES:
        raise ValueError(f"action rule must be one of {ACTION_RULES}, got {rule!r}")
    if rule == "safe" and k < 2:
        raise ValueError(f"the safe policy needs an ensemble (K >= 2) for c_v; this network has K={k}")
    if not (isinstance(c_v_safe, (int, float)) and c_v_safe > 0 and math.isfinite(c_v_safe)):
        raise ValueError(f"c_v_safe must be a positive finite number, got {c_v_safe!r}")
