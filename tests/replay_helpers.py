"""Transitions for the replay tests (not a test module)."""
from __future__ import annotations

import numpy as np

from rpf.wire.batches import Transitions


def numbered_prior(start: int, n: int, k: int) -> np.ndarray:
    """[n, K, 2, 10] prior outputs that say whose they are: [i, k, 0, 0] is the transition's
    global index (its reward in `numbered`), [i, k, 1, 0] is the member k."""
    prior = np.zeros((n, k, 2, 10), np.float32)
    prior[:, :, 0, 0] = np.arange(start, start + n, dtype=np.float32)[:, None]
    prior[:, :, 1, 0] = np.arange(k, dtype=np.float32)
    return prior


def numbered(start: int, n: int, k: int | None = 10, weight_version: int | None = None) -> Transitions:
    """Transitions whose reward is their global index (identifies them after storage), with
    prior outputs for K = k members (none for k=None: the DQN baseline)."""
    rng = np.random.default_rng(start)
    return Transitions(obs=rng.uniform(-1, 1, (n, 128)).astype(np.float32),
                       action=rng.integers(0, 10, n), reward=np.arange(start, start + n, dtype=np.float32),
                       next_obs=rng.uniform(-1, 1, (n, 128)).astype(np.float32),
                       terminated=rng.random(n) < 0.1,
                       weight_version=np.full(n, start if weight_version is None else weight_version, np.int64),
                       prior=None if k is None else numbered_prior(start, n, k))
