"""Transitions for the replay tests (not a test module)."""
from __future__ import annotations

import numpy as np

from rpf.common.batches import Transitions


def numbered(start: int, n: int) -> Transitions:
    """Transitions whose reward is their global index (identifies them after storage)."""
    rng = np.random.default_rng(start)
    return Transitions(obs=rng.uniform(-1, 1, (n, 128)).astype(np.float32),
                       action=rng.integers(0, 10, n), reward=np.arange(start, start + n, dtype=np.float32),
                       next_obs=rng.uniform(-1, 1, (n, 128)).astype(np.float32),
                       terminated=rng.random(n) < 0.1, weight_version=np.full(n, start, np.int64))
