"""Statistics a reader can check for the OOD benchmark's detectors and safe rules (issue 36).

Why these: a detector is judged per episode on equal windows (the same number of decisions from
the first step the novel element is observed, `window_score`), by its AUROC with an
episode-cluster bootstrap interval (`bootstrap_auroc`; steps of one episode are not independent,
so episodes are what is resampled), two detectors on the same episodes by the paired bootstrap
of their difference (`paired_auroc_difference`), and by the true-positive rate a threshold set
at a given in-distribution false-positive rate leaves (`tpr_at_fpr`).  Two policies on the same
instances are compared by the exact McNemar test on the discordant pairs (`mcnemar_exact`), and
several families by Holm's step-down correction (`holm`).  numpy only.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from rpf.evaluation.ood.stats import auroc
from rpf.policy.detectors import threshold_at_budget

N_BOOT = 2000


def window_score(step_scores: Sequence[float], start: int | None, n: int) -> float:
    """An episode's score on its window: the max of the decisions start .. start + n - 1 (fewer
    where the episode ends earlier); NaN where the window is empty (start None: never observed)."""
    if n < 1:
        raise ValueError(f"a window needs at least one decision, got n={n}")
    if start is None:
        return math.nan
    window = np.asarray(step_scores, dtype=np.float64)[start:start + n]
    window = window[~np.isnan(window)]
    return float(window.max()) if window.size else math.nan


def _clean(x: Sequence[float]) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    return a[~np.isnan(a)]


def bootstrap_auroc(positive: Sequence[float], negative: Sequence[float], n_boot: int = N_BOOT,
                    seed: int = 0) -> tuple[float, float, float]:
    """(AUROC, 2.5%, 97.5%) of per-episode scores, episodes resampled with replacement on each
    side (NaN episodes left out first); NaNs when a side is empty."""
    pos, neg = _clean(positive), _clean(negative)
    if pos.size == 0 or neg.size == 0:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    boots = [auroc(pos[rng.integers(pos.size, size=pos.size)], neg[rng.integers(neg.size, size=neg.size)])
             for _ in range(n_boot)]
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return auroc(pos, neg), float(lo), float(hi)


def paired_auroc_difference(pos_a: Sequence[float], pos_b: Sequence[float], neg_a: Sequence[float],
                            neg_b: Sequence[float], n_boot: int = N_BOOT, seed: int = 0) -> tuple[float, float, float]:
    """(AUROC(a) - AUROC(b), 2.5%, 97.5%): detectors a and b scored on the same episodes (the
    i-th entries belong to one episode), the same episodes resampled for both."""
    arrays = [np.asarray(x, dtype=np.float64) for x in (pos_a, pos_b, neg_a, neg_b)]
    if arrays[0].shape != arrays[1].shape or arrays[2].shape != arrays[3].shape:
        raise ValueError("paired detectors need scores of the same episodes: shapes "
                         f"{[a.shape for a in arrays]}")
    pa, pb, na, nb = arrays
    ok_p, ok_n = ~(np.isnan(pa) | np.isnan(pb)), ~(np.isnan(na) | np.isnan(nb))
    pa, pb, na, nb = pa[ok_p], pb[ok_p], na[ok_n], nb[ok_n]
    if pa.size == 0 or na.size == 0:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    diffs = []
    for _ in range(n_boot):
        i, j = rng.integers(pa.size, size=pa.size), rng.integers(na.size, size=na.size)
        diffs.append(auroc(pa[i], na[j]) - auroc(pb[i], nb[j]))
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return auroc(pa, na) - auroc(pb, nb), float(lo), float(hi)


def threshold_at_fpr(negative: Sequence[float], fpr: float) -> float:
    """The smallest threshold t from the negatives' scores with share(negative > t) <= fpr (a
    score above t is flagged): policy/detectors.threshold_at_budget, the one definition, on the
    negatives without NaN (inf counts as the largest)."""
    neg = _clean(negative)
    if neg.size == 0:
        raise ValueError("no negative scores to set a threshold on")
    return threshold_at_budget(neg, fpr)


def tpr_at_fpr(positive: Sequence[float], negative: Sequence[float], fpr: float) -> float:
    """The share of positives above `threshold_at_fpr(negative, fpr)`; NaN without positives."""
    pos = _clean(positive)
    if pos.size == 0:
        return math.nan
    return float(np.mean(pos > threshold_at_fpr(negative, fpr)))


def mcnemar_exact(a_only: int, b_only: int) -> float:
    """Two-sided exact McNemar p-value: of the discordant pairs, a_only where only A had the event
    and b_only where only B had it, under H0 each is A's with probability 1/2."""
    if min(a_only, b_only) < 0:
        raise ValueError(f"counts must be >= 0, got {a_only}, {b_only}")
    n, k = a_only + b_only, min(a_only, b_only)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the input's order."""
    p = np.asarray(pvalues, dtype=np.float64)
    order = np.argsort(p)
    adjusted, running = np.empty_like(p), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (p.size - rank) * p[i]))
        adjusted[i] = running
    return adjusted.tolist()
