"""Shared inputs for the learner tests (not a test module): random batches, observations and
stacked weights.  Test modules import from here, never from each other."""
from __future__ import annotations

import numpy as np
import torch

from rpf.learner import network as net
from rpf.policy.spaces import MASK, N_SLOTS, OBS_DIM
from rpf.wire.batches import SampledBatch


def make_batch(k: int, b: int, seed: int, p_terminal: float = 0.2) -> SampledBatch:
    """A valid [K, B] SampledBatch: uniform features, ~60% of slots present, random actions,
    rewards in [-1, 1], a share p_terminal of terminal transitions, index = 0..K*B-1."""
    rng = np.random.default_rng(seed)

    def obs() -> np.ndarray:
        o = rng.uniform(-1, 1, (k, b, OBS_DIM)).astype(np.float32)
        o[..., MASK] = rng.random((k, b, N_SLOTS)) < 0.6
        return o

    return SampledBatch(obs=obs(), action=rng.integers(0, 10, (k, b)),
                        reward=rng.uniform(-1, 1, (k, b)).astype(np.float32),
                        next_obs=obs(), terminated=rng.random((k, b)) < p_terminal,
                        weight_version=np.zeros((k, b), np.int64), index=np.arange(k * b).reshape(k, b)).validate()


def random_obs(shape: tuple[int, ...], seed: int, p_present: float = 0.6) -> torch.Tensor:
    """Observations [*shape, 128] with a share p_present of slots present; the first state
    has no vehicle at all and the second every slot filled (the pool's edge cases)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(*shape, OBS_DIM, generator=g) * 2 - 1
    obs[..., MASK] = (torch.rand(*shape, N_SLOTS, generator=g) < p_present).float()
    flat = obs.reshape(-1, OBS_DIM)
    flat[0, MASK] = 0.0            # one state with no vehicle at all
    flat[1, MASK] = 1.0            # one with every slot filled
    return obs


def stacked(k: int, seed: int = 0) -> torch.Tensor:
    """K members' flat weights (network.init_flat), requiring grad."""
    return net.init_flat(k, torch.Generator().manual_seed(seed)).requires_grad_(True)
