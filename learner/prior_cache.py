"""Learner-side cache of the fixed prior's outputs p_k(s), p_k(s') per replay slot.

Why: the prior never changes, so recomputing it for every sampled transition is waste —
measured (bench/bench_learner.py) 2 of the 5 stacked forwards of a K=10 update, ~25% of its
time at one thread, while filling the cache costs one small forward per newly seen slot.
Why here and not in the replay: the replay stays ignorant of the prior; the cache keys on
SampledBatch.index (the replay slot) and checks, per entry, a fingerprint of (s, s') — two
random projections of each, in float32 — so a slot the ring buffer has overwritten, or an
index that is not a slot at all, is only a miss, never a wrong value (a false hit would need
different states whose two projections both round to the same float32 values).

A miss is computed for all K members at once, one transition per call (measured: ~85 us,
and a fixed shape, so its bits never depend on other transitions: a run resumed from a
checkpoint, which does not store this cache, repeats the same numbers).  In a long run
about one transition per update misses (the one just inserted); an empty cache (start,
resume) costs ~85 us x capacity over the first updates, ~45 s for 500,000 slots.
Memory: capacity x K x 2 x 10 float32 = 400 MB for 500,000 slots and K=10.
"""
from __future__ import annotations

import numpy as np
import torch

from rpf.common.spaces import N_ACTIONS, OBS_DIM
from rpf.learner import network as net

N_PROJ = 2   # random projections per state in the fingerprint


class PriorCache:
    """`lookup(index, obs, next_obs)` -> (p(s), p(s')) [K, B, 10] of each member's own prior."""

    def __init__(self, prior_params: dict[str, torch.Tensor], k: int):
        self.k = k
        self._pack = net.PackedMembers(k)
        self._pack.load(0, prior_params)
        # torch, not numpy, does the projection: numpy's own BLAS threads, spinning after a
        # call, were measured to slow the update that follows by more than the lookup costs.
        self._proj = torch.from_numpy(np.random.default_rng(20200101).standard_normal((OBS_DIM, N_PROJ)).astype(np.float32))
        self.clear()

    def reload(self, prior_params: dict[str, torch.Tensor]) -> None:
        """New prior weights (a loaded checkpoint): take them and forget every entry."""
        self._pack.load(0, prior_params)
        self.clear()

    def clear(self) -> None:
        """Forget every entry."""
        self._values = np.empty((0, self.k, 2, N_ACTIONS), np.float32)
        self._keys = np.empty((0, 2 * N_PROJ), np.float32)
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return int(self._values.shape[0])

    def _grow(self, needed: int) -> None:
        n = max(needed, 2 * len(self), 1024)
        values = np.empty((n, self.k, 2, N_ACTIONS), np.float32)
        keys = np.full((n, 2 * N_PROJ), np.nan, np.float32)     # NaN never equals a fingerprint
        values[:len(self)], keys[:len(self)] = self._values, self._keys
        self._values, self._keys = values, keys

    def compute(self, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """[n, 128] x 2 -> prior outputs of all K members [n, K, 2, 10], one transition per call."""
        n = obs.shape[0]
        out = np.empty((n, self.k, 2, N_ACTIONS), np.float32)
        pair = torch.empty(2, OBS_DIM)
        with torch.inference_mode():
            for i in range(n):
                pair[0], pair[1] = torch.from_numpy(obs[i]), torch.from_numpy(next_obs[i])
                o, _ = self._pack.forward(pair.unsqueeze(0).expand(self.k, -1, -1))
                out[i] = net.dueling(o).numpy()                            # [K, 2, 10]
        return out

    def lookup(self, index: np.ndarray, obs: np.ndarray, next_obs: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """index [K, B] replay slots, obs/next_obs [K, B, 128] -> p(s), p(s') [K, B, 10], member k's
        prior for member k's rows; misses are computed and stored."""
        k, b = index.shape
        if k != self.k or obs.shape != (k, b, OBS_DIM) or next_obs.shape != obs.shape:
            raise ValueError(f"prior cache for K={self.k}: got index {index.shape}, obs {obs.shape}, "
                             f"next_obs {next_obs.shape}")
        if index.size and index.min() < 0:
            raise ValueError(f"replay index must be >= 0, got {int(index.min())}")
        both = torch.from_numpy(np.stack((obs, next_obs), axis=2)).view(k, b * 2, OBS_DIM)
        fp = torch.matmul(both, self._proj).view(k, b, 2 * N_PROJ).numpy()        # [K, B, 4] float32
        if index.size and index.max() >= len(self):
            self._grow(int(index.max()) + 1)
        member = np.arange(k)[:, None]
        out = self._values[index, member]                                        # [K, B, 2, 10]
        miss = ~(self._keys[index] == fp).all(axis=-1)
        n_miss = int(miss.sum())
        if n_miss:
            mk, mb = np.nonzero(miss)
            vals = self.compute(obs[mk, mb], next_obs[mk, mb])                  # [n, K, 2, 10]
            slots = index[mk, mb]
            self._values[slots], self._keys[slots] = vals, fp[mk, mb]
            out[mk, mb] = vals[np.arange(n_miss), mk]
        self.misses += n_miss
        self.hits += index.size - n_miss
        return torch.from_numpy(np.ascontiguousarray(out[:, :, 0])), torch.from_numpy(np.ascontiguousarray(out[:, :, 1]))
