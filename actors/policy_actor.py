"""Actors for the episode loop: a Q-ensemble following one action rule, and SUMO's own driver.

`PolicyActor` is the same class for training and evaluation (Acme's shape: select_action /
observe / update).  Training: rule "member" (RPF: one member drawn uniformly per episode,
greedy on Q_k) or "epsilon" (DQN: epsilon-greedy with epsilon from the run's transition
count), with an adder and a variable client.  Evaluation: rule "greedy" (argmax of the
ensemble mean) or "safe" (SPEC §3's deployed policy), with neither.  How an action follows
from Q is policy/rules.choose_action, the one definition.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rpf.actors.core import Adder, VariableClient
from rpf.common.config import AgentConfig, EnvConfig
from rpf.policy import ActingNetwork, Decision, check_rule_fits, choose_action, epsilon
from rpf.policy.detectors import Fitted, legal_and_safe, per_action
from rpf.policy.fallbacks import HANDS_OVER, fallback_action
from rpf.policy.legal_actions import canonical
from rpf.policy.rules import SafeRule, SafeState
from rpf.policy.spaces import SAFE_ACTION
from rpf.policy.threshold import Threshold, resolve

NEEDS_FIT = ("std_offset", "input_range", "combined")   # detectors with fitted constants


class PolicyActor:
    """Chooses with `rule` on the ensemble `net`; stores through `adder` when it has one.

    `c_v_safe`: the threshold of the safe rule and of the confidence and c_v statistics: a
    Threshold (resolved by the caller: policy/threshold.resolve), a plain number (taken as an
    override), or None (agent.c_v_safe if set, else the paper's 0.02).  `legal_lanes`: the
    road's lanes where only legal actions are chosen (policy/legal_actions.py; agent.legal_actions,
    or a checkpoint trained so: ActingCheckpoint.legal_lanes), None: every action.  `safe_rule`: the
    safe rule's named variant (policy/rules.SafeRule; None: the paper's rule on c_v at c_v_safe),
    reading its detector (policy/detectors.py) with the constants `detectors` fitted for the model."""

    def __init__(self, net: ActingNetwork | None, rule: str, cfg: AgentConfig | None = None, *,
                 rng: np.random.Generator | None = None, adder: Adder | None = None,
                 variable_client: VariableClient | None = None, c_v_safe: float | Threshold | None = None,
                 name: str = "", legal_lanes: int | None = None, safe_rule: SafeRule | None = None,
                 detectors: Fitted | None = None, env_cfg: EnvConfig | None = None):
        self.expect = None if cfg is None else (cfg.k, float(np.float32(cfg.beta)))   # (K, beta) weights must have
        self.cfg = cfg or AgentConfig()
        self.rule = rule
        self.c_v_min = self.cfg.c_v_min
        self.set_threshold(c_v_safe if isinstance(c_v_safe, Threshold) else
                           resolve(self.cfg, c_v_safe, flag_name="PolicyActor(c_v_safe=...)"))
        if net is not None:
            check_rule_fits(rule, net.k, self.c_v_safe)
        if rule in ("member", "epsilon") and rng is None:
            raise ValueError(f"rule {rule!r} needs a random generator")
        self.net, self.rng, self.adder, self.variable_client = net, rng, adder, variable_client
        self.name = name or rule
        self.legal_lanes = legal_lanes
        if safe_rule is not None and rule != "safe":
            raise ValueError(f"a safe rule ({safe_rule.name}) needs rule 'safe', not {rule!r}")
        if safe_rule is not None and safe_rule.detector in NEEDS_FIT and detectors is None:
            raise ValueError(f"detector {safe_rule.detector!r} needs constants fitted for the model (detectors=)")
        if safe_rule is not None and safe_rule.fallback == "follow" and env_cfg is None:
            raise ValueError(f"the {safe_rule.fallback} fallback needs the env's constants (env_cfg=)")
        if safe_rule is not None and safe_rule.fallback in HANDS_OVER and adder is not None:
            raise ValueError(f"the {safe_rule.fallback} fallback hands steps to the SUMO driver, whose actions "
                             f"are not this actor's to store: no adder with it")
        self.safe_rule, self.detectors, self.env_cfg = safe_rule, detectors, env_cfg
        self._safe_state = SafeState()
        self.version = -1          # version of the weights acted with (set by the variable client)
        self.member = 0            # the episode's member (rule "member")
        self.env_steps = 0
        self.global_steps = 0      # transitions of the whole run, for the DQN epsilon schedule
        self._prior_s: np.ndarray | None = None    # p_k(s) [K, 10] of the state last chosen on
        self._next: tuple | None = None            # (version, next_obs, Q, p) computed in observe

    def set_threshold(self, threshold: Threshold) -> None:
        self.threshold = threshold
        self.c_v_safe = threshold.value

    @property
    def k(self) -> int:
        return 0 if self.net is None else self.net.k

    def set_weights(self, version: int, weights: dict[str, np.ndarray]) -> None:
        """New acting weights (validated by ActingNetwork, and against this actor's K and beta
        when it has a config: a message of another run's shape is refused; on error the old
        weights stay)."""
        net = ActingNetwork(weights)
        if self.expect is not None and (net.k, net.beta) != self.expect:
            raise ValueError(f"weights for K={net.k}, beta={net.beta}; this actor runs K={self.expect[0]}, "
                             f"beta={self.expect[1]}")
        check_rule_fits(self.rule, net.k, self.c_v_safe)
        self.net = net
        self.version = version

    # --- actors/core.Actor ---------------------------------------------------------------
    def observe_first(self, obs: np.ndarray) -> None:
        if self.net is None:
            raise RuntimeError(f"actor {self.name!r} has no weights yet")
        if self.rule == "member":
            self.member = int(self.rng.integers(self.net.k))
        self._safe_state = SafeState()

    def select_action(self, obs: np.ndarray) -> Decision:
        nxt, self._next = self._next, None
        if nxt is not None and nxt[0] == self.version and nxt[1] is obs:
            q, self._prior_s = nxt[2], nxt[3]           # computed by observe() for this state
        elif self.adder is not None:
            q, self._prior_s = self.net.q_and_prior(obs)    # [K, 10], prior p_k [K, 10] or None
        else:
            q = self.net.q_values(obs)                  # evaluation: nothing is stored
        eps = epsilon(max(self.global_steps, self.env_steps), self.cfg) if self.rule == "epsilon" else 0.0
        canon = None if self.legal_lanes is None else canonical(obs, self.legal_lanes)
        u = fb = None
        if self.safe_rule is not None:
            legal, a_safe = (None, SAFE_ACTION) if canon is None else legal_and_safe(canon)
            u = per_action(self.safe_rule.detector, q, obs, legal, self.detectors, safe_action=a_safe)
            fb = fallback_action(self.safe_rule.fallback, obs, self.env_cfg, canon)
        d = choose_action(q, self.rule, member=self.member, eps=eps, rng=self.rng, c_v_safe=self.c_v_safe,
                          canon=canon, safe=self.safe_rule, u=u, state=self._safe_state, fallback_action=fb)
        if d.state is not None:
            self._safe_state = d.state
        return d

    def observe(self, obs: np.ndarray, decision: Decision, reward: float, next_obs: np.ndarray,
                terminated: bool, truncated: bool) -> None:
        self.env_steps += 1
        if self.adder is not None:
            prior = None
            if self._prior_s is not None and not (truncated and not terminated):
                # The transition carries p_k(s) and p_k(s') (wire/batches.py); s' is the next
                # state chosen on, so its Q is kept for select_action.  A terminal s' is never
                # bootstrapped from: zeros.
                if terminated:
                    p_next = np.zeros_like(self._prior_s)
                else:
                    q_next, p_next = self.net.q_and_prior(next_obs)
                    self._next = (self.version, next_obs, q_next, p_next)
                prior = np.stack((self._prior_s, p_next), axis=1)          # [K, 2, 10]
            self.adder.add(obs, decision.action, reward, next_obs, terminated, truncated, self.version, prior)
            if terminated or truncated:
                self.adder.end_episode()

    def update(self) -> None:
        if self.variable_client is not None:
            self.variable_client.update()


class FunctionActor:
    """An actor whose action is a function of the observation: no network, nothing stored
    (a fixed or random baseline in tests and benchmarks)."""
    ego_driver = "agent"

    def __init__(self, choose: Callable[[np.ndarray], int], name: str):
        self._choose, self.name = choose, name

    def observe_first(self, obs: np.ndarray) -> None:
        pass

    def select_action(self, obs: np.ndarray) -> Decision:
        return Decision(int(self._choose(obs)))

    def observe(self, obs, decision, reward, next_obs, terminated, truncated) -> None:
        pass

    def update(self) -> None:
        pass


class SumoDriverActor(FunctionActor):
    """SUMO drives the ego; the action sent is ignored by HighwayEnv(ego_driver='sumo').
    Evaluating it through the same loop must give normalised return 1.0."""
    ego_driver = "sumo"

    def __init__(self):
        super().__init__(lambda obs: SAFE_ACTION, "sumo_driver")
