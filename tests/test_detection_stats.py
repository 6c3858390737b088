"""evaluation/ood/detection_stats.py on hand-made numbers: windows, bootstrap intervals, TPR at a
false-positive rate, exact McNemar and Holm."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rpf.evaluation.ood.detection_stats import (
    bootstrap_auroc,
    holm,
    mcnemar_exact,
    paired_auroc_difference,
    threshold_at_fpr,
    tpr_at_fpr,
    window_score,
)


def test_window_takes_the_max_of_n_decisions_from_the_first_observation():
    scores = [9.0, 0.1, 0.5, 0.2, 7.0]
    assert window_score(scores, 1, 3) == 0.5            # 9 before the element was seen, 7 after the window
    assert window_score(scores, 3, 10) == 7.0           # the episode ends first
    assert math.isnan(window_score(scores, None, 3)) and math.isnan(window_score(scores, 5, 3))
    with pytest.raises(ValueError, match="at least one"):
        window_score(scores, 0, 0)


def test_bootstrap_interval_holds_the_estimate_and_is_degenerate_when_separated():
    rng = np.random.default_rng(0)
    pos, neg = rng.normal(1.0, 1.0, 200), rng.normal(0.0, 1.0, 200)
    a, lo, hi = bootstrap_auroc(pos, neg, n_boot=500)
    assert lo < a < hi and 0.70 < a < 0.82 and hi - lo < 0.15
    assert bootstrap_auroc([5.0, 6.0], [1.0, 2.0], n_boot=100) == (1.0, 1.0, 1.0)
    assert all(math.isnan(v) for v in bootstrap_auroc([], [1.0]))


def test_paired_difference_is_zero_for_one_detector_and_positive_for_a_better_one():
    rng = np.random.default_rng(1)
    pos, neg = rng.normal(1.0, 1.0, 150), rng.normal(0.0, 1.0, 150)
    assert paired_auroc_difference(pos, pos, neg, neg, n_boot=200) == (0.0, 0.0, 0.0)
    d, lo, hi = paired_auroc_difference(pos * 3, rng.normal(0, 1, 150), neg, rng.normal(0, 1, 150), n_boot=300)
    assert lo > 0 and lo < d < hi
    with pytest.raises(ValueError, match="same episodes"):
        paired_auroc_difference([1.0], [1.0, 2.0], [0.0], [0.0])


def test_threshold_at_fpr_flags_at_most_that_share_of_negatives():
    neg = np.arange(100.0)                               # 0 .. 99
    assert threshold_at_fpr(neg, 0.01) == 98.0 and np.mean(neg > 98.0) == 0.01
    assert threshold_at_fpr(neg, 0.05) == 94.0 and threshold_at_fpr(neg, 0.001) == 99.0
    assert tpr_at_fpr([99.5, 98.5, 50.0, 10.0], neg, 0.01) == 0.5
    assert threshold_at_fpr([1.0, np.inf, np.nan], 0.4) == np.inf
    with pytest.raises(ValueError, match="budget"):
        threshold_at_fpr(neg, 1.0)


def test_exact_mcnemar_and_holm():
    assert mcnemar_exact(0, 0) == 1.0 and mcnemar_exact(5, 5) == 1.0
    assert mcnemar_exact(10, 1) == pytest.approx(2 * 12 / 2 ** 11)      # 0.0117: the README's 10 to 1
    assert mcnemar_exact(1, 10) == mcnemar_exact(10, 1)
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, 0.001]) == pytest.approx([0.5, 0.002])
