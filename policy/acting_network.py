"""The acting network: every member's Q of one state, from the weights the learner broadcasts; numpy only.

Why numpy and not torch: actors evaluate one state per step, and at that size a torch call's
dispatch costs more than the arithmetic (measured in bench/bench_learner.py); acting processes
then need no torch at all.  `ActingNetwork` holds the weights of an acting state (the dict the
learner broadcasts and a checkpoint holds, see `acting_state`).  It is the torch-free twin of
learner/network.py; the places that must change together are listed in policy/__init__.py.
"""
from __future__ import annotations

import math

import numpy as np

from rpf.policy.spaces import (
    EGO,
    HIDDEN_VEHICLE,
    LAYER_SHAPES,
    MASK,
    N_EGO_FEATURES,
    N_SLOTS,
    N_VEHICLE_FEATURES,
    OBS_DIM,
    VEHICLES,
    flat_size,
)


class WeightsError(ValueError):
    """An acting-weights dict has a missing/extra name, a wrong shape or dtype; the message names it."""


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
        unscaled, or None without a prior): what a training actor sends along (wire/batches.py)."""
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
