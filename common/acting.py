"""The acting model: Q of all members, ensemble uncertainty c_v, every action rule; numpy only.

One module that training actors, evaluation and the learner (its broadcast weights) all use,
so there is one definition of how an action is chosen from Q.  Why numpy and not torch: actors
evaluate one state per step, and at that size a torch call's dispatch costs more than the
arithmetic (measured in bench/bench_learner.py); acting processes then need no torch at all.

The math is pure functions on Q arrays ([K, A] for one state, [N, K, A] for many) so it can be
tested on hand-made numbers; `ActingNetwork` holds the weights of an acting state (the dict the
learner broadcasts and a checkpoint holds, see `acting_state`); `choose_action` applies a rule.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rpf.common.config import AgentConfig
from rpf.common.spaces import (
    EGO,
    HIDDEN_VEHICLE,
    LAYER_SHAPES,
    MASK,
    N_EGO_FEATURES,
    N_SLOTS,
    N_VEHICLE_FEATURES,
    OBS_DIM,
    SAFE_ACTION,
    VEHICLES,
    flat_size,
)

# How an actor picks its action from Q [K, A]:
#   "member"  RPF training: greedy on the episode's member Q_k (SPEC §3)
#   "epsilon" DQN training: epsilon-greedy on its single network, epsilon from the run's transitions
#   "greedy"  test time: argmax of the ensemble mean (for K=1 the single network)
#   "safe"    the deployed policy: argmax of the mean over actions with c_v < c_v_safe, else a_safe
ACTION_RULES = ("member", "epsilon", "greedy", "safe")


class WeightsError(ValueError):
    """An acting-weights dict has a missing/extra name, a wrong shape or dtype; the message names it."""


# --- pure math on Q arrays ---------------------------------------------------------------
def ensemble_stats(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q [..., K, A] -> (mean, population std, c_v = std/|mean|), each [..., A].

    c_v is +inf where the mean is 0 and the std is not (treated as maximally uncertain),
    and 0 where both are 0."""
    q = np.asarray(q, dtype=np.float64)
    if q.ndim < 2:
        raise ValueError(f"q must be [..., K, A], got shape {q.shape}")
    mean = q.mean(axis=-2)
    std = q.std(axis=-2)                      # ddof=0: population std over the K members
    absmean = np.abs(mean)
    with np.errstate(divide="ignore", invalid="ignore"):
        c_v = np.where(absmean > 0, std / np.where(absmean > 0, absmean, 1.0), np.where(std > 0, np.inf, 0.0))
    return mean, std, c_v


def greedy_action(q_member: np.ndarray) -> int:
    """argmax_a of one member's Q [A] (ties: lowest index)."""
    return int(np.argmax(q_member))


def epsilon(step: int, cfg: AgentConfig) -> float:
    """DQN exploration rate: linear from eps_start to eps_end over eps_decay_steps, then flat."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    frac = min(1.0, step / cfg.eps_decay_steps) if cfg.eps_decay_steps > 0 else 1.0
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def epsilon_greedy(q_member: np.ndarray, eps: float, rng: np.random.Generator) -> int:
    """With probability eps a uniformly random action, else greedy."""
    if not 0.0 <= eps <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {eps}")
    if rng.random() < eps:
        return int(rng.integers(len(q_member)))
    return greedy_action(q_member)


def safe_action(q: np.ndarray, c_v_safe: float) -> tuple[int, bool]:
    """SPEC §3 deployed policy on one state's q [K, A]: argmax of the mean over the actions
    with c_v < c_v_safe; SAFE_ACTION if none qualifies.  Returns (action, fell_back)."""
    mean, _, c_v = ensemble_stats(q)
    ok = c_v < c_v_safe
    if not ok.any():
        return SAFE_ACTION, True
    return int(np.argmax(np.where(ok, mean, -np.inf))), False


def confidence(c_v: np.ndarray | float, c_v_min: float, c_v_safe: float) -> np.ndarray:
    """Continuous confidence 1 - (c_v - c_v_min)/(c_v_safe - c_v_min): 1 at c_v_min, 0 at c_v_safe
    (not clipped; clip where a bounded value is wanted)."""
    if not c_v_safe > c_v_min:
        raise ValueError(f"c_v_safe ({c_v_safe}) must exceed c_v_min ({c_v_min})")
    return 1.0 - (np.asarray(c_v, dtype=np.float64) - c_v_min) / (c_v_safe - c_v_min)


@dataclass
class Decision:
    """An action and what it was chosen from."""
    action: int
    fell_back: bool = False           # the safe rule found no action with c_v < c_v_safe
    q: np.ndarray | None = None       # [K, A] of every member; None where no network decided (SUMO driver)


def choose_action(q: np.ndarray, rule: str, *, member: int = 0, eps: float = 0.0,
                  rng: np.random.Generator | None = None, c_v_safe: float | None = None,
                  canon: np.ndarray | None = None) -> Decision:
    """The one place an action is chosen from Q [K, A] (rules: ACTION_RULES; "safe" needs c_v_safe).
    `canon` [A]: each action's exact equivalent in this state (common/legal_actions.canonical);
    given, only legal actions (their own equivalent) are chosen, the fallback among them."""
    if canon is not None:
        return _choose_legal(q, rule, canon, member, eps, rng, c_v_safe)
    if rule == "member":
        if not 0 <= member < q.shape[0]:
            raise ValueError(f"member must be in 0..{q.shape[0] - 1}, got {member}")
        return Decision(greedy_action(q[member]), False, q)
    if rule == "epsilon":
        if rng is None:
            raise ValueError("the epsilon rule needs a random generator")
        return Decision(epsilon_greedy(q[0], eps, rng), False, q)
    if rule == "greedy":
        return Decision(greedy_action(q.mean(axis=0)), False, q)
    if rule == "safe":
        if c_v_safe is None:
            raise ValueError("the safe rule needs a threshold c_v_safe")
        action, fell_back = safe_action(q, c_v_safe)
        return Decision(action, fell_back, q)
    raise ValueError(f"action rule must be one of {ACTION_RULES}, got {rule!r}")


def _choose_legal(q: np.ndarray, rule: str, canon: np.ndarray, member: int, eps: float,
                  rng: np.random.Generator | None, c_v_safe: float | None) -> Decision:
    """choose_action over the legal actions: the same rules with the others' scores at -inf."""
    legal = canon == np.arange(canon.shape[0])
    masked = lambda scores: np.where(legal, scores, -np.inf)     # one expression, three rules
    if rule == "member":
        if not 0 <= member < q.shape[0]:
            raise ValueError(f"member must be in 0..{q.shape[0] - 1}, got {member}")
        return Decision(int(np.argmax(masked(q[member]))), False, q)
    if rule == "epsilon":
        if rng is None:
            raise ValueError("the epsilon rule needs a random generator")
        if not 0.0 <= eps <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {eps}")
        if rng.random() < eps:
            return Decision(int(rng.choice(np.flatnonzero(legal))), False, q)
        return Decision(int(np.argmax(masked(q[0]))), False, q)
    if rule == "greedy":
        return Decision(int(np.argmax(masked(q.mean(axis=0)))), False, q)
    if rule == "safe":
        if c_v_safe is None:
            raise ValueError("the safe rule needs a threshold c_v_safe")
        mean, _, c_v = ensemble_stats(q)
        ok = legal & (c_v < c_v_safe)
        if not ok.any():
            return Decision(int(canon[SAFE_ACTION]), True, q)
        return Decision(int(np.argmax(np.where(ok, mean, -np.inf))), False, q)
    raise ValueError(f"action rule must be one of {ACTION_RULES}, got {rule!r}")


def check_rule_fits(rule: str, k: int, c_v_safe: float) -> None:
    """Refuse a rule a network cannot follow, before any episode runs."""
    if rule not in ACTION_RULES:
        raise ValueError(f"action rule must be one of {ACTION_RULES}, got {rule!r}")
    if rule == "safe" and k < 2:
        raise ValueError(f"the safe policy needs an ensemble (K >= 2) for c_v; this network has K={k}")
    if not (isinstance(c_v_safe, (int, float)) and c_v_safe > 0 and math.isfinite(c_v_safe)):
        raise ValueError(f"c_v_safe must be a positive finite number, got {c_v_safe!r}")


# --- acting states: the weights actors use ---------------------------------------------------
def named_arrays(flat: np.ndarray, k: int, prefix: str) -> dict[str, np.ndarray]:
    """Name-major flat float32 vector of K members -> {prefix + name: C-contiguous [K, *shape] copy}."""
    flat = np.asarray(flat)
    if flat.shape != (flat_size(k),):
        raise WeightsError(f"flat weights have shape {flat.shape}, expected ({flat_size(k)},) for K={k}")
    out, pos = {}, 0
    for name, shape in LAYER_SHAPES.items():
        n = k * math.prod(shape)
        out[prefix + name] = np.array(flat[pos:pos + n].reshape(k, *shape), dtype=np.float32, order="C")
        pos += n
    return out


def acting_state(online_flat: np.ndarray, prior_flat: np.ndarray | None, k: int, beta: float) -> dict[str, np.ndarray]:
    """The acting-state dict ("online.w1": [K,4,32], ..., "prior.*" when beta != 0, "beta": 0-d)
    from the learner's flat weight vectors: what the learner broadcasts and evaluation loads."""
    if (prior_flat is None) != (beta == 0.0):
        raise WeightsError(f"beta={beta} needs {'a' if beta else 'no'} prior")
    out = named_arrays(online_flat, k, "online.")
    if prior_flat is not None:
        out.update(named_arrays(prior_flat, k, "prior."))
    out["beta"] = np.array(beta, dtype=np.float32)
    return out


def expected_shapes(k: int, with_prior: bool) -> dict[str, tuple[int, ...]]:
    """The names and shapes of an acting state for K members."""
    out = {f"online.{n}": (k, *s) for n, s in LAYER_SHAPES.items()}
    if with_prior:
        out.update({f"prior.{n}": (k, *s) for n, s in LAYER_SHAPES.items()})
    out["beta"] = ()
    return out


def validate_acting_state(state: dict[str, np.ndarray]) -> tuple[int, float]:
    """Check names, shapes and dtypes; return (K, beta) or raise WeightsError naming the problem."""
    if not isinstance(state, dict):
        raise WeightsError(f"acting state must be a dict of numpy arrays, got {type(state).__name__}")
    if "beta" not in state or "online.w1" not in state:
        raise WeightsError(f"acting state lacks 'beta' or 'online.w1' (has {sorted(state)[:6]}...)")
    b = np.asarray(state["beta"])
    if b.shape != () or not np.isfinite(b) or b.dtype.kind != "f":
        raise WeightsError(f"beta: expected a finite 0-d float array, got shape {b.shape} dtype {b.dtype}")
    beta = float(b)
    k = int(np.asarray(state["online.w1"]).shape[0]) if np.ndim(state["online.w1"]) == 3 else -1
    want = expected_shapes(k, with_prior=beta != 0.0)
    missing, extra = sorted(set(want) - set(state)), sorted(set(state) - set(want))
    if missing or extra:
        raise WeightsError(f"acting state for K={k}, beta={beta}: missing {missing}, unexpected {extra}")
    for name, shape in want.items():
        arr = state[name]
        if not isinstance(arr, np.ndarray) or arr.dtype != np.float32:
            raise WeightsError(f"{name}: expected a float32 numpy array, got {type(arr).__name__} "
                               f"of dtype {getattr(arr, 'dtype', '-')}")
        if arr.shape != shape:
            raise WeightsError(f"{name}: shape {arr.shape}, expected {shape}")
        if not np.isfinite(arr).all():
            raise WeightsError(f"{name}: contains NaN or inf")
    return k, beta


# --- the acting network ---------------------------------------------------------------------
class ActingNetwork:
    """All K members (online + beta * prior) for acting, from an acting-state dict.

    Online and prior are stacked as 2K members with the prior's output layer pre-scaled by
    beta (the dueling head is linear), so one pass gives f_k and beta*p_k; Q_k is their sum."""

    def __init__(self, state: dict[str, np.ndarray]):
        self.load(state)

    def load(self, state: dict[str, np.ndarray]) -> None:
        """Replace the weights (validated first; on error the old weights stay)."""
        k, beta = validate_acting_state(state)
        parts = ["online"] + (["prior"] if beta != 0.0 else [])
        w = {}
        for n in LAYER_SHAPES:
            stack = [state[f"{p}.{n}"] * (beta if p == "prior" and n in ("w5", "b5") else 1.0) for p in parts]
            arr = np.concatenate(stack).astype(np.float32)
            w[n] = arr[:, None, :] if n.startswith("b") else arr             # biases [M, 1, out]
        m = w["w1"].shape[0]
        # One state: layer 1 is shared input -> one 2-d matmul [n, 4] @ [4, M*32].
        self._w1_flat = np.ascontiguousarray(w["w1"].transpose(1, 0, 2).reshape(N_VEHICLE_FEATURES, -1))
        self._b1_flat = w["b1"].reshape(-1)
        self.k, self.beta, self._m, self._w = k, beta, m, w

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """One state [128] -> Q [K, 10] of every member."""
        return self._sum(self._member_q(obs))

    def q_and_prior(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """One state [128] -> (Q [K, 10] as q_values gives it, the prior's own p_k [K, 10]
        unscaled, or None without a prior): what a training actor sends along (common/batches.py)."""
        q = self._member_q(obs)
        if self._m == self.k:
            return q, None
        return self._sum(q), q[self.k:] / np.float32(self.beta)

    def _member_q(self, obs: np.ndarray) -> np.ndarray:
        """One state -> Q [M, 10] of the M stacked networks (online, then beta-scaled prior)."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape != (OBS_DIM,):
            raise ValueError(f"obs must have shape ({OBS_DIM},), got {obs.shape}")
        w, m = self._w, self._m
        present = obs[MASK] > 0.5
        xv = obs[VEHICLES].reshape(N_SLOTS, N_VEHICLE_FEATURES)[present]          # only present slots
        if xv.shape[0]:
            h = xv @ self._w1_flat
            h += self._b1_flat
            np.maximum(h, 0.0, out=h)
            h = np.matmul(h.reshape(-1, m, HIDDEN_VEHICLE).transpose(1, 0, 2), w["w2"])  # [M, n, 32]
            h += w["b2"]
            pooled = h.max(axis=1)
            np.maximum(pooled, 0.0, out=pooled)          # max of relu = relu of max
        else:
            pooled = np.zeros((m, HIDDEN_VEHICLE), dtype=np.float32)
        z = np.empty((m, 1, HIDDEN_VEHICLE + N_EGO_FEATURES), dtype=np.float32)
        z[:, 0, :HIDDEN_VEHICLE] = pooled
        z[:, 0, HIDDEN_VEHICLE:] = obs[EGO]
        return self._head(z)[:, 0]

    def _sum(self, q: np.ndarray) -> np.ndarray:
        """[M, ...] stacked Q -> [K, ...] online + beta * prior."""
        return q[:self.k] + q[self.k:] if self._m > self.k else q

    def q_values_batch(self, obs: np.ndarray) -> np.ndarray:
        """Many states [N, 128] -> Q [N, K, 10]."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != OBS_DIM:
            raise ValueError(f"obs must have shape (N, {OBS_DIM}), got {obs.shape}")
        w, m, n = self._w, self._m, obs.shape[0]
        xv = obs[:, VEHICLES].reshape(n * N_SLOTS, N_VEHICLE_FEATURES)
        h = np.matmul(xv, w["w1"])                                           # [M, N*25, 32]
        h += w["b1"]
        np.maximum(h, 0.0, out=h)
        h = np.matmul(h, w["w2"])
        h += w["b2"]
        np.maximum(h, 0.0, out=h)
        h = h.reshape(m, n, N_SLOTS, HIDDEN_VEHICLE) * (obs[:, MASK] > 0.5)[None, :, :, None]
        z = np.concatenate((h.max(axis=2), np.broadcast_to(obs[:, EGO], (m, n, N_EGO_FEATURES))), axis=-1)
        return self._sum(self._head(z)).transpose(1, 0, 2)

    def _head(self, z: np.ndarray) -> np.ndarray:
        """z [M, N, 35] -> Q [M, N, 10] of each stacked network (the prior's pre-scaled)."""
        w = self._w
        h = np.matmul(z, w["w3"])
        h += w["b3"]
        np.maximum(h, 0.0, out=h)
        h = np.matmul(h, w["w4"])
        h += w["b4"]
        np.maximum(h, 0.0, out=h)
        o = np.matmul(h, w["w5"])
        o += w["b5"]
        adv = o[..., 1:]
        return o[..., :1] + adv - adv.mean(axis=-1, keepdims=True)
