"""The ensemble's uncertainty statistics on Q arrays ([K, A] for one state, [N, K, A] for many).

Pure functions, so they can be tested on hand-made numbers.  c_v (SPEC §3) is the paper's
statistic: the members' standard deviation over the absolute mean, per action.
"""
from __future__ import annotations

import numpy as np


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


def confidence(c_v: np.ndarray | float, c_v_min: float, c_v_safe: float) -> np.ndarray:
    """Continuous confidence 1 - (c_v - c_v_min)/(c_v_safe - c_v_min): 1 at c_v_min, 0 at c_v_safe
    (not clipped; clip where a bounded value is wanted)."""
    if not c_v_safe > c_v_min:
        raise ValueError(f"c_v_safe ({c_v_safe}) must exceed c_v_min ({c_v_min})")
    return 1.0 - (np.asarray(c_v, dtype=np.float64) - c_v_min) / (c_v_safe - c_v_min)
