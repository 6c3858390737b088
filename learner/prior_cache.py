"""Learner-side cache of the fixed prior's outputs p_k(s), p_k(s') per replay slot.

Why: the prior never changes, so recomputing it for every sampled transition is waste —
measured (bench/bench_learner.py) the prior's two extra network passes cost ~0.5 ms of a
K=10 update, while filling the cache costs one small forward per newly seen slot.
Why here and not in the replay: the replay stays ignorant of the prior; the cache keys on
SampledBatch.index (the replay slot) and checks, per entry, a 64-bit hash of s and one of s'
over their raw bits — so a slot the ring buffer has overwritten, or an index that is not a
slot at all, is only a miss, never a wrong value (a false hit needs two 64-bit hash
collisions at once).

Misses are computed for all K members at once by a compiled forward that handles one state
and member at a time (cache_kernels.member_forward), so a value's bits never depend on the other
transitions of its batch: a run resumed from a checkpoint, which does not store this cache,
repeats the same numbers.  In a long run about one transition per update misses (the one
just inserted); an empty cache (start, resume) costs ~60 us per slot over the first updates,
~30 s for 500,000 slots.
Memory: capacity x K x 2 x 10 float32 = 400 MB for 500,000 slots and K=10.
"""
from __future__ import annotations

import numpy as np
import torch

from rpf.common.spaces import N_ACTIONS, OBS_DIM
from rpf.learner import cache_kernels
from rpf.learner import network as net


class PriorCache:
    """`lookup(index, obs, next_obs)` -> (p(s), p(s')) [K, B, 10] of each member's own prior."""

    def __init__(self, prior_params: dict[str, torch.Tensor], k: int):
        self.k = k
        self.reload(prior_params)
        rng = np.random.default_rng(20200101)
        self._mult = rng.integers(0, 2**63, OBS_DIM, dtype=np.uint64) * np.uint64(2) + np.uint64(1)   # random odd

    def reload(self, prior_params: dict[str, torch.Tensor]) -> None:
        """New prior weights (a loaded checkpoint): take them and forget every entry."""
        self._prior = [np.array(prior_params[n].numpy(), np.float32, order="C") for n in net.LAYER_SHAPES]  # a copy
        self.clear()

    def clear(self) -> None:
        """Forget every entry."""
        self._values = np.empty((0, self.k, 2, N_ACTIONS), np.float32)
        self._keys = np.empty((0, 2), np.uint64)
        self._filled = np.empty(0, np.bool_)
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return int(self._values.shape[0])

    def _grow(self, needed: int) -> None:
        n = max(needed, 2 * len(self), 1024)
        values = np.empty((n, self.k, 2, N_ACTIONS), np.float32)
        keys, filled = np.zeros((n, 2), np.uint64), np.zeros(n, np.bool_)
        values[:len(self)], keys[:len(self)], filled[:len(self)] = self._values, self._keys, self._filled
        self._values, self._keys, self._filled = values, keys, filled

    def compute(self, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """[n, 128] x 2 -> prior outputs of all K members [n, K, 2, 10]."""
        n = obs.shape[0]
        states = np.ascontiguousarray(np.stack((obs, next_obs), axis=1).reshape(2 * n, OBS_DIM), np.float32)
        o = np.empty((2 * n, self.k, net.N_HEAD), np.float32)
        cache_kernels.member_forward(states, *self._prior, o)
        q = net.dueling(torch.from_numpy(o)).numpy()                   # [2n, K, 10]
        return np.ascontiguousarray(q.reshape(n, 2, self.k, N_ACTIONS).transpose(0, 2, 1, 3))

    def lookup(self, index: np.ndarray, obs: np.ndarray, next_obs: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """index [K, B] replay slots, obs/next_obs [K, B, 128] -> p(s), p(s') [K, B, 10], member k's
        prior for member k's rows; misses are computed and stored."""
        k, b = index.shape
        if k != self.k or obs.shape != (k, b, OBS_DIM) or next_obs.shape != obs.shape:
            raise ValueError(f"prior cache for K={self.k}: got index {index.shape}, obs {obs.shape}, "
                             f"next_obs {next_obs.shape}")
        if index.size and index.min() < 0:
            raise ValueError(f"replay index must be >= 0, got {int(index.min())}")
        obs, next_obs = np.ascontiguousarray(obs, np.float32), np.ascontiguousarray(next_obs, np.float32)
        index = np.ascontiguousarray(index, np.int64)
        hashes = np.empty((k, b, 2), np.uint64)
        cache_kernels.state_hashes(obs, next_obs, self._mult, hashes)
        if index.size and index.max() >= len(self):
            self._grow(int(index.max()) + 1)
        p_s, p_next = np.empty((k, b, N_ACTIONS), np.float32), np.empty((k, b, N_ACTIONS), np.float32)
        miss = np.empty((k, b), np.bool_)
        n_miss = cache_kernels.cache_gather(index, self._keys, self._filled, hashes, self._values, p_s, p_next, miss)
        if n_miss:
            mk, mb = np.nonzero(miss)
            vals = self.compute(obs[mk, mb], next_obs[mk, mb])                  # [n, K, 2, 10]
            slots = index[mk, mb]
            self._values[slots], self._keys[slots], self._filled[slots] = vals, hashes[mk, mb], True
            p_s[mk, mb], p_next[mk, mb] = vals[np.arange(n_miss), mk, 0], vals[np.arange(n_miss), mk, 1]
        self.misses += n_miss
        self.hits += index.size - n_miss
        return torch.from_numpy(p_s), torch.from_numpy(p_next)
